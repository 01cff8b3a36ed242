# @package _global_
# Jobs of a sweep as local submitit processes (the same code path as a cluster, without one).
# No `setup:` lines here (the plugin's LocalQueueConf has no such key): a local job's python
# inherits this process's os.environ, with the pinned kernels pipeline/__init__.py set.
defaults:
  - override /hydra/launcher: submitit_local
hydra:
  launcher:
    timeout_min: 60
    cpus_per_task: 1
    tasks_per_node: 1
    nodes: 1
    submitit_folder: ${hydra.sweep.dir}/.submitit/%j
