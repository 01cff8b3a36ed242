# @package _global_
# Sensitivity (reports/README.md): door babbling with a fresh random force every 5 ms sample,
# as the paper states (data.hold=1), instead of our documented hold of 10 samples; on every
# row of Table I but the push door (the pull door stands for the one-way doors without a
# closer or an obstacle).
#   python -m pipeline +experiment=sens_doors_hold1
experiment: sens_doors_hold1
description: "door babbling with a fresh force every sample, as in the paper (data.hold=1)"
tasks:
  - {task: door_pull, overrides: [data.hold=1]}
  - {task: door_pull_closer, overrides: [data.hold=1]}
  - {task: door_push_obstacle, overrides: [data.hold=1]}
  - {task: door_swing, overrides: [data.hold=1]}
  - {task: door_swing, label: door_swing_extra, overrides: [data.episodes_factor=7, data.hold=1]}
