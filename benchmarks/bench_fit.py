"""Time one LWLSPI iteration on pendulum babbling data, with one BLAS thread.

    python benchmarks/bench_fit.py [--quick]

One iteration = successor features, accumulation of all A_k, b_k, the K solves, the
bookkeeping (relative change, TD error, cycle check) and the policy at the successor
states for the next iteration. Each iteration's wall time is recorded by fit in
history_[i]["seconds"]; the one-off work (allocation, weights, the policy-independent part
of A_k) is not part of it. The minimum over iterations is the cost on an idle core, the
median shows the effect of other processes on a shared machine.
"""

import os

# ---- BLAS threading is set once, before numpy is imported -----------------------------
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import sys  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
from threadpoolctl import threadpool_info  # noqa: E402

from lwlspi import LWLSPI  # noqa: E402

# ---- configuration: the paper's pendulum settings (Sec. IV-A) ---------------------------
DT = 1 / 40
U_MAX = 5.0
SIGMA2, W_MIN, GAMMA = 0.125, 0.03, 0.85
QUICK = "--quick" in sys.argv


# ---- data: a small inline RK4 pendulum, m l^2 q'' + mu q' - m g l sin q = tau (19) ----------
def pendulum_babbling(rng, n_samples, n_steps=400):
    m, l, g, mu = 1.0, 1.0, 9.81, 0.01

    def f(x, u):
        return np.stack([x[:, 1], (u - mu * x[:, 1] + m * g * l * np.sin(x[:, 0])) / (m * l * l)], axis=1)

    n_ep = max(1, n_samples // n_steps)
    x = np.column_stack([rng.uniform(-np.pi, np.pi, n_ep), np.zeros(n_ep)])
    X, U, XN = [], [], []
    for _ in range(n_steps):
        u = rng.uniform(-U_MAX, U_MAX, n_ep)
        xn, h = x, DT / 4
        for _ in range(4):
            k1 = f(xn, u)
            k2 = f(xn + h / 2 * k1, u)
            k3 = f(xn + h / 2 * k2, u)
            k4 = f(xn + h * k3, u)
            xn = xn + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        X.append(x)
        U.append(u)
        XN.append(xn)
        x = xn
    X, XN = (np.stack(a, 1).reshape(-1, 2) for a in (X, XN))
    U = np.stack(U, 1).reshape(-1, 1)

    def observe(x):  # wrapped angle and velocity
        return np.column_stack([np.mod(x[:, 0] + np.pi, 2 * np.pi) - np.pi, x[:, 1]])

    j = -np.exp(-((np.cos(X[:, 0]) - 1.0) ** 2)) + 0.01 * U[:, 0] ** 2
    return observe(X), U, observe(XN), j


def iteration_ms(data, n_iter=10, sigma2=SIGMA2, **kw):
    """Per-iteration wall times (ms) of one fit, from history_: (min, median, model).

    The last iteration is left out: it stops before the policy improvement."""
    model = LWLSPI(sigma2=sigma2, w_min=W_MIN, gamma=GAMMA, u_min=[-U_MAX], u_max=[U_MAX],
                   max_iter=n_iter + 1, tol=0.0, **kw).fit(*data)
    t = 1e3 * np.array([h["seconds"] for h in model.history_[:-1]])
    return float(t.min()), float(np.median(t)), model


def main():
    if {"-h", "--help"} & set(sys.argv[1:]):  # the usage, not a benchmark run
        print(__doc__)
        return
    warnings.simplefilter("ignore")
    blas = [(i["internal_api"], i["num_threads"]) for i in threadpool_info()]
    print(f"BLAS thread pools (threadpoolctl): {blas}")
    print(f"OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']} "
          f"OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}, cpu_count={os.cpu_count()}")

    # ---- the headline number: N = 8000, centres by the allocator --------------------
    data = pendulum_babbling(np.random.default_rng(0), 8000)
    ms, med, model = iteration_ms(data, n_iter=20 if QUICK else 60)
    K, M = model.theta_.shape
    ms_e, med_e, _ = iteration_ms(data, n_iter=3 if QUICK else 6, accumulation="einsum")
    print(f"\nN = {data[0].shape[0]}, K = {K} (allocator), M = {M}; min and median over iterations")
    print(f"one iteration, matmul accumulation: {ms:7.2f} ms (median {med:7.2f})   target <= 10 ms")
    print(f"one iteration, einsum accumulation: {ms_e:7.2f} ms (median {med_e:7.2f})   straightforward reference")
    print(f"speed-up over einsum: {ms_e / ms:.1f}x (medians: {med_e / med:.1f}x)")

    # ---- the memory budget at this size: the default (max_memory="2GB") against None ---------
    ms_n, med_n, model_n = iteration_ms(data, n_iter=20 if QUICK else 60, max_memory=None)
    same = model_n.theta_.tobytes() == model.theta_.tobytes()
    print(f"max_memory=None:                    {ms_n:7.2f} ms (median {med_n:7.2f}); default / None: "
          f"{ms / ms_n:.2f}x (medians {med / med_n:.2f}x), theta bit-identical: {same}")

    # ---- scaling with N (allocator's K) and with K (sigma2 varied) ------------------
    print("\niteration time vs N (sigma2 = 0.125, K from the allocator)")
    print(f"{'N':>8} {'K':>5} {'ms/iter':>9} {'median':>9} {'ns/(iter*sample*model)':>23}")
    sizes = [8000, 32000, 128000] if QUICK else [8000, 32000, 128000, 512000]
    for n in sizes:
        d = pendulum_babbling(np.random.default_rng(1), n)
        ms_n, med_n, mdl = iteration_ms(d, n_iter=3 if n > 100000 else 10)
        k = mdl.theta_.shape[0]
        print(f"{n:>8} {k:>5} {ms_n:9.2f} {med_n:9.2f} {1e6 * ms_n / (n * k):23.2f}")

    print("\niteration time vs K (N = 8000, sigma2 varied)")
    print(f"{'sigma2':>8} {'K':>5} {'ms/iter':>9} {'median':>9} {'us/(iter*model)':>16}")
    for s2 in [0.5, 0.25, 0.125, 0.06, 0.03]:
        ms_k, med_k, mdl = iteration_ms(data, n_iter=10, sigma2=s2)
        k = mdl.theta_.shape[0]
        print(f"{s2:>8} {k:>5} {ms_k:9.2f} {med_k:9.2f} {1e3 * ms_k / k:16.1f}")


if __name__ == "__main__":
    main()
