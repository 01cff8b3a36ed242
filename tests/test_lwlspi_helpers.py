"""Small pendulum-like transition data shared by the lwlspi tests (no dependency on sims)."""

import numpy as np

from lwlspi import LWLSPI

SMALL = dict(sigma2=0.5, w_min=0.1, gamma=0.85, u_min=[-5.0], u_max=[5.0], max_iter=4, tol=1e-6)


def make_model(**kw):
    """An LWLSPI sized for pendulum_data (SMALL settings; keyword arguments override them)."""
    return LWLSPI(**{**SMALL, **kw})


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


def test_pendulum_data_is_consistent_transitions():
    y, u, y_next, j = pendulum_data(np.random.default_rng(0), n_episodes=2, n_steps=20)
    assert y.shape == (40, 2) and u.shape == (40, 1) and j.shape == (40,)
    # episodes are in order: each successor is the next sample's observation
    np.testing.assert_array_equal(y_next[:19], y[1:20])
    assert np.all(np.abs(u) <= 5.0)
