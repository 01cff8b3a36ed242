# @package _global_
# Sensitivity (reports/README.md): the test starts at linspace(-pi, pi, 11)[:-1] (10 angles
# 2 pi / 10 apart: the hanging state once, q = 0 once) instead of linspace(-pi, pi, 10) (the
# hanging state twice, no q = 0). Evaluation only: the data and the fits are those of fig3.
#   python -m pipeline +experiment=sens_pendulum_starts
experiment: sens_pendulum_starts
description: "pendulum test starts linspace(-pi, pi, 11)[:-1] instead of linspace(-pi, pi, 10) (task.params.test_starts=even)"
task:
  params:
    test_starts: even
