"""What pinning the kernels costs (speed), and what it buys (the same numbers as an AVX2 CPU).

    python benchmarks/bench_kernels.py [--repeats 7] [--out reports/bench/kernels.json]

Speed. One LWLSPI iteration at N = 8000 (bench_fit.py's data and settings) and one
pendulum evaluation batch (sims.rollout of the fitted policy from the 10 test starts, 400
steps: what the evaluate stage runs per policy; best of 3), pinned and unpinned, each in a
fresh Python process that imports pipeline first (as every pipeline process does). Times
are CPU times (one BLAS thread: other processes on a shared machine hardly move them; an
iteration = the CPU time of a 31-iteration fit minus that of a 1-iteration fit, per
iteration), with the wall times beside them (bench_fit.py's per-iteration median). The
two modes are interleaved, the order swapped every repeat, and the median over the
repeats is quoted as a ratio pinned / unpinned (> 1: pinning is slower).

Fingerprint. The default pendulum run ``python -m pipeline trials=3`` (20 literal iterations,
never converged) under several kernel settings, each with an empty cache; `cost` and `t_up`
of every trial are compared at full precision with the pinned default:

    pinned          the default: numpy X86_V3 (AVX2) loops, OpenBLAS Haswell
    avx2_explicit   NPY_ENABLE_CPU_FEATURES=X86_V3: numpy's AVX2 path asked for by name
    avx2_only_cpu   unpinned, AVX-512 disabled, OPENBLAS_CORETYPE=Zen: what an AVX2-only
                    AMD CPU picks by itself (simulated on this CPU)
    unpinned        LWLSPI_PIN_KERNELS=0: this CPU's own choice
    numpy_only      unpinned OpenBLAS (this CPU's core), numpy's AVX2 loops
    blas_only       unpinned numpy (this CPU's loops), OpenBLAS Haswell
    no_avx2_cpu     numpy baseline (X86_V2) loops and OpenBLAS Sandybridge: a CPU without
                    AVX2, which pinning cannot bring onto the AVX2 path (simulated)

Every variant's kernels are read back from its provenance.json. Values of the pinning
variables set in the calling shell are ignored (each variant sets its own). Results go to
--out (JSON) and are printed.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PIN_VARS = ("LWLSPI_PIN_KERNELS", "NPY_DISABLE_CPU_FEATURES", "NPY_ENABLE_CPU_FEATURES",
            "OPENBLAS_CORETYPE")
AVX512 = "X86_V4 AVX512_ICL AVX512_SPR"
MODES = {"pinned": {}, "unpinned": {"LWLSPI_PIN_KERNELS": "0"}}
VARIANTS = {
    "pinned": {},
    "avx2_explicit": {"NPY_ENABLE_CPU_FEATURES": "X86_V3"},
    "avx2_only_cpu": {"LWLSPI_PIN_KERNELS": "0", "NPY_DISABLE_CPU_FEATURES": AVX512,
                      "OPENBLAS_CORETYPE": "Zen"},
    "unpinned": {"LWLSPI_PIN_KERNELS": "0"},
    "numpy_only": {"LWLSPI_PIN_KERNELS": "0", "NPY_DISABLE_CPU_FEATURES": AVX512},
    "blas_only": {"LWLSPI_PIN_KERNELS": "0", "OPENBLAS_CORETYPE": "Haswell"},
    "no_avx2_cpu": {"LWLSPI_PIN_KERNELS": "0", "NPY_DISABLE_CPU_FEATURES": "X86_V3 " + AVX512,
                    "OPENBLAS_CORETYPE": "Sandybridge"},
}
FINGERPRINT_RUN = ["trials=3"]
# CPU time (process_time: one thread, so other processes on the machine hardly move it), and the
# wall time of the same work
KEYS = ("fit_iteration_ms", "rollout_ms", "fit_iteration_wall_ms", "rollout_wall_ms")


def env_with(settings: dict) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in PIN_VARS}
    env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p))
    env.update(settings)
    return env


# ---- the child: one timed measurement in a fresh process -------------------------------------
def child() -> None:
    import pipeline  # noqa: F401  (first: the pinning, before numpy loads)

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import warnings

    import numpy as np
    from bench_fit import GAMMA, SIGMA2, U_MAX, W_MIN, pendulum_babbling

    import sims
    from lwlspi import LWLSPI
    from pipeline import kernels

    warnings.simplefilter("ignore")
    data = pendulum_babbling(np.random.default_rng(0), 8000)

    def fit(n_iter):  # CPU seconds of a whole fit: the one-off work cancels in a difference
        t0 = time.process_time()
        model = LWLSPI(sigma2=SIGMA2, w_min=W_MIN, gamma=GAMMA, u_min=[-U_MAX], u_max=[U_MAX],
                       max_iter=n_iter, tol=0.0).fit(*data)
        return time.process_time() - t0, model

    (c1, m1), (c9, model) = fit(1), fit(31)
    wall = [h["seconds"] for h in model.history_[:-1]]  # as bench_fit.py: the last one stops early
    pend = sims.make_system("pendulum")
    x0 = pend.test_starts()
    cpu, elapsed = [], []
    for _ in range(3):
        t0, w0 = time.process_time(), time.perf_counter()
        sims.rollout(pend, model.policy, x0, 400)
        cpu.append(time.process_time() - t0)
        elapsed.append(time.perf_counter() - w0)
    info = kernels.info()
    print(json.dumps({
        "fit_iteration_ms": 1e3 * (c9 - c1) / (model.n_iter_ - m1.n_iter_),
        "fit_iteration_wall_ms": 1e3 * statistics.median(wall),
        "rollout_ms": 1e3 * min(cpu), "rollout_wall_ms": 1e3 * min(elapsed),
        "n_models": int(model.theta_.shape[0]), "numpy_enabled": info["numpy"]["enabled"],
        "blas": [b["architecture"] for b in info["blas"]]}))


def measure(mode: str) -> dict:
    proc = subprocess.run([sys.executable, __file__, "--child"], env=env_with(MODES[mode]),
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"the {mode} child failed:\n{proc.stderr}")
    return json.loads(proc.stdout.splitlines()[-1])


def speed(repeats: int) -> dict:
    runs = {mode: [] for mode in MODES}
    for r in range(repeats):
        for mode in (list(MODES) if r % 2 == 0 else list(MODES)[::-1]):
            runs[mode].append(measure(mode))
    out = {"repeats": repeats, "modes": {}}
    for mode, rs in runs.items():
        out["modes"][mode] = {
            "kernels": {"numpy_enabled": rs[0]["numpy_enabled"], "blas": rs[0]["blas"]},
            "n_models": rs[0]["n_models"],
            **{f"{k}_median": statistics.median(x[k] for x in rs) for k in KEYS},
            **{f"{k}_all": [x[k] for x in rs] for k in KEYS},
        }
    p, u = out["modes"]["pinned"], out["modes"]["unpinned"]
    keys = KEYS
    out["ratio_pinned_over_unpinned"] = {k: p[f"{k}_median"] / u[f"{k}_median"] for k in keys}
    # the same from each repeat's pair (neighbours in time, so they share the machine's load)
    out["ratio_paired_median"] = {
        k: statistics.median(a / b for a, b in zip(p[f"{k}_all"], u[f"{k}_all"], strict=True))
        for k in keys}
    # the fastest process of each mode: the cost on an idle core (as bench_fit.py quotes it)
    out["ratio_of_minima"] = {k: min(p[f"{k}_all"]) / min(u[f"{k}_all"]) for k in keys}
    return out


# ---- the fingerprint: the default pipeline run under each kernel setting ---------------------
def fingerprint(tmp: Path) -> dict:
    import polars as pl

    out = {"command": "python -m pipeline " + " ".join(FINGERPRINT_RUN), "variants": {}}
    for name, settings in VARIANTS.items():
        folder = tmp / name
        cmd = [sys.executable, "-m", "pipeline", *FINGERPRINT_RUN, f"paths.out={folder}"]
        proc = subprocess.run(cmd, env=env_with(settings), cwd=ROOT, capture_output=True,
                              text=True, timeout=900)
        if proc.returncode != 0:
            raise RuntimeError(f"{name}: {' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
        (metrics,) = folder.glob("outputs/*/*/metrics.parquet")
        (prov,) = folder.glob("outputs/*/*/provenance.json")
        k = json.loads(prov.read_text())["kernels"]
        m = pl.read_parquet(metrics).sort("trial")
        out["variants"][name] = {
            "settings": settings, "numpy_enabled": k["numpy"]["enabled"],
            "blas": [b["architecture"] for b in k["blas"]], "avx2_path": k["avx2_path"],
            "cost": [repr(float(v)) for v in m["cost"]],
            "t_up": [repr(float(v)) for v in m["t_up"]],
            "cost_mean": float(m["cost"].mean()),
        }
    ref = out["variants"]["pinned"]
    for v in out["variants"].values():
        v["same_as_pinned"] = v["cost"] == ref["cost"] and v["t_up"] == ref["t_up"]
    return out


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        import platform

        return platform.processor() or platform.machine()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench" / "kernels.json"))
    args = ap.parse_args()
    if args.repeats < 5:
        ap.error("--repeats must be >= 5 (the median of fewer is too noisy on a shared machine)")

    git = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT, capture_output=True,
                         text=True).stdout.strip() or f"not a git checkout: {ROOT}"
    doc = {"cpu": cpu_model(), "cpu_count": os.cpu_count(), "git": git,
           "load_average_before": os.getloadavg()[0]}
    doc["speed"] = speed(args.repeats)
    doc["load_average_after"] = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench_kernels_") as tmp:
        doc["fingerprint"] = fingerprint(Path(tmp))

    from pipeline.io import write_json

    write_json(args.out, doc)
    s = doc["speed"]
    print(f"{doc['cpu']}, {doc['cpu_count']} CPUs, git {git}; median of {s['repeats']} fresh "
          "processes each")
    print(f"{'':<10} {'kernels':<56} {'fit iteration ms':>17} {'rollout ms':>11}  (CPU; wall)")
    for mode, m in s["modes"].items():
        kern = f"numpy {'+'.join(m['kernels']['numpy_enabled'])}, BLAS {'/'.join(m['kernels']['blas'])}"
        print(f"{mode:<10} {kern:<56} {m['fit_iteration_ms_median']:>8.2f};{m['fit_iteration_wall_ms_median']:>7.2f}"
              f" {m['rollout_ms_median']:>6.1f};{m['rollout_wall_ms_median']:>5.1f}")
    print("pinned / unpinned        fit iteration (CPU; wall)   rollout (CPU; wall)")
    for name, r in (("ratio of the medians", s["ratio_pinned_over_unpinned"]),
                    ("median of paired ratios", s["ratio_paired_median"]),
                    ("ratio of the minima", s["ratio_of_minima"])):
        print(f"  {name:<24} {r['fit_iteration_ms']:>8.3f}; {r['fit_iteration_wall_ms']:.3f}"
              f"       {r['rollout_ms']:>10.3f}; {r['rollout_wall_ms']:.3f}")
    print(f"  load average {doc['load_average_before']:.1f} -> {doc['load_average_after']:.1f} "
          f"on {doc['cpu_count']} CPUs (other processes: they spread the wall times)")
    f = doc["fingerprint"]
    print(f"\nfingerprint: {f['command']}, cost of each trial (full precision)")
    for name, v in f["variants"].items():
        same = "= pinned" if v["same_as_pinned"] else "differs"
        kern = f"numpy {'+'.join(v['numpy_enabled']) or 'baseline'}, BLAS {'/'.join(v['blas'])}"
        print(f"{name:<14} {kern:<42} {same:<8} cost {' '.join(v['cost'])}")
    print(f"\nwritten: {args.out}")


if __name__ == "__main__":
    if "--child" in sys.argv:
        child()
    else:
        main()
