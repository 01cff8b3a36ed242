# @package _global_
# Fig. 4(b): pendulum cost and t_up against the noise level on y and j.
#   python -m pipeline -m +experiment=fig4_noise
experiment: fig4_noise
hydra:
  sweeper:
    params:
      noise.level: 0,0.001,0.01,0.05,0.2
