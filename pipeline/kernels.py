"""Pinned numerical kernels: the same SIMD code path, hence the same bytes, on every x86-64 CPU with AVX2.

The literal runs of the reproduction never converge and amplify last-bit floating-point
differences, so their numbers depend on which kernels the CPU gets:

- numpy picks its SIMD loops at import time among its dispatch targets (numpy 2.4 on
  x86-64: ``X86_V3`` = AVX2/FMA3, ``X86_V4`` = AVX-512 F/CD/BW/DQ/VL, ``AVX512_ICL``,
  ``AVX512_SPR``); ``NPY_DISABLE_CPU_FEATURES`` removes targets. With the three AVX-512
  targets removed, an AVX-512 CPU runs the ``X86_V3`` loops an AVX2-only CPU runs.
- OpenBLAS (numpy's and scipy's bundled scipy-openblas, ``DYNAMIC_ARCH``) picks a core type
  when it loads (SkylakeX, Haswell, Zen, ...), each with its own kernels and blocking;
  ``OPENBLAS_CORETYPE=Haswell`` forces the AVX2/FMA kernels.

Both are read once, when the library loads, so `pin` must run before numpy is imported:
``pipeline/__init__.py`` calls it, every entry point (``python -m pipeline``,
``python -m pipeline.report.reproduce``) imports the package first, and launcher workers
(joblib/loky, multiprocessing spawn, submitit) inherit ``os.environ``. The Makefile and the
submitit ``setup:`` lines export the same values.

    LWLSPI_PIN_KERNELS=0 python -m pipeline     # leave the kernels to the CPU (faster on AVX-512)

A value the user set already (``NPY_DISABLE_CPU_FEATURES``, ``NPY_ENABLE_CPU_FEATURES``,
``OPENBLAS_CORETYPE``) is kept. Nothing is pinned on a CPU that is not x86-64, and
OpenBLAS is not forced to Haswell on a CPU without AVX2 and FMA (its kernels would not run
there); `info` records what was and was not pinned, and it goes into every run's
provenance.json.
"""

from __future__ import annotations

import functools
import os
import platform
import sys
import warnings

SWITCH = "LWLSPI_PIN_KERNELS"
NPY_DISABLE = "NPY_DISABLE_CPU_FEATURES"
NPY_ENABLE = "NPY_ENABLE_CPU_FEATURES"
CORETYPE = "OPENBLAS_CORETYPE"

# numpy >= 2.4's dispatch targets above X86_V3 on x86-64 (`__cpu_dispatch__`). A name that is a
# dispatch target is accepted on every CPU, with or without AVX-512; any other name (AVX512F,
# AVX512_SKX: numpy < 2.4's names) only raises an ImportWarning and changes nothing.
NUMPY_ABOVE_AVX2 = ("X86_V4", "AVX512_ICL", "AVX512_SPR")
PINNED = {NPY_DISABLE: " ".join(NUMPY_ABOVE_AVX2), CORETYPE: "Haswell"}

_STATE: dict = {}


class KernelWarning(RuntimeWarning):
    """The kernels could not be pinned in this process (numpy was imported first)."""


def requested(environ=None) -> bool:
    """Whether the switch asks for pinning: unset or 1 = yes, 0 = no."""
    value = (os.environ if environ is None else environ).get(SWITCH, "1").strip()
    if value in ("0", "1", ""):  # 0/1 only: the Makefile and the Slurm setup lines test for "0"
        return value != "0"
    raise ValueError(f"{SWITCH}={value!r}: use 1 (pin the kernels, the default) or 0 (leave them "
                     "to the CPU)")


