# @package _global_
# Fig. 3: the pendulum on the paper's settings, with the cost of the policy after every
# iteration (Fig. 3c).   python -m pipeline +experiment=fig3
experiment: fig3
eval:
  per_iteration: true
