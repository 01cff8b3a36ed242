# @package _global_
# Jobs of a sweep as local submitit processes (the same code path as a cluster, without one).
defaults:
  - override /hydra/launcher: submitit_local
hydra:
  launcher:
    timeout_min: 60
    cpus_per_task: 1
    tasks_per_node: 1
    nodes: 1
    submitit_folder: ${hydra.sweep.dir}/.submitit/%j
