# A tiny budget of conf/reproduce/beyond.yaml, for tests: the same rows on small data, two cheap limits.
defaults: beyond
trials: 2
overrides:
  pendulum: [data.n_episodes=2, model.max_iter=3, eval.duration=0.5]
  doors: [data.n_steps=100, data.n_episodes=2, eval.duration=0.2, model.max_iter=2]
global_data: {n_episodes: 2, n_steps: 100}
global_lspi: {max_iter: 2, n_centres: 5}
gym: {n_episodes: 2, trials: 2, test_episodes: 1}
limits:
  - {name: door_pull, task: door_pull, refine: false}
  - {name: door_pull+success, task: door_pull, refine: false, require_success: true}
