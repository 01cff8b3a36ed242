"""Time one iteration of every LWLSPI variant of docs/beyond.md and of global LSPI, one BLAS thread.

    python benchmarks/bench_variants.py [--quick]

Same data and the same definition of "one iteration" as benchmarks/bench_fit.py (its
pendulum babbling, N = 8000, per-iteration wall times from history_, the last iteration
left out). Each variant is timed on the same data with the paper's sigma2 so the numbers
compare with bench_fit's headline; a variant that changes K (obs_scale with another
sigma2) is also timed at its own K. The selection switch costs nothing per iteration: its
cost (one Bellman residual per iterate, after the iteration) is reported per fit.
"""

import os

# ---- BLAS threading is set once, before numpy is imported -----------------------------
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_fit import GAMMA, SIGMA2, U_MAX, W_MIN, pendulum_babbling  # noqa: E402

from baselines.global_lspi import GlobalLSPI  # noqa: E402
from lwlspi import LWLSPI  # noqa: E402

QUICK = "--quick" in sys.argv

# ---- configuration: the variants (keyword switches of LWLSPI) --------------------------
VARIANTS = {
    "literal (Algorithm 1)": {},
    "damping=0.5": {"damping": 0.5},
    "evaluation=blended": {"evaluation": "blended"},
    "obs_scale=std, sigma2=0.05": {"obs_scale": "std", "sigma2": 0.05},
    "obs_scale=std, sigma2=0.05, blended": {"obs_scale": "std", "sigma2": 0.05, "evaluation": "blended"},
}


def iteration_ms(data, n_iter, **kw):
    """(min, median) ms per iteration, K, and the whole fit's wall time in s."""
    params = dict(sigma2=SIGMA2, w_min=W_MIN, gamma=GAMMA, u_min=[-U_MAX], u_max=[U_MAX],
                  max_iter=n_iter + 1, tol=0.0)
    params.update(kw)
    t0 = time.perf_counter()
    model = LWLSPI(**params).fit(*data)
    wall = time.perf_counter() - t0
    t = 1e3 * np.array([h["seconds"] for h in model.history_[:-1]])
    return float(t.min()), float(np.median(t)), model.theta_.shape[0], wall


def main():
    if {"-h", "--help"} & set(sys.argv[1:]):  # the usage, not a benchmark run
        print(__doc__)
        return
    warnings.simplefilter("ignore")
    data = pendulum_babbling(np.random.default_rng(0), 8000)
    n_iter = 10 if QUICK else 40

    # ---- per-iteration cost of each switch -------------------------------------------
    print(f"N = {data[0].shape[0]}, {n_iter} timed iterations per variant; min and median")
    print(f"{'variant':44s} {'K':>5} {'ms/iter':>9} {'median':>9} {'vs literal':>11}")
    base = None
    for name, kw in VARIANTS.items():
        ms, med, K, _ = iteration_ms(data, n_iter, **kw)
        base = base or ms
        print(f"{name:44s} {K:>5} {ms:9.2f} {med:9.2f} {ms / base:10.2f}x")

    # ---- selection: a per-fit cost, not per iteration ---------------------------------
    _, _, _, wall_last = iteration_ms(data, 20)
    _, _, _, wall_sel = iteration_ms(data, 20, select_iterate="train")
    print(f"\nselect_iterate='train', 21 iterates: fit {wall_sel:.2f} s vs {wall_last:.2f} s "
          f"(+{1e3 * (wall_sel - wall_last) / 21:.1f} ms per iterate scored)")

    # ---- iterations to converge: blended needs many more, each as cheap ---------------
    m = LWLSPI(sigma2=0.05, w_min=W_MIN, gamma=0.9, u_min=[-U_MAX], u_max=[U_MAX], max_iter=1000,
               obs_scale="std", evaluation="blended")
    t0 = time.perf_counter()
    m.fit(*data)
    print(f"gamma 0.9, blended, obs_scale=std, sigma2 0.05 (bench_fit's raw-angle data, so not "
          f"best_pendulum's cos_sin reading): {m.n_iter_} iterations, converged "
          f"{m.converged_}, whole fit {time.perf_counter() - t0:.2f} s")

    # ---- global LSPI: one dense LSTD over all features --------------------------------
    for n_c in ([9] if QUICK else [9, 15]):
        g = GlobalLSPI(gamma=GAMMA, u_min=-U_MAX, u_max=U_MAX, n_centres=n_c, max_iter=6, tol=0.0).fit(*data)
        t = 1e3 * np.array([h["seconds"] for h in g.history_[:-1]])
        print(f"global LSPI, {n_c}x{n_c} grid, {g.n_features_} features: {t.min():.1f} ms/iter "
              f"(median {np.median(t):.1f}) = {t.min() / base:.0f}x literal")


if __name__ == "__main__":
    main()
