# make reproduce (python -m pipeline.report.reproduce): the paper's Figures 3-5 and Table I.
# Every run is `python -m pipeline +experiment=<experiment> trials=<trials>` plus the overrides of
# its kind and its own `overrides`; a sweep run takes its grid from the experiment file's
# hydra.sweeper.params, unless `grids` below gives one. Nothing of the reproduction is written in
# Python but how it is drawn.
trials: 20
overrides:          # extra overrides of every run, by kind
  pendulum: []
  doors: []
grids: {}           # experiment -> a grid replacing the experiment file's (e.g. a tiny budget)
runs:
  - {name: fig3, experiment: fig3, kind: pendulum}
  - {name: fig4_data, experiment: fig4_data, kind: pendulum, sweep: data.n_episodes}
  - {name: fig4_noise, experiment: fig4_noise, kind: pendulum, sweep: noise.level}
  - {name: fig4_noise_y, experiment: fig4_noise, kind: pendulum, sweep: noise.level, overrides: ["noise.on=[y]"]}
  - {name: fig4_noise_j, experiment: fig4_noise, kind: pendulum, sweep: noise.level, overrides: ["noise.on=[j]"]}
  - {name: table1, experiment: table1, kind: doors}
# One modelling reading each, against its baseline run (the experiment file's `description`
# says what it changes), paired by trial (the same seeds).
sensitivity:
  - {experiment: sens_pendulum_wrapped, kind: pendulum, base: fig3}
  - {experiment: sens_pendulum_t_up_raw, kind: pendulum, base: fig3}
  - {experiment: sens_pendulum_starts, kind: pendulum, base: fig3}
  - {experiment: sens_pendulum_solve, kind: pendulum, base: fig3}
  - {experiment: sens_pendulum_clip, kind: pendulum, base: fig3}
  - {experiment: sens_doors_literal, kind: doors, base: table1}
  - {experiment: sens_doors_hold1, kind: doors, base: table1}
  - {experiment: sens_doors_gamma_sample, kind: doors, base: table1}
  - {experiment: sens_doors_chord, kind: doors, base: table1}
  - {experiment: sens_doors_iter1, kind: doors, base: table1}
  - {experiment: sens_doors_handle, kind: doors, base: table1}
  - {experiment: sens_doors_stops, kind: doors, base: table1}
# Which reading of the pendulum's metrics gives the paper's pair (cost, t_up)? Evaluation only:
# the policies of the `run`'s fits, run from every start set for every horizon (seconds), every
# cost and t_up reading computed from the same rollouts (pipeline/report/stages.py).
readings:
  run: fig3
  starts: [paper, even, offset]
  horizons: [5.0, 10.0, 20.0]
  cost: [integral, mean, sum, discounted]
  action_term: [true, false]
  t_up_angle: [wrapped, raw]
