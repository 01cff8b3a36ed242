"""LQR oracle: on linear-quadratic problems LWLSPI must recover the discounted Riccati gain."""

import warnings

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from lwlspi import LWLSPI

GAMMA = 0.99


def riccati_gain(A, B, Qc, Rc, gamma):
    P = solve_discrete_are(np.sqrt(gamma) * A, np.sqrt(gamma) * B, Qc, Rc)
    return gamma * np.linalg.solve(Rc + gamma * B.T @ P @ B, B.T @ P @ A)


def double_integrator(rng, n=500):
    dt = 0.02
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[0.5 * dt**2], [dt]])
    Qc = dt * np.diag([1.0, 0.1])
    Rc = np.array([[0.1 * dt]])
    x = rng.uniform(-1.1, 1.1, (n, 2))
    u = rng.uniform(-10, 10, (n, 1))
    return A, B, Qc, Rc, x, u


def two_input_system(rng, n=1500):
    dt = 0.05
    A = np.eye(3) + dt * np.array([[0.0, 1.0, 0.0], [-0.5, -0.1, 0.3], [0.0, 0.2, -0.4]])
    B = dt * np.array([[0.0, 0.0], [1.0, 0.2], [0.1, 1.0]])
    Qc = dt * np.diag([1.0, 0.2, 0.5])
    Rc = dt * np.array([[0.2, 0.02], [0.02, 0.1]])
    x = rng.uniform(-1.0, 1.0, (n, 3))
    u = rng.uniform(-5, 5, (n, 2))
    return A, B, Qc, Rc, x, u


def fit(system, sigma2, w_min, seed=0):
    rng = np.random.default_rng(seed)
    A, B, Qc, Rc, x, u = system(rng)
    x_next = x @ A.T + u @ B.T
    j = np.einsum("ni,ij,nj->n", x, Qc, x) + np.einsum("ni,ij,nj->n", u, Rc, u)
    Q = u.shape[1]
    model = LWLSPI(sigma2=sigma2, w_min=w_min, gamma=GAMMA, u_min=[-1e4] * Q, u_max=[1e4] * Q,
                   max_iter=30, tol=1e-9, ridge=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.fit(x, u, x_next, j)
    return model, riccati_gain(A, B, Qc, Rc, GAMMA), x


def policy_jacobian(model, states, h=1e-3):
    """d pi / d y at each state by central differences: (n, Q, R)."""
    n, R = states.shape
    cols = []
    for r in range(R):
        e = np.zeros(R)
        e[r] = h
        cols.append((model.policy(states + e) - model.policy(states - e)) / (2 * h))
    return np.stack(cols, axis=2)


@pytest.mark.parametrize("system", [double_integrator, two_input_system])
def test_one_wide_model_matches_riccati_gain(system):
    model, K_star, _ = fit(system, sigma2=1e6, w_min=0.5)
    assert model.centres_.shape[0] == 1
    assert model.converged_
    states = np.random.default_rng(1).uniform(-0.8, 0.8, (5, model.n_obs_))
    J = policy_jacobian(model, states)
    np.testing.assert_allclose(J, np.broadcast_to(-K_star, J.shape), rtol=0.01, atol=0.01 * np.abs(K_star).max())
    # the policy is linear: no offset at the origin
    assert np.all(np.abs(model.policy(np.zeros((1, model.n_obs_)))) < 1e-6 * np.abs(K_star).max())


@pytest.mark.parametrize("system,sigma2", [(double_integrator, 0.02), (two_input_system, 0.15)])
def test_many_local_models_each_match_riccati_gain(system, sigma2):
    model, K_star, x = fit(system, sigma2=sigma2, w_min=0.3)
    assert model.centres_.shape[0] >= 25
    # every local model's greedy gain -(L^u)^-1 L^y equals the Riccati gain ...
    L_u, L_y, l_1 = model.local_derivatives()
    gains = -np.linalg.solve(L_u, L_y)
    np.testing.assert_allclose(gains, np.broadcast_to(-K_star, gains.shape), rtol=0.01,
                               atol=0.01 * np.abs(K_star).max())
    # ... and so does the blended policy's Jacobian at states spread over the data
    states = x[:: max(1, x.shape[0] // 10)][:10] * 0.9
    J = policy_jacobian(model, states)
    np.testing.assert_allclose(J, np.broadcast_to(-K_star, J.shape), rtol=0.01, atol=0.01 * np.abs(K_star).max())
