# @package _global_
# Sensitivity (reports/README.md): the fully literal Table I, every row with the paper's
# babbling (a fresh force every sample, data.hold=1) and its discount (gamma = 0.9 per 5 ms
# sample, model.gamma_period=null), instead of our hold of 10 samples and 0.9 per 50 ms.
#   python -m pipeline +experiment=sens_doors_literal
experiment: sens_doors_literal
description: "the literal Table I: babbling force held 1 sample and gamma = 0.9 per sample (data.hold=1 model.gamma_period=null)"
tasks:
  - {task: door_pull, overrides: [data.hold=1, model.gamma_period=null]}
  - {task: door_push, overrides: [data.hold=1, model.gamma_period=null]}
  - {task: door_pull_closer, overrides: [data.hold=1, model.gamma_period=null]}
  - {task: door_push_obstacle, overrides: [data.hold=1, model.gamma_period=null]}
  - {task: door_swing, overrides: [data.hold=1, model.gamma_period=null]}
  - {task: door_swing, label: door_swing_extra, overrides: [data.episodes_factor=7, data.hold=1, model.gamma_period=null]}
