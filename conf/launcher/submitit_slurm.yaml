# @package _global_
# Jobs of a sweep as a Slurm job array (hydra-submitit-launcher). Edit partition/account here or
# on the command line, e.g.  launcher=submitit_slurm hydra.launcher.partition=cpu
# paths.out must be on a file system shared by the login and compute nodes (the cache is
# shared through it, with fcntl locks: use a file system that supports them, e.g. not all NFSv3).
defaults:
  - override /hydra/launcher: submitit_slurm
hydra:
  launcher:
    timeout_min: 60
    cpus_per_task: 1       # one BLAS thread per job
    mem_gb: 2
    tasks_per_node: 1
    nodes: 1
    partition: null
    account: null
    qos: null
    array_parallelism: 64
    submitit_folder: ${hydra.sweep.dir}/.submitit/%j
    setup:
      - export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
