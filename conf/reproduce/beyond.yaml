# make reproduce-beyond (python -m pipeline.report.beyond): every variant beside the paper's
# configuration, the global LSPI baseline, the Gymnasium check and the DP limits. A variant is
# `python -m pipeline <overrides>` on the default run's seeded trials, so every row is paired by
# seed with `literal` (or with its `base`). Nothing of the report is written in Python but how
# it is drawn.
trials: 20
pendulum:
- name: literal
  overrides: []
  what: 'the paper''s configuration: raw angle, gamma 0.85 per sample, sigma2 0.125, local LSTD, last iterate'
  base: ''
- name: select_train
  overrides:
  - model.select_iterate=train
  what: keep the iterate with the smallest Bellman residual on the data
- name: select_heldout
  overrides:
  - model.select_iterate=heldout
  what: the same on 20 % held-out transitions (not fitted)
- name: damping_0.5
  overrides:
  - model.damping=0.5
  - model.max_iter=50
  what: averaged policy updates, bar theta = (theta + bar theta_old) / 2
- name: gamma_0.9
  overrides:
  - model.gamma=0.9
  what: 'longer horizon alone: gamma 0.9 per sample'
- name: wrapped
  overrides:
  - ++task.params.sensor=wrapped
  what: angle wrapped to [-pi, pi)
- name: cos_sin
  overrides:
  - ++task.params.sensor=cos_sin
  what: angle as (cos q, sin q)
- name: cos_sin+std
  overrides:
  - ++task.params.sensor=cos_sin
  - model.obs_scale=std
  - model.sigma2=0.05
  what: + observations standardised, sigma2 = 0.05 data variances
- name: cos_sin+std+blended
  overrides:
  - ++task.params.sensor=cos_sin
  - model.obs_scale=std
  - model.sigma2=0.05
  - model.evaluation=blended
  - model.max_iter=1000
  what: + blended successor value in the TD target
- name: cos_sin+std+blended+gamma_0.9
  overrides:
  - ++task.params.sensor=cos_sin
  - model.obs_scale=std
  - model.sigma2=0.05
  - model.evaluation=blended
  - model.max_iter=1000
  - model.gamma=0.9
  what: + gamma 0.9 per sample
- name: best
  overrides:
  - +experiment=best_pendulum
  what: '+ sigma2 0.08 data variances for cos q, sin q and 0.03 for qdot: conf/experiment/best_pendulum.yaml'
- name: best-local
  overrides:
  - +experiment=best_pendulum
  - model.evaluation=local
  what: best, but the paper's local LSTD
- name: best+gamma_0.95
  overrides:
  - +experiment=best_pendulum
  - model.gamma=0.95
  what: best with gamma 0.95
- name: best+damping_0.5
  overrides:
  - +experiment=best_pendulum
  - model.damping=0.5
  what: best with averaged updates
- name: best+select_heldout
  overrides:
  - +experiment=best_pendulum
  - model.select_iterate=heldout
  what: best, iterate chosen on held-out data
- name: best+raw_weights
  overrides:
  - +experiment=best_pendulum
  - model.normalise_weights=false
  what: best with raw activations as the weights of (13) (the policy still blends normalised weights)
- name: literal, seed 1
  overrides:
  - seed=1
  what: the paper's configuration on 20 fresh data sets (validation)
  base: ''
- name: best, seed 1
  overrides:
  - +experiment=best_pendulum
  - seed=1
  what: best on the same 20 fresh data sets (validation)
  base: literal, seed 1
# --- held-out test starts: the 10 starts offset by half a step (sims PendulumParams.test_starts)
- name: literal, offset starts
  overrides:
  - ++task.params.test_starts=offset
  what: the paper's configuration from 10 other test starts (linspace offset by half a step)
  base: ''
- name: best, offset starts
  overrides:
  - +experiment=best_pendulum
  - ++task.params.test_starts=offset
  what: best from the same held-out test starts (the choices were made on the paper's starts)
  base: literal, offset starts
doors:
- name: table1
  overrides:
  - +experiment=table1
  what: the documented reading (hold 10, gamma per 50 ms), local LSTD
  base: ''
- name: best_doors
  overrides:
  - +experiment=best_doors
  what: 'conf/experiment/best_doors.yaml: hold 20, one iteration'
  base: table1
- name: hold20+select
  overrides:
  - +experiment=table1
  - data.hold=20
  - model.select_iterate=train
  what: hold 20, 20 iterations, the iterate with the smallest Bellman residual on the data
  base: table1
# --- best_doors was chosen on seed 0: seed 1 gives 20 fresh data sets per door
- name: table1, seed 1
  overrides:
  - +experiment=table1
  - seed=1
  what: the documented reading on 20 fresh data sets (validation)
  base: ''
- name: best_doors, seed 1
  overrides:
  - +experiment=best_doors
  - seed=1
  what: best_doors on the same 20 fresh data sets (validation)
  base: table1, seed 1
overrides:          # extra overrides of every LWLSPI row, by kind (a smaller budget, for tests)
  pendulum: []
  doors: []
targets:            # issue 15's targets for best_pendulum, shown beside its rows
  pendulum: {t_up_mean: 8.5, t_up_sd: 0.5, cost_mean: -8.0}   # and every fit converged
global_data: {n_episodes: 20, n_steps: 400}   # global LSPI: the default run's babbling (seed 0, trial i)
global_lspi:
  sensor: wrapped
  gamma: 0.85
  n_centres: 15
  width: 1.0
  max_iter: 20
gym:
  env: Pendulum-v1
  dt: 0.05
  n_episodes: 40
  trials: 5
  test_episodes: 10
  variants:         # LWLSPI with the model of `python -m pipeline <overrides>`, untouched
    - {name: literal, overrides: []}
    - {name: best, overrides: [+experiment=best_pendulum]}
# The exact-model limits (baselines.dp.limit_metrics(task, **arguments)), one stage each; reports/limits.json
# is a view of them. `@gamma`: solved discounted, scored on the undiscounted test metric.
limits:
  - {name: pendulum, task: pendulum}
  - {name: door_pull, task: door_pull}
  - {name: door_push, task: door_push}
  - {name: door_swing, task: door_swing}
  - {name: door_pull_closer, task: door_pull_closer}
  - {name: door_push_obstacle, task: door_push_obstacle}
  - {name: door_pull+success, task: door_pull, require_success: true}
  - {name: door_push+success, task: door_push, require_success: true}
  - {name: door_swing+success, task: door_swing, require_success: true}
  - {name: door_pull_closer+success, task: door_pull_closer, require_success: true}
  - {name: door_push_obstacle+success, task: door_push_obstacle, require_success: true}
  - {name: pendulum@gamma=0.85, task: pendulum, discount: 0.85}
  - {name: pendulum@gamma=0.9, task: pendulum, discount: 0.9}
  - {name: door_pull@gamma=0.9, task: door_pull, discount: 0.9, refine: false}
  - {name: door_push@gamma=0.9, task: door_push, discount: 0.9, refine: false}
  - {name: door_swing@gamma=0.9, task: door_swing, discount: 0.9, refine: false}
  - {name: door_pull_closer@gamma=0.9, task: door_pull_closer, discount: 0.9, refine: false}
  - {name: door_push_obstacle@gamma=0.9, task: door_push_obstacle, discount: 0.9, refine: false}
