# @package _global_
# Sensitivity (reports/README.md): perfectly inelastic stops (restitution 0 instead of 0.1)
# at the frame and the hinge limits.
#   python -m pipeline +experiment=sens_doors_stops
experiment: sens_doors_stops
description: "door stops perfectly inelastic, restitution 0 instead of 0.1 (task.params.restitution=0.0)"
tasks:
  - {task: door_pull, overrides: [task.params.restitution=0.0]}
