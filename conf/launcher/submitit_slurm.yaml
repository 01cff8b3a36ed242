# @package _global_
# Jobs of a sweep as a Slurm job array (hydra-submitit-launcher). Edit partition/account here or
# on the command line, e.g.  launcher=submitit_slurm hydra.launcher.partition=cpu
# paths.out must be on a file system shared by the login and compute nodes (the cache is
# shared through it, with fcntl locks: use a file system that supports them, e.g. not all NFSv3).
# Logs: <sweep dir>/.submitit/<job id>/. A half-finished sweep: re-run the same command (the
# cache keeps every finished stage). docs/pipeline.md, "Running on a Slurm cluster".
# scripts/slurm-local.sh start gives a one-node test cluster (partition debug); make test-cluster.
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
      # pinned kernels on the node (pipeline/kernels.py): unless LWLSPI_PIN_KERNELS=0 or set already
      - 'if [ "$LWLSPI_PIN_KERNELS" != 0 ] && [ "$(uname -m)" = x86_64 ] && [ -z "$NPY_ENABLE_CPU_FEATURES$NPY_DISABLE_CPU_FEATURES" ]; then export NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR"; fi'
      - 'if [ "$LWLSPI_PIN_KERNELS" != 0 ] && [ -z "$OPENBLAS_CORETYPE" ] && grep -qw avx2 /proc/cpuinfo && grep -qw fma /proc/cpuinfo; then export OPENBLAS_CORETYPE=Haswell; fi'
  callbacks:
    slurm_errors:            # sbatch refusals and cancelled jobs: one line naming the fix (pipeline/slurm.py)
      _target_: pipeline.slurm.SlurmErrors
