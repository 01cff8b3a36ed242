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


# ----------------------------------------------------------------------------
# Bad input is refused with a message naming the parameter and the fix
# ----------------------------------------------------------------------------


class Lin1:
    """x' = x + u dt, j = x^2 + u^2: a one-state system for the input checks."""

    n_state, dt = 1, 0.1
    u_min, u_max = np.array([-1.0]), np.array([1.0])

    def step(self, x, u):
        return x + u * self.dt

    def cost(self, x, u):
        return x[:, 0] ** 2 + u[:, 0] ** 2


AX1, U1 = [Axis.linear(-2, 2, 41)], box_actions(-1, 1, 21)


@pytest.mark.parametrize(("axis", "message"), [
    (Axis.linear(-8, np.inf, 5), r"axis 0: lo and hi must be finite, got lo=-8.0, hi=inf .* fix: bound"),
    (Axis.linear(-np.inf, 2, 5), r"axis 0: lo and hi must be finite, got lo=-inf"),
    (Axis.discrete([0.0, np.nan]), r"axis 0: discrete values must be finite, got \(0.0, nan\)"),
    (Axis(-2.0, 2.0, 2.7), r"axis 0: n must be a whole number of nodes, got 2.7; fix"),
    (Axis.linear(-2, 2, 2.7), r"axis 0: n must be a whole number of nodes, got 2.7"),
    (Axis(values=()), r"axis 0: a discrete axis needs at least one value"),
])
def test_a_non_finite_or_fractional_axis_is_refused(axis, message):
    # an infinite end or a NaN value made every V_ NaN: a silently wrong "limit"
    with pytest.raises(ValueError, match=message):
        FiniteHorizonDP(Lin1(), 4, [axis], U1).solve()


def test_an_empty_discrete_axis_is_refused():
    with pytest.raises(ValueError, match=r"Axis.discrete needs at least one value.*fix"):
        Axis.discrete([])


@pytest.mark.parametrize(("kw", "message"), [
    ({"horizon": float("nan")}, r"horizon must be a positive integer of sample periods, got nan; fix"),
    ({"horizon": None}, r"horizon must be a positive integer of sample periods, got None; fix"),
    ({"discount": None}, r"discount must be in \(0, 1\], got None; fix"),
    ({"discount": "x"}, r"discount must be in \(0, 1\], got 'x'; fix"),
    ({"terminal_cost": lambda X: np.zeros(3)}, r"terminal_cost must return one value per state, shape "
                                               r"\(41,\) .* got shape \(3,\); fix"),
    ({"terminal_cost": lambda X: np.full(len(X), np.nan)}, r"terminal_cost must be finite, got nan at "
                                                           r"grid node 0 .* fix"),
])
def test_bad_solve_arguments_name_the_parameter_and_the_fix(kw, message):
    kw = {"horizon": 4, **kw}
    with pytest.raises(ValueError, match=message):
        FiniteHorizonDP(Lin1(), kw.pop("horizon"), AX1, U1, **kw).solve()


@pytest.mark.parametrize(("args", "message"), [
    ((-1, 1, 2.5), r"need n >= 2 actions per dimension .* a whole number, got 2.5; fix"),
    (([-1, -1], [1], 3), r"u_min and u_max must have one bound per action dimension each, got shapes "
                         r"\(2,\) and \(1,\); fix"),
    ((np.nan, 1, 3), r"u_min and u_max must be finite"),
])
def test_bad_box_actions_are_refused(args, message):
    with pytest.raises(ValueError, match=message):
        box_actions(*args)


@pytest.fixture(scope="module")
def lin_dp():
    return FiniteHorizonDP(Lin1(), 4, AX1, U1).solve()


@pytest.mark.parametrize(("call", "message"), [
    (lambda dp: dp.value([[0.5, 0.2]]), r"x must be states of shape \(n, 1\) .* got shape \(1, 2\); fix"),
    (lambda dp: dp.value([[np.nan]]), r"x must be finite, got \[nan\] in row 0 .* fix"),
    (lambda dp: dp.act([[np.nan]], 0), r"x must be finite, got \[nan\] in row 0"),
    (lambda dp: dp.act([[0.5, 0.2]], 0), r"x must be states of shape \(n, 1\)"),
    (lambda dp: dp.act([[0.5]], -1), r"t must be a whole multiple of hold=1 in \[0, 3\], got -1; fix"),
    (lambda dp: dp.act([[0.5]], 4), r"t must be a whole multiple of hold=1 in \[0, 3\], got 4"),
    (lambda dp: dp.act([[0.5]], 1.5), r"t must be a whole multiple of hold=1 in \[0, 3\], got 1.5"),
    (lambda dp: dp.controller()(np.array([[np.nan]])), r"x must be finite"),
    (lambda dp: dp.rollout([[0.5]], -1), r"n_steps must be a whole number in \[0, horizon=4\], got -1; fix"),
    (lambda dp: dp.rollout([[0.5]], 2.7), r"n_steps must be a whole number in \[0, horizon=4\], got 2.7"),
])
def test_bad_run_time_input_is_refused(lin_dp, call, message):
    # a 2-column state for a 1-state system, a NaN state or t=-1 gave a silent answer; t=T an IndexError
    with pytest.raises(ValueError, match=message):
        call(lin_dp)


def test_a_whole_float_t_is_the_int_t(lin_dp):
    x = np.array([[0.5], [-1.3]])
    np.testing.assert_array_equal(lin_dp.act(x, np.float64(3.0)), lin_dp.act(x, 3))
    np.testing.assert_array_equal(lin_dp.value(x, 2.0), lin_dp.value(x, 2))


def test_a_fractional_limit_level_is_refused():
    from baselines.dp import limit_metrics

    with pytest.raises(ValueError, match=r"level must be a whole number in \[0, 3\] for pendulum, got 1.5; fix"):
        limit_metrics("pendulum", level=1.5, refine=False)


def test_the_limits_spread_is_the_sample_sd_of_its_runs(pendulum, pend_dp):
    """The DP limit's "±" was the population s.d. (ddof 0) beside the reports' sample s.d."""
    from baselines.dp import _evaluate

    out = _evaluate(pendulum, pend_dp, pendulum.test_starts())
    for name in ("cost", "t_up"):
        runs = np.asarray(out["per_run"][name], dtype=float)
        assert out[f"{name}_sd"] == pytest.approx(np.std(runs, ddof=1), rel=1e-12)
        assert out[f"{name}_sd"] != pytest.approx(np.std(runs), rel=1e-6)
    assert _evaluate(pendulum, pend_dp, pendulum.test_starts()[:1])["cost_sd"] == 0.0
