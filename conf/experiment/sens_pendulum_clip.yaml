# @package _global_
# Sensitivity (reports/README.md): the paper's policy improvement (18), the stationary point
# of the blended quadratic clipped into [u_min, u_max] (model.policy_improvement=clip),
# instead of our exact minimiser over the box.
#   python -m pipeline +experiment=sens_pendulum_clip
experiment: sens_pendulum_clip
description: "pendulum policy improvement (18) clipped into the box (model.policy_improvement=clip)"
model:
  policy_improvement: clip
