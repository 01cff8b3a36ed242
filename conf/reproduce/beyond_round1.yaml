# The variant set of the round-1 report (before the mirror, the offset starts, the doors' seed-1 rows and
# pendulum@gamma=0.9): the same work the old engine's make reproduce-beyond did, run on the one graph to
# compare the two engines' CPU-seconds on equal work (issue 9). Not a report of its own:
#   python -m pipeline.report.beyond --budget beyond_round1 --out DIR --cache EMPTY launcher=joblib
defaults: beyond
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
  - model.mirror=null
  what: '+ sigma2 0.08 data variances for cos q, sin q and 0.03 for qdot: conf/experiment/best_pendulum.yaml'
- name: best-local
  overrides:
  - +experiment=best_pendulum
  - model.evaluation=local
  - model.mirror=null
  what: best, but the paper's local LSTD
- name: best+gamma_0.95
  overrides:
  - +experiment=best_pendulum
  - model.gamma=0.95
  - model.mirror=null
  what: best with gamma 0.95
- name: best+damping_0.5
  overrides:
  - +experiment=best_pendulum
  - model.damping=0.5
  - model.mirror=null
  what: best with averaged updates
- name: best+select_heldout
  overrides:
  - +experiment=best_pendulum
  - model.select_iterate=heldout
  - model.mirror=null
  what: best, iterate chosen on held-out data
- name: best+raw_weights
  overrides:
  - +experiment=best_pendulum
  - model.normalise_weights=false
  - model.mirror=null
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
  - model.mirror=null
  what: best on the same 20 fresh data sets (validation)
  base: literal, seed 1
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
limits:
- name: pendulum
  task: pendulum
- name: door_pull
  task: door_pull
- name: door_push
  task: door_push
- name: door_swing
  task: door_swing
- name: door_pull_closer
  task: door_pull_closer
- name: door_push_obstacle
  task: door_push_obstacle
- name: door_pull+success
  task: door_pull
  require_success: true
- name: door_push+success
  task: door_push
  require_success: true
- name: door_swing+success
  task: door_swing
  require_success: true
- name: door_pull_closer+success
  task: door_pull_closer
  require_success: true
- name: door_push_obstacle+success
  task: door_push_obstacle
  require_success: true
- name: pendulum@gamma=0.85
  task: pendulum
  discount: 0.85
- name: door_pull@gamma=0.9
  task: door_pull
  discount: 0.9
  refine: false
- name: door_push@gamma=0.9
  task: door_push
  discount: 0.9
  refine: false
- name: door_swing@gamma=0.9
  task: door_swing
  discount: 0.9
  refine: false
- name: door_pull_closer@gamma=0.9
  task: door_pull_closer
  discount: 0.9
  refine: false
- name: door_push_obstacle@gamma=0.9
  task: door_push_obstacle
  discount: 0.9
  refine: false
