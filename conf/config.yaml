# The default run: the pendulum swing-up of Sec. IV-A with the paper's settings, 20 trials.
#   python -m pipeline                              # this file
#   python -m pipeline task=door_push trials=5      # any task or setting by override
#   python -m pipeline -m noise.level=0,0.05,0.1    # a sweep (launcher=joblib for parallel jobs)
#   python -m pipeline +experiment=table1           # a paper experiment (conf/experiment/)
# Each group folder holds one kind of setting; a task file (conf/task/) carries that task's
# paper values, which the data/model/eval groups read through ${task.*} interpolations, so a
# command-line value such as model.gamma=0.5 always wins.
defaults:
  - task: pendulum
  - data: babble
  - noise: gaussian
  - model: lwlspi
  - eval: default
  - paths: default
  - launcher: basic
  - override hydra/job_logging: short
  - _self_

trials: 20          # repeated trials, each on its own data set
seed: 0             # root entropy of the numpy SeedSequence; trial i uses spawn_key (i,), stage s (i, s)
name: null          # optional label for the run table (default: the experiment or the task name)
experiment: null    # set by conf/experiment/*.yaml to its own name
description: null   # what an experiment changes, in a line (conf/experiment/*.yaml; the reports print it)
# A multi-task run (e.g. +experiment=table1): a list of {task: NAME, label: TEXT, overrides: [k=v, ...]}.
# null = the single task selected by the task group.
tasks: null

hydra:
  run:
    dir: ${paths.out}/outputs/${now:%Y-%m-%d}/${now:%H-%M-%S_%f}-${lwlspi_or:${name},${experiment},${task.name}}
  sweep:
    dir: ${paths.out}/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S_%f}
    subdir: ${hydra.job.num}
  job:
    name: pipeline
    chdir: false
  callbacks:
    aggregate:
      _target_: pipeline.aggregate.AggregateCallback
