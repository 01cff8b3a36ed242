# @package _global_
# Sensitivity (reports/README.md): t_up read on the raw, unwrapped angle (the paper's
# "|q| < pi/4" taken literally: upright only near q = 0 itself) instead of wrap(q).
# Evaluation only: the data and the fits are those of fig3 (same seeds, same bytes).
#   python -m pipeline +experiment=sens_pendulum_t_up_raw
experiment: sens_pendulum_t_up_raw
description: "pendulum t_up on the raw angle |q| < pi/4 instead of |wrap(q)| < pi/4 (task.params.t_up_angle=raw)"
task:
  params:
    t_up_angle: raw
