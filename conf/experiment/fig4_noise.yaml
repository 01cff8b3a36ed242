# @package _global_
# Fig. 4(b): pendulum cost and t_up against the noise level (noise variance / data variance),
# on a log axis from 1e-6 to 0.2 (the paper gives no axis values). The reproduction runs the
# grid three times: noise on y and j (the paper), on y alone (noise.on=[y]) and on j alone
# (noise.on=[j]); the draws are the same in all three (pipeline.data.noise).
#   python -m pipeline -m +experiment=fig4_noise                 (add noise.on=[y] or [j])
experiment: fig4_noise
hydra:
  sweeper:
    params:
      noise.level: 1e-6,1e-5,1e-4,1e-3,1e-2,0.2
