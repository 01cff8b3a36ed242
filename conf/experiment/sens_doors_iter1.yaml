# @package _global_
# Sensitivity (reports/README.md): the doors' policy after a single policy-iteration sweep
# (model.max_iter=1) instead of 20; policy iteration on the doors does not converge.
#   python -m pipeline +experiment=sens_doors_iter1
experiment: sens_doors_iter1
description: "door policy after one iteration (model.max_iter=1)"
tasks:
  - {task: door_pull, overrides: [model.max_iter=1]}
  - {task: door_push, overrides: [model.max_iter=1]}
  - {task: door_pull_closer, overrides: [model.max_iter=1]}
  - {task: door_push_obstacle, overrides: [model.max_iter=1]}
  - {task: door_swing, overrides: [model.max_iter=1]}
