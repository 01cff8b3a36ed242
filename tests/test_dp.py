"""Properties of the dynamic-programming limit baseline (baselines.dp)."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.dp import Axis, FiniteHorizonDP, NotSolvedError, _interpolation_matrix, box_actions

# ----------------------------------------------------------------------------
# A linear-quadratic problem: the double integrator, with its Riccati solution
# ----------------------------------------------------------------------------


class DoubleIntegrator:
    """p'' = u, exactly discretised; j = p^2 + v^2 + r u^2 (>= 0)."""

    n_state, n_obs, n_act = 2, 2, 1
    dt = 0.1
    r = 0.1
    u_min, u_max = np.array([-4.0]), np.array([4.0])
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[dt**2 / 2], [dt]])

    def step(self, x, u):
        return x @ self.A.T + u @ self.B.T

    def observe(self, x):
        return x

    def cost(self, x, u):
        return x[..., 0] ** 2 + x[..., 1] ** 2 + self.r * u[..., 0] ** 2


def riccati_cost(sys, x0, T):
    """Finite-horizon LQR cost of sum_{t<T} j(x_t, u_t) dt from x0, P_T = 0."""
    Q, R = np.eye(2) * sys.dt, np.array([[sys.r]]) * sys.dt
    A, B = sys.A, sys.B
    P = np.zeros((2, 2))
    for _ in range(T):
        # K = (R + B'PB)^-1 B'PA ;  P <- Q + A'P(A - BK)
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    return float(x0 @ P @ x0)


@pytest.fixture(scope="module")
def lq_dp():
    sys = DoubleIntegrator()
    axes = [Axis.linear(-1.5, 1.5, 121), Axis.linear(-1.5, 1.5, 121)]
    return FiniteHorizonDP(sys, 30, axes, box_actions(sys.u_min, sys.u_max, 161)).solve()


def test_lq_value_and_rollout_approach_riccati(lq_dp):
    sys, T = lq_dp.system, lq_dp.horizon
    x0 = np.array([1.0, 0.0])
    J_lqr = riccati_cost(sys, x0, T)
    roll = lq_dp.rollout(x0[None])
    J_roll = roll.cost.sum() * sys.dt
    # A feasible policy on the true system can never beat the optimum ...
    assert J_roll >= J_lqr - 1e-12
    # ... and on a fine grid the DP comes within 1 %, in value and in rollout.
    assert J_roll == pytest.approx(J_lqr, rel=0.01)
    assert lq_dp.value(x0[None], 0)[0] == pytest.approx(J_lqr, rel=0.01)
    # The look-ahead rollout realises the value it predicts.
    assert J_roll == pytest.approx(lq_dp.value(x0[None], 0)[0], rel=0.01)
    # The grid error shrinks under refinement.
    coarse = FiniteHorizonDP(sys, T, [Axis.linear(-1.5, 1.5, 31)] * 2, box_actions(-4, 4, 41)).solve()
    assert abs(coarse.value(x0[None])[0] - J_lqr) > 2 * abs(lq_dp.value(x0[None])[0] - J_lqr)


def test_terminal_value_zero_and_nonnegative_cost_monotone_in_horizon(lq_dp):
    V = lq_dp.V_
    assert np.all(V[-1] == 0.0)
    # j >= 0: more remaining horizon never costs less, exactly, node by node.
    assert np.all(np.diff(V, axis=0) <= 1e-12)


# ----------------------------------------------------------------------------
# The pendulum of Sec. IV-A
# ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pendulum():
    sims = pytest.importorskip("sims")
    return sims.Pendulum()


@pytest.fixture(scope="module")
def pend_dp(pendulum):
    axes = [Axis.angle(51), Axis.linear(-8.0, 8.0, 51)]
    return FiniteHorizonDP(pendulum, 400, axes, box_actions(-5.0, 5.0, 11)).solve()


def test_bellman_increments_stay_inside_the_cost_range(pend_dp):
    # j in [-1, 1] at u = 0 and j >= -1 always: by monotonicity of the backup the
    # per-step increments V_t - V_{t+1} lie in [-dt, dt], and their sup (inf) can
    # only fall (rise) as the remaining horizon grows.
    dt = pend_dp.system.dt
    inc = pend_dp.V_[:-1] - pend_dp.V_[1:]
    assert inc.min() >= -dt - 1e-12 and inc.max() <= dt + 1e-12
    hi, lo = inc.max(axis=1), inc.min(axis=1)
    assert np.all(np.diff(hi) >= -1e-12)  # sup increment non-decreasing in t
    assert np.all(np.diff(lo) <= 1e-12)  # inf increment non-increasing in t


def test_pendulum_dp_beats_zero_policy_and_swings_up(pendulum, pend_dp):
    import sims

    x0 = pendulum.test_starts()
    zero = sims.rollout(pendulum, lambda y: np.zeros((y.shape[0], 1)), x0, 400)
    dp_roll = pend_dp.rollout(x0)
    m_zero, m_dp = sims.metrics(pendulum, zero), sims.metrics(pendulum, dp_roll)
    assert m_dp["cost"].mean() < m_zero["cost"].mean() - 5.0
    # From hanging down (q = pi) it must pump energy: several swings, then balance.
    bottom = sims.metrics(pendulum, pend_dp.rollout(np.array([[np.pi, 0.0]])))
    assert bottom["t_up"][0] > 5.0
    assert np.all(np.abs(dp_roll.action) <= 5.0)


def test_pendulum_rollout_matches_predicted_value(pendulum, pend_dp):
    x0 = pendulum.test_starts()
    realised = pend_dp.rollout(x0).cost.sum(axis=1) * pendulum.dt
    predicted = pend_dp.value(x0, 0)
    assert np.abs(realised.mean() - predicted.mean()) < 0.05 * np.abs(predicted.mean())


def test_discount_bounds_value_and_controller_counts_time(pendulum):
    axes = [Axis.angle(31), Axis.linear(-8.0, 8.0, 31)]
    dp = FiniteHorizonDP(pendulum, 40, axes, box_actions(-5, 5, 5), discount=0.85).solve()
    # |V| <= max |c| / (1 - gamma) with |j| <= 1 + w_tau 25
    bound = (1 + 7.5e-4 * 25) * pendulum.dt / (1 - 0.85)
    assert np.abs(dp.V_).max() <= bound
    ctrl = dp.controller()
    x = pendulum.test_starts()[:2]
    for t in range(40):
        u = ctrl(x)
        np.testing.assert_array_equal(u, dp.act(x, t))
        x = pendulum.step(x, u)
    with pytest.raises(RuntimeError, match="reset"):
        ctrl(x)


@pytest.mark.parametrize("block_rows", [1, 23, 10**9])  # one node, 4 nodes (a short last block), all
def test_blocked_solve_equals_one_product_over_all_pairs(pendulum, monkeypatch, block_rows):
    # The backups run in blocks of (node, action) pairs: the same bytes as the recursion
    # with one interpolation matrix over all pairs, whatever the block size.
    monkeypatch.setattr("baselines.dp.BLOCK_ROWS", block_rows)
    axes = (Axis.angle(13), Axis.linear(-8.0, 8.0, 11))
    U = box_actions(-5.0, 5.0, 5)
    gamma, h, K = 0.9, 2, 4
    terminal = lambda x: x[:, 1] ** 2 - np.cos(x[:, 0])  # noqa: E731
    dp = FiniteHorizonDP(pendulum, h * K, axes, U, discount=gamma, hold=h, terminal_cost=terminal).solve()

    X = np.stack([m.reshape(-1) for m in np.meshgrid(*[a.nodes for a in axes], indexing="ij")], axis=1)
    N, A = X.shape[0], U.shape[0]
    x, u = np.repeat(X, A, axis=0), np.tile(U, (N, 1))
    c = np.zeros(N * A)
    for i in range(h):
        c += gamma**i * pendulum.cost(x, u) * pendulum.dt
        x = pendulum.step(x, u)
    Pm = _interpolation_matrix(axes, x)
    V, pol = np.zeros((K + 1, N)), np.empty((K, N), dtype=np.int32)
    V[K] = terminal(X)
    for k in range(K - 1, -1, -1):
        Qk = c.reshape(N, A) + gamma**h * (Pm @ V[k + 1]).reshape(N, A)
        pol[k] = Qk.argmin(axis=1)
        V[k] = Qk[np.arange(N), pol[k]]
    assert dp.V_.tobytes() == V.tobytes()
    assert dp.policy_index_.dtype == pol.dtype and dp.policy_index_.tobytes() == pol.tobytes()
    assert dp.nodes_.tobytes() == X.tobytes()


# ----------------------------------------------------------------------------
# Interpolation and validation
# ----------------------------------------------------------------------------


def test_interpolation_reproduces_affine_functions_and_wraps():
    axes = (Axis.linear(-1, 2, 7), Axis.angle(12), Axis.discrete([0, 1]))
    mesh = np.meshgrid(*[a.nodes for a in axes], indexing="ij")
    nodes = np.stack([m.reshape(-1) for m in mesh], axis=1)
    f = 3 * nodes[:, 0] - 2 + 5 * nodes[:, 2]
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-1, 2, 50), rng.uniform(-10, 10, 50), rng.integers(0, 2, 50)])
    Pm = _interpolation_matrix(axes, X)
    np.testing.assert_allclose(Pm.sum(axis=1).A1, 1.0)
    np.testing.assert_allclose(Pm @ f, 3 * X[:, 0] - 2 + 5 * X[:, 2])
    g = np.cos(nodes[:, 1])
    shifted = X + np.array([0, 2 * np.pi, 0])
    np.testing.assert_allclose(Pm @ g, _interpolation_matrix(axes, shifted) @ g)


def test_validation_errors_name_the_bad_value(pendulum):
    axes = [Axis.angle(11), Axis.linear(-8, 8, 11)]
    with pytest.raises(ValueError, match="discount must be in"):
        FiniteHorizonDP(pendulum, 10, axes, box_actions(-5, 5, 3), discount=1.5).solve()
    with pytest.raises(ValueError, match="one Axis per state dimension"):
        FiniteHorizonDP(pendulum, 10, axes[:1], box_actions(-5, 5, 3)).solve()
    with pytest.raises(ValueError, match="hold must"):
        FiniteHorizonDP(pendulum, 10, axes, box_actions(-5, 5, 3), hold=3).solve()
    with pytest.raises(NotSolvedError):
        FiniteHorizonDP(pendulum, 10, axes, box_actions(-5, 5, 3)).value(np.zeros((1, 2)))


@pytest.mark.parametrize(("actions", "message"), [
    (box_actions(-50.0, 50.0, 11), r"command box, u_min = \[-5.\] to u_max = \[5.\] .* got actions "
                                   r"from \[-50.\] to \[50.\]"),
    (np.array([[0.0], [5.5]]), r"first outside: row 1, \[5.5\]"),
    (np.array([[0.0], [np.nan]]), r"actions must be finite, got \[nan\] in row 1"),
])
def test_actions_outside_the_system_box_are_refused(pendulum, actions, message):
    # the rollout applies the commands as given: +-50 N m on the +-5 N m pendulum gave a
    # better-than-possible "limit"
    axes = [Axis.angle(11), Axis.linear(-8, 8, 11)]
    with pytest.raises(ValueError, match=message):
        FiniteHorizonDP(pendulum, 10, axes, actions).solve()


def test_actions_on_the_bounds_up_to_rounding_are_accepted(pendulum):
    axes = [Axis.angle(11), Axis.linear(-8, 8, 11)]
    rounded = box_actions(-5.0, 5.0, 3) * (1 + 1e-12)
    dp = FiniteHorizonDP(pendulum, 4, axes, rounded).solve()
    assert dp.n_actions_ == 3


def test_rollout_refuses_a_non_finite_or_misshapen_start(pend_dp):
    with pytest.raises(ValueError, match=r"x0 must be finite: run 1 starts at \[nan  0.\]"):
        pend_dp.rollout(np.array([[0.0, 0.0], [np.nan, 0.0]]), n_steps=2)
    with pytest.raises(ValueError, match=r"x0 must have shape \(n, 2\)"):
        pend_dp.rollout(np.zeros((1, 3)), n_steps=2)
