# @package _global_
# Jobs of a sweep in parallel local processes (hydra-joblib-launcher). One BLAS thread per job
# (pipeline/__init__.py), so n_jobs should not exceed the number of cores.
defaults:
  - override /hydra/launcher: joblib
hydra:
  launcher:
    n_jobs: 2
    prefer: processes
    verbose: 0
