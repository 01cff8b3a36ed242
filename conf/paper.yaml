# The paper's numbers (Howard & Nakamura, IROS 2013), the one place they are written down.
# pipeline.summary reads them for every summary.json and printout; the reports read them too.
# (mean, s.d.) pairs; success in percent. Pendulum: Sec. IV-A (20 trials, 8000 samples);
# doors: Table I (20 trials each).
pendulum:
  cost: [-1.79, 1.43]
  t_up: [3.06, 1.11]
  n_models: 88   # "on average 88 local models" (Sec. IV-A)
door_pull:
  success: 100
  open_time: [1.04, 0.08]
  cost: [-2.13, 0.08]
door_push:
  success: 100
  open_time: [1.02, 0.11]
  cost: [-2.16, 0.11]
door_pull_closer:
  success: 45
  open_time: [1.35, 0.30]
  cost: [-0.79, 0.92]
door_push_obstacle:
  success: 75
  open_time: [1.10, 0.16]
  cost: [-1.58, 0.95]
door_swing:
  success: 75
  open_time: [1.20, 0.61]
  cost: [-1.95, 0.54]
door_swing_extra:
  success: 100
  open_time: [1.39, 0.29]
  cost: [-1.86, 0.25]
