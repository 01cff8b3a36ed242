"""The experiment pipeline of LWLSPI: Hydra configs, cached stages, run records.

Before anything imports numpy, this package sets what a BLAS or SIMD library reads once,
when it loads (each unless the user set it already):

- one BLAS thread: with default threading, two processes on a 2-core machine ran 30x
  slower, and multi-threaded BLAS can change the rounding of sums;
- pinned kernels (`pipeline.kernels`): numpy's AVX2 loops and OpenBLAS's Haswell kernels on
  every x86-64 CPU with AVX2, so the never-converging literal runs give the same bytes on
  AVX-512 and AVX2-only machines. ``LWLSPI_PIN_KERNELS=0`` turns this off.

Every entry point (`python -m pipeline`, `pipeline.report.reproduce`, `pipeline.runs`,
`pipeline.aggregate`) imports this package first, and launcher workers inherit the environment.
"""

import os as _os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
del _var

from pipeline import kernels as _kernels  # noqa: E402

_kernels.pin()

__all__ = ["run_experiment"]


def run_experiment(cfg, run_dir=None, **kwargs):
    """Run every stage for a composed config; see `pipeline.experiment.run_experiment`."""
    from pipeline.experiment import run_experiment as _run

    return _run(cfg, run_dir=run_dir, **kwargs)
