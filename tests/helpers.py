"""Helpers shared by the tests (imported as `from helpers import ...`; pytest collects no test here).

- make_model, pendulum_data, weighted_transitions: small pendulum-like transition data for the
  lwlspi tests (no dependency on sims).
- run_and_sweep: a paths.out holding one run and one sweep of the real pipeline.
- cache_entries, cache_digests: the bytes (or sha256) of every cached stage file under a
  paths.out, hidden folders (locks, temporary writers, profiles) left out.
"""

import hashlib
from pathlib import Path

import numpy as np

from lwlspi import LWLSPI

SMALL = dict(sigma2=0.5, w_min=0.1, gamma=0.85, u_min=[-5.0], u_max=[5.0], max_iter=4, tol=1e-6)


def make_model(**kw):
    """An LWLSPI sized for pendulum_data (SMALL settings; keyword arguments override them)."""
    return LWLSPI(**{**SMALL, **kw})


def weighted_transitions(terminal_every, **kw):
    """pendulum_data(rng 3, **kw) with every `terminal_every`-th sample terminal and integer
    sample weights 0-2 (the first 1): y, u, y_next, j, terminal, weight."""
    y, u, yn, j = pendulum_data(np.random.default_rng(3), **kw)
    N = y.shape[0]
    terminal = np.zeros(N, dtype=bool)
    terminal[::terminal_every] = True
    weight = np.random.default_rng(1).integers(0, 3, N).astype(float)
    weight[0] = 1.0
    return y, u, yn, j, terminal, weight


def run_and_sweep(out: Path, overrides, sweep: str) -> Path:
    """paths.out `out` with one run of the pipeline on `overrides` and one sweep of `sweep`
    (e.g. "noise.level=0,0.1") on top of them (basic launcher). Returns out."""
    from conftest import run_pipeline

    run_pipeline(out, *overrides)
    run_pipeline(out, *overrides, sweep, multirun=True)
    return out


def pendulum_data(rng, n_episodes=4, n_steps=150, dt=0.025, u_max=5.0, obs="angle"):
    """Babbling on q'' = (u - 0.01 q' + 9.81 sin q): returns y, u, y_next, j."""

    def f(x, u):
        return np.stack([x[:, 1], u[:, 0] - 0.01 * x[:, 1] + 9.81 * np.sin(x[:, 0])], axis=1)

    def step(x, u):
        h = dt / 2
        for _ in range(2):
            k1 = f(x, u)
            k2 = f(x + h / 2 * k1, u)
            k3 = f(x + h / 2 * k2, u)
            k4 = f(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    x = np.column_stack([rng.uniform(-np.pi, np.pi, n_episodes), np.zeros(n_episodes)])
    X, U, XN = [], [], []
    for _ in range(n_steps):
        u = rng.uniform(-u_max, u_max, (n_episodes, 1))
        xn = step(x, u)
        X.append(x)
        U.append(u)
        XN.append(xn)
        x = xn
    X, U, XN = (np.stack(a, 1).reshape(-1, a[0].shape[1]) for a in (X, U, XN))

    def observe(x):
        q = np.mod(x[:, 0] + np.pi, 2 * np.pi) - np.pi
        if obs == "cos_sin":
            return np.column_stack([np.cos(x[:, 0]), np.sin(x[:, 0]), x[:, 1]])
        return np.column_stack([q, x[:, 1]])

    j = -np.exp(-((np.cos(X[:, 0]) - 1.0) ** 2)) + 0.01 * U[:, 0] ** 2
    return observe(X), U, observe(XN), j


def cache_entries(out: Path) -> dict[str, bytes]:
    """Every file of every cache entry under paths.out `out` (manifests included), by path
    relative to the cache; hidden folders (.locks, .tmp, .profile, .graph) left out."""
    root = Path(out) / ".cache"
    files = {p.relative_to(root): p for p in sorted(root.rglob("*")) if p.is_file()}
    return {rel.as_posix(): p.read_bytes() for rel, p in files.items()
            if not any(part.startswith(".") for part in rel.parts)}


def cache_digests(out: Path) -> dict[str, str]:
    """sha256 of every file of `cache_entries`."""
    return {k: hashlib.sha256(v).hexdigest() for k, v in cache_entries(out).items()}
