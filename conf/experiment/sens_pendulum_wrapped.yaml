# @package _global_
# Sensitivity (reports/README.md): the pendulum with the wrapped angle wrap(q) in [-pi, pi) as
# the observation instead of the raw, unwrapped q (the paper's "y = x" is ambiguous).
#   python -m pipeline +experiment=sens_pendulum_wrapped
experiment: sens_pendulum_wrapped
description: "pendulum observation with the wrapped angle (task.params.sensor=wrapped)"
task:
  params:
    sensor: wrapped
