"""The experiment pipeline of LWLSPI: Hydra configs, cached stages, run records.

One BLAS thread everywhere. The thread counts below are set (unless the user set them) at
the very top of the package, before anything imports numpy: a BLAS library reads them once,
when it loads. With default threading, two processes on a 2-core machine ran 30x slower, and
multi-threaded BLAS can change the rounding of sums, which would break byte-identical results
across machines and launchers. Every entry point (`python -m pipeline`, `pipeline.runs`,
`pipeline.aggregate`) imports this package first, and launcher workers inherit the environment.
"""

import os as _os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
del _var

__all__ = ["run_experiment"]


def run_experiment(cfg, run_dir=None, **kwargs):
    """Run every stage for a composed config; see `pipeline.stages.run_experiment`."""
    from pipeline.stages import run_experiment as _run

    return _run(cfg, run_dir=run_dir, **kwargs)
