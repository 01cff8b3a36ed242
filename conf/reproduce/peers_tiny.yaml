# A tiny budget of conf/reproduce/peers.yaml, for tests: tiny data, two FQI iterations, one
# Gymnasium task; one d3rlpy run (20 steps), only when .venv-peers exists.
defaults: peers
paper:
- {name: pendulum, overrides: [+experiment=best_pendulum, model.mirror=null, model.max_iter=3], trials: 2, peer_trials: 0}
paper_overrides: [data.n_episodes=2, eval.duration=0.5]
gym:
- {env: Pendulum-v1, n_transitions: 300, test_episodes: 2, trials: 2, peer_trials: 1}
gym_lwlspi:
  overrides: [+experiment=best_pendulum, model.sigma2=0.05, model.gamma=0.9, model.gamma_period=null, model.mirror=null, model.max_iter=3]
fqi: {n_iter: 2, n_estimators: 5, horizon_matched: true}
peers: {methods: [td3+bc], n_steps: 20, eval_every: 10, only_if_venv: true}
