# @package _global_
# Sensitivity (reports/README.md): the handle nearer the hinge (a = 0.7 m instead of the
# free edge, 1 m): less torque per newton, smaller handle motions.
#   python -m pipeline +experiment=sens_doors_handle
experiment: sens_doors_handle
description: "door handle at 0.7 m from the hinge instead of the free edge (task.params.handle_radius=0.7)"
tasks:
  - {task: door_pull, overrides: [task.params.handle_radius=0.7]}
