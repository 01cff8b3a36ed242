# @package _global_
# Sensitivity (reports/README.md): door babbling with a fresh random force every 5 ms sample,
# as the paper states (data.hold=1), instead of our documented hold of 10 samples.
#   python -m pipeline +experiment=sens_doors_hold1
experiment: sens_doors_hold1
description: "door babbling with a fresh force every sample, as in the paper (data.hold=1)"
tasks:
  - {task: door_pull, overrides: [data.hold=1]}
