# The config of `python -m pipeline.worker` (the jobs of one wave of the stage graph; see
# pipeline/graph.py). The launcher group is the one of `python -m pipeline`.
defaults:
  - launcher: basic
  - override hydra/job_logging: short
  - _self_

plan: ???   # the wave's plan.json, written by pipeline.graph.run
part: ???   # which part of the plan this job computes

hydra:
  sweep:
    dir: ???
    subdir: ${hydra.job.num}
  job:
    name: worker
    chdir: false
