# A tiny budget of conf/reproduce/paper.yaml, for tests: same runs, small data, few iterations.
# An override below is not applied to a run whose experiment file sets that key itself
# (sens_doors_iter1 keeps model.max_iter=1).
defaults: paper
trials: 2
overrides:
  pendulum: [data.n_episodes=2, model.max_iter=2, eval.duration=2.0]
  doors: [data.n_steps=120, model.max_iter=2, eval.duration=1.0]
grids:
  fig4_data: [1, 2]
  fig4_noise: [0.001, 0.1]
readings:
  horizons: [1.0, 2.0]