def _cpu_flags() -> set[str] | None:
    """The CPU flags of /proc/cpuinfo, or None where there is none (macOS, Windows)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.partition(":")[2].split())
    except OSError:
        return None
    return None


def plan(environ=None, machine: str | None = None, flags: set[str] | None = ...) -> dict:
    """What `pin` would do: {"set": {var: value}, "kept": {var: value}, "skipped": {var: why}}.

    machine and flags default to this CPU's (platform.machine(), /proc/cpuinfo); flags=None
    means "unknown" (no /proc/cpuinfo).
    """
    env = os.environ if environ is None else environ
    machine = platform.machine() if machine is None else machine
    flags = _cpu_flags() if flags is ... else flags
    out: dict = {"set": {}, "kept": {}, "skipped": {}}
    if machine.lower() not in ("x86_64", "amd64"):
        why = f"not an x86-64 CPU ({machine}): numpy and OpenBLAS pick their own kernels"
        out["skipped"] = dict.fromkeys(PINNED, why)
        return out
    for var in (NPY_DISABLE, NPY_ENABLE):  # numpy refuses both at once: the user's choice wins
        if var in env:
            out["kept"][var] = env[var]
    if not out["kept"]:
        out["set"][NPY_DISABLE] = PINNED[NPY_DISABLE]
    if CORETYPE in env:
        out["kept"][CORETYPE] = env[CORETYPE]
    elif flags is None:
        out["skipped"][CORETYPE] = "CPU flags unknown (no /proc/cpuinfo): OpenBLAS picks its core"
    elif not {"avx2", "fma"} <= flags:
        out["skipped"][CORETYPE] = "CPU without AVX2/FMA: OpenBLAS's Haswell kernels cannot run"
    else:
        out["set"][CORETYPE] = PINNED[CORETYPE]
    return out


def pin(environ=None) -> dict:
    """Set the pinning variables (unless switched off or set already) before numpy loads.

    Called once, by ``pipeline/__init__.py``. If numpy is already imported (a notebook that
    imported numpy before pipeline), this process keeps the kernels it has: that is
    recorded (`info()["late"]`) and warned about once; child processes still get the
    variables. Returns the state that `info` reports.
    """
    env = os.environ if environ is None else environ
    state = {"requested": requested(env), "set": {}, "kept": {}, "skipped": {}, "late": False}
    if state["requested"]:
        state.update(plan(env))
        for var, value in state["set"].items():
            env[var] = value
        state["late"] = bool(state["set"]) and "numpy" in sys.modules
        if state["late"] and not _STATE.get("late"):
            warnings.warn(
                "numpy was imported before pipeline, so this process keeps the kernels numpy and "
                "OpenBLAS picked for this CPU: pinning ("
                + ", ".join(f"{k}={v}" for k, v in state["set"].items())
                + ") applies only to the processes it starts. Import pipeline before numpy, or set "
                "the variables before Python starts (as make does); LWLSPI_PIN_KERNELS=0 turns "
                "pinning off.", KernelWarning, stacklevel=3)
    if environ is None:
        _STATE.clear()
        _STATE.update(state)
    return state


def info() -> dict:
    """The kernels this process runs: numpy's dispatch targets and threadpoolctl's BLAS.

    {"requested", "set", "kept", "skipped", "late": what `pin` did;
     "env": the pinning variables as they are now; "machine"; "pid": this process;
     "numpy": {"version", "baseline", "dispatch", "enabled", "disabled"} (dispatch targets);
     "blas": [{"internal_api", "architecture", "num_threads", "version", "library"}, ...]
             for every BLAS library loaded so far;
     "avx2_path": True when numpy enables no target above X86_V3 and every OpenBLAS runs
             Haswell kernels, i.e. the path every x86-64 CPU with AVX2 takes when pinned}
    """
    import numpy as np
    from threadpoolctl import threadpool_info

    try:
        from numpy._core import _multiarray_umath as mu
    except ImportError:  # numpy < 2
        from numpy.core import _multiarray_umath as mu
    features = mu.__cpu_features__
    dispatch = list(mu.__cpu_dispatch__)
    enabled = [t for t in dispatch if features.get(t)]
    blas = [{"internal_api": i.get("internal_api"), "architecture": i.get("architecture"),
             "num_threads": i.get("num_threads"), "version": i.get("version"),
             "library": os.path.basename(i.get("filepath") or "")}
            for i in threadpool_info() if i.get("user_api") == "blas"]
    numpy_avx2 = not any(t in enabled for t in NUMPY_ABOVE_AVX2)
    openblas = [b for b in blas if b["internal_api"] == "openblas"]
    return {
        **{k: _STATE.get(k) for k in ("requested", "set", "kept", "skipped", "late")},
        "env": {v: os.environ.get(v) for v in (SWITCH, NPY_DISABLE, NPY_ENABLE, CORETYPE)},
        "machine": platform.machine(), "pid": os.getpid(),
        "numpy": {"version": np.__version__, "baseline": list(mu.__cpu_baseline__),
                  "dispatch": dispatch, "enabled": enabled,
                  "disabled": [t for t in dispatch if t not in enabled]},
        "blas": blas,
        "avx2_path": bool(numpy_avx2 and openblas
                          and all(b["architecture"] == "Haswell" for b in openblas)),
    }


@functools.cache
def path_id() -> str:
    """A short name of the kernels this process runs, for a cache key or a log line.

    "x86_64 numpy:X86_V3 blas:Haswell" when pinned on an AVX2 CPU. Stage results computed
    under different kernels differ in the last bits (the literal runs: in every digit), so
    a cache shared between pinned and unpinned processes should keep them apart.
    """
    i = info()
    blas = sorted({b["architecture"] or "?" for b in i["blas"] if b["internal_api"] == "openblas"})
    return f"{i['machine']} numpy:{'+'.join(i['numpy']['enabled']) or 'baseline'} blas:{'/'.join(blas) or 'none'}"
