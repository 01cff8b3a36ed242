# @package _global_
# best_pendulum (conf/experiment/best_pendulum.yaml) plus the pendulum's reflection symmetry
# (docs/beyond.md, "Round 2"): the model is fitted on the 8000 babbling transitions and their
# mirror images (cos q, sin q, qdot, tau) -> (cos q, -sin q, -qdot, -tau), which eqs. (19)-(20)
# leave unchanged. About twice the fit time per iteration.
#   python -m pipeline +experiment=best_pendulum_mirror
defaults:
  - best_pendulum
  - _self_
experiment: best_pendulum_mirror
model:
  mirror: [[1.0, -1.0, -1.0], [-1.0]]
