# @package _global_
# Sensitivity (reports/README.md): the gap g(q) as the uncapped chord 2 w sin(|q|/2) between
# the door edge and the frame, instead of our capped g = w min(1, 1 - cos q).
#   python -m pipeline +experiment=sens_doors_chord
experiment: sens_doors_chord
description: "door gap as the uncapped chord 2 w sin(|q|/2) (task.params.gap=chord)"
tasks:
  - {task: door_pull, overrides: [task.params.gap=chord]}
