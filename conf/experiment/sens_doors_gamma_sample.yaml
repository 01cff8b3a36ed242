# @package _global_
# Sensitivity (reports/README.md): gamma = 0.9 per 5 ms sample, the paper's literal reading
# (model.gamma_period=null), instead of our 0.9 per 50 ms.
#   python -m pipeline +experiment=sens_doors_gamma_sample
experiment: sens_doors_gamma_sample
description: "door gamma = 0.9 per 5 ms sample, as in the paper (model.gamma_period=null)"
tasks:
  - {task: door_push, overrides: [model.gamma_period=null]}
