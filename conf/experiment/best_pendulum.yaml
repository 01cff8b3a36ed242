# @package _global_
# The pendulum with the improvements that helped (docs/beyond.md), on the paper's data budget
# (8000 babbling samples) and test starts:   python -m pipeline +experiment=best_pendulum
#   - the angle read as (cos q, sin q, qdot) (sims Pendulum sensor "cos_sin"), no wrap-around jump;
#   - every observation dimension standardised by its data s.d., so sigma2 is in units of the
#     data's variance: 0.08 for cos q and sin q, 0.03 for qdot (narrower fields along the velocity);
#   - the TD target of each local model uses the blended model (12) at the successor
#     (evaluation: blended), so values propagate between local models;
#   - a longer horizon: gamma 0.9 per 25 ms sample (the paper: 0.85), with room to converge.
#   - the pendulum's reflection symmetry (round 2, docs/beyond.md): the model is fitted on the data
#     and their mirror images (cos q, sin q, qdot, tau) -> (cos q, -sin q, -qdot, -tau), which
#     eqs. (19)-(20) leave unchanged (prior knowledge, a departure); about 1.7x the CPU per iteration.
experiment: best_pendulum
task:
  params:
    sensor: cos_sin
model:
  sigma2: [0.08, 0.08, 0.03]
  gamma: 0.9
  max_iter: 1000
  obs_scale: std
  evaluation: blended
  mirror: [[1.0, -1.0, -1.0], [-1.0]]
