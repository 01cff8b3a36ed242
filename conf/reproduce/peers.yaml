# make reproduce-peers (python -m pipeline.report.peers): LWLSPI, FQI and the d3rlpy peers on
# exactly the same batches and tests (issue 15, item 5). Paper tasks: `python -m pipeline
# <overrides>` trials (LWLSPI is the pipeline's own trial i; FQI and d3rlpy read trial i's
# `noise` dataset). Gymnasium tasks: gym_data batch i, shared by every method.
seed: 0
gym_test_seed: 10000          # test episode k of every Gymnasium task is reset with seed 10000 + k
paper:                        # tier 0 runs first (the issue's headline comparisons), then tier 1
- {name: pendulum, overrides: [+experiment=best_pendulum, model.mirror=null], trials: 5, peer_trials: 3, tier: 0}   # without best's pendulum mirror (added after this report's run)
- {name: doors, overrides: [+experiment=best_doors], trials: 3, peer_trials: 0, tier: 1}
paper_overrides: []           # extra overrides of every paper task (a smaller budget, for tests)
gym:
- {env: Pendulum-v1, n_transitions: 8000, test_episodes: 50, trials: 5, peer_trials: 3, tier: 0}
- {env: InvertedPendulum-v5, n_transitions: 8000, test_episodes: 50, trials: 3, peer_trials: 0}   # 4-D obs, terminal states (MuJoCo)
- {env: MountainCarContinuous-v0, n_transitions: 8000, test_episodes: 50, trials: 3, peer_trials: 0}   # 2-D obs, terminal goal, sparse reward
- {env: Reacher-v5, n_transitions: 8000, test_episodes: 50, trials: 3, peer_trials: 0}           # 10-D obs, 2-D action (MuJoCo)
# LWLSPI on every Gymnasium task: best_pendulum's generic switches (obs_scale std, blended
# evaluation), sigma2 0.05 data variances on every dimension (best's per-dimension list fits
# only a 3-D observation), gamma 0.9 per environment step (the rule FQI's gamma follows too).
gym_lwlspi:
  overrides: [+experiment=best_pendulum, model.sigma2=0.05, model.gamma=0.9, model.gamma_period=null, model.mirror=null]   # the mirror is the pendulum's symmetry, not a generic switch
  max_models: 1000            # a batch needing more local models is recorded as failed (compute)
# FQI: Ernst, Geurts & Wehenkel (2005) on every task, nothing tuned per task.
fqi:
  gamma: 0.95                 # per step (data sample)
  n_iter: 100
  n_actions_per_dim: {1: 11, 2: 5}   # 11 torques; a 2-D command gets 5 x 5 = 25 actions (compute)
  n_estimators: 50
  min_samples_split: 2
  max_features: 1.0
  n_jobs: 1
  horizon_matched: true        # FQI-h on the paper's tasks: FQI with the LWLSPI fit's discount per sample (23 fits; false leaves them out)
# d3rlpy (baselines.peers, reproduction-script hyper-parameters); run in .venv-peers
peers:
  methods: [td3+bc, iql]      # CQL does not fit the cap (docs/baselines.md)
  n_steps: 3000               # the cap: about 10 steps/s per loaded core (docs/baselines.md)
  eval_every: 1000
  n_threads: 1
  only_if_venv: false         # true: leave the d3rlpy rows out when .venv-peers is missing
