# make reproduce (python -m pipeline.report.reproduce): the paper's Figures 3-5 and Table I.
# Every run is `python -m pipeline +experiment=<experiment> trials=<trials>` plus the overrides of
# its kind; a sweep run takes its grid from the experiment file's hydra.sweeper.params, unless
# `grids` below gives one. Nothing of the reproduction is written in Python but how it is drawn.
trials: 20
overrides:          # extra overrides of every run, by kind
  pendulum: []
  doors: []
grids: {}           # experiment -> a grid replacing the experiment file's (e.g. a tiny budget)
runs:
  - {name: fig3, experiment: fig3, kind: pendulum}
  - {name: fig4_data, experiment: fig4_data, kind: pendulum, sweep: data.n_episodes}
  - {name: fig4_noise, experiment: fig4_noise, kind: pendulum, sweep: noise.level}
  - {name: table1, experiment: table1, kind: doors}
# One modelling reading each, against its baseline run (the experiment file's `description`
# says what it changes).
sensitivity:
  - {experiment: sens_pendulum_wrapped, kind: pendulum, base: fig3}
  - {experiment: sens_doors_hold1, kind: doors, base: table1}
  - {experiment: sens_doors_gamma_sample, kind: doors, base: table1}
  - {experiment: sens_doors_chord, kind: doors, base: table1}
  - {experiment: sens_doors_iter1, kind: doors, base: table1}
  - {experiment: sens_doors_handle, kind: doors, base: table1}
  - {experiment: sens_doors_stops, kind: doors, base: table1}
