"""FQI with Extra-Trees (baselines.fqi): identities, not stored numbers.

The chain and grid problems are deterministic and their data hold every (state, action)
pair once. Fully grown trees (n_min = 2) then reproduce their training targets exactly,
and every successor (ybar_n, a) the backup asks about is a training input. So FQI's Q_k
on the data must equal exact value iteration's Q_k, and its limit the closed-form Q*.
"""

import itertools

import numpy as np
import pytest
from sklearn.ensemble import ExtraTreesRegressor

from baselines.fqi import FQI, action_grid
from lwlspi import DataValueError, DimensionError, NotFittedError

# ---------------------------------------------------------------------------------------
# problems with a known Q
# ---------------------------------------------------------------------------------------


def grid_world(size, dims):
    """States {0..size-1}^dims, commands {-1, 0, 1}^dims, s' = clip(s + u), cost 1 a step.

    Reaching the origin is terminal. The data hold every non-origin state with every command.
    Returns y, u, y_next, j, terminal.
    """
    states = [s for s in itertools.product(range(size), repeat=dims) if any(s)]
    cmds = list(itertools.product((-1, 0, 1), repeat=dims))
    y = np.array([s for s in states for _ in cmds], dtype=float)
    u = np.array([c for _ in states for c in cmds], dtype=float)
    y_next = np.clip(y + u, 0, size - 1)
    terminal = ~y_next.any(axis=1)
    return y, u, y_next, np.ones(len(y)), terminal


def value_iteration(y, u, y_next, j, terminal, gamma, n_iter):
    """Exact Q_k on the data rows, k = 1..n_iter, with Q_0 = 0: list of (N,) arrays."""
    index = {tuple(r): i for i, r in enumerate(np.concatenate([y, u], axis=1))}
    cmds = np.unique(u, axis=0)
    q, out = np.zeros(len(y)), []
    for _ in range(n_iter):
        v_next = np.array([0.0 if t else min(q[index[(*s, *c)]] for c in cmds)
                           for s, t in zip(map(tuple, y_next), terminal, strict=True)])
        q = j + gamma * v_next
        out.append(q)
    return out


def chebyshev_q_star(y_next, terminal, gamma):
    """Q*(s, u) = 1 + gamma V*(s') with V*(s) = (1 - gamma^|s|_inf) / (1 - gamma), V*(origin) = 0."""
    d = np.abs(y_next).max(axis=1)
    return 1.0 + np.where(terminal, 0.0, gamma * (1 - gamma**d) / (1 - gamma))


# ---------------------------------------------------------------------------------------
# Q on the data = value iteration; the limit = Q*; the greedy action is optimal
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_iter", [1, 2, 4])
def test_chain_q_k_equals_value_iteration(n_iter):
    data = grid_world(6, 1)
    model = FQI(gamma=0.8, u_min=-1, u_max=1, n_actions=3, n_iter=n_iter, random_state=0).fit(*data)
    expected = value_iteration(*data, gamma=0.8, n_iter=n_iter)[-1]
    np.testing.assert_allclose(model.q_value(data[0], data[1]), expected, rtol=1e-12)
    assert model.n_iter_ == n_iter and not model.converged_


@pytest.mark.parametrize("dims", [1, 2])
def test_converges_to_closed_form_q_star_and_greedy_is_optimal(dims):
    gamma = 0.7
    y, u, y_next, j, terminal = grid_world(5, dims)
    model = FQI(gamma=gamma, u_min=-1, u_max=1, n_actions=3, n_iter=20, random_state=1)
    model.fit(y, u, y_next, j, terminal)
    q_star = chebyshev_q_star(y_next, terminal, gamma)
    # every path to the origin is at most 4 steps long: value iteration is exact from Q_5 on
    np.testing.assert_allclose(model.q_value(y, u), q_star, rtol=1e-12)
    # the greedy command reduces the distance to the origin by one, as every optimal command does
    s = np.unique(y, axis=0)
    a = model.policy(s)
    assert np.array_equal(np.abs(np.clip(s + a, 0, 4)).max(axis=1), np.abs(s).max(axis=1) - 1)
    # and its value is the minimum over the grid, V*(s)
    np.testing.assert_allclose(model.q_value(s, a), (1 - gamma ** np.abs(s).max(axis=1)) / (1 - gamma),
                               atol=1e-9)


def test_q_change_history_is_value_iteration_change():
    data = grid_world(6, 1)
    model = FQI(gamma=0.5, u_min=-1, u_max=1, n_actions=3, n_iter=6, random_state=2).fit(*data)
    qs = [np.zeros(len(data[0]))] + value_iteration(*data, gamma=0.5, n_iter=6)
    expected = [np.max(np.abs(b - a)) for a, b in itertools.pairwise(qs)]
    np.testing.assert_allclose([h["q_change_max"] for h in model.history_], expected, rtol=1e-9)


def test_tol_stops_early_and_sets_converged():
    data = grid_world(6, 1)
    model = FQI(gamma=0.5, u_min=-1, u_max=1, n_actions=3, n_iter=200, tol=1e-6, random_state=0)
    model.fit(*data)
    assert model.converged_ and model.n_iter_ < 200
    assert model.history_[-1]["q_change_max"] < 1e-6 <= model.history_[-2]["q_change_max"]


# ---------------------------------------------------------------------------------------
# gamma = 0 and terminal transitions: Q is the regression of the immediate cost
# ---------------------------------------------------------------------------------------


def random_batch(seed, n=300, R=2, Q=1):
    rng = np.random.default_rng(seed)
    y = rng.uniform(-1, 1, (n, R))
    u = rng.uniform(-2, 2, (n, Q))
    y_next = y + 0.1 * np.concatenate([u, u], axis=1)[:, :R]
    j = (y**2).sum(axis=1) + 0.1 * (u**2).sum(axis=1)
    return y, u, y_next, j


def test_gamma_zero_is_the_extra_trees_regression_of_the_cost():
    y, u, y_next, j = random_batch(0)
    model = FQI(gamma=0.0, u_min=-2, u_max=2, n_iter=3, random_state=5).fit(y, u, y_next, j)
    seed = np.random.SeedSequence(5).generate_state(3)[-1]
    X = np.concatenate([y, u], axis=1).astype(np.float32)
    reference = ExtraTreesRegressor(n_estimators=50, random_state=int(seed)).fit(X, j)
    y_test, u_test, _, _ = random_batch(1)
    X_test = np.concatenate([y_test, u_test], axis=1)
    np.testing.assert_allclose(model.q_value(y_test, u_test), reference.predict(X_test), rtol=1e-12)
    # fully grown trees reproduce their training targets
    np.testing.assert_allclose(model.q_value(y, u), j, rtol=1e-12)


def test_terminal_transitions_get_no_bootstrap():
    y, u, y_next, j = random_batch(2)
    kw = dict(u_min=-2, u_max=2, n_iter=4, random_state=3)
    all_terminal = FQI(gamma=0.9, **kw).fit(y, u, y_next, j, terminal=np.ones(len(j), bool))
    gamma_zero = FQI(gamma=0.0, **kw).fit(y, u, y_next, j)
    bootstrapped = FQI(gamma=0.9, **kw).fit(y, u, y_next, j)
    y_test, u_test, _, _ = random_batch(4)
    assert np.array_equal(all_terminal.q_value(y_test, u_test), gamma_zero.q_value(y_test, u_test))
    assert not np.allclose(bootstrapped.q_value(y_test, u_test), gamma_zero.q_value(y_test, u_test))


# ---------------------------------------------------------------------------------------
# the action grid and the policy
# ---------------------------------------------------------------------------------------


def test_action_grid_is_the_product_and_holds_both_bounds():
    A = action_grid([-1.0, 0.0], [1.0, 3.0], [3, 4])
    assert A.shape == (12, 2)
    assert {tuple(r) for r in A} == set(itertools.product([-1.0, 0.0, 1.0], [0.0, 1.0, 2.0, 3.0]))
    assert np.array_equal(action_grid(-5, 5, 11).ravel(), np.linspace(-5, 5, 11))


def test_policy_returns_grid_rows_inside_the_bounds():
    y, u, y_next, j = random_batch(6, Q=2)
    u_min, u_max = np.array([-2.0, -1.0]), np.array([2.0, 0.5])
    u = np.clip(u, u_min, u_max)
    model = FQI(gamma=0.9, u_min=u_min, u_max=u_max, n_actions=(5, 3), n_iter=3, random_state=0)
    model.fit(y, u, y_next, j)
    a = model.policy(np.random.default_rng(7).uniform(-3, 3, (200, 2)))  # also off the data
    assert a.shape == (200, 2)
    assert np.all((a >= u_min) & (a <= u_max))
    assert {tuple(r) for r in a} <= {tuple(r) for r in model.action_grid_}
    for d in range(2):
        assert {u_min[d], u_max[d]} <= set(model.action_grid_[:, d])


# ---------------------------------------------------------------------------------------
# determinism
# ---------------------------------------------------------------------------------------


def test_same_random_state_same_bytes_for_any_n_jobs():
    y, u, y_next, j = random_batch(8)
    y_test = random_batch(9)[0]
    fits = [FQI(gamma=0.9, u_min=-2, u_max=2, n_iter=3, n_jobs=n, random_state=11).fit(y, u, y_next, j)
            for n in (1, 1, 2)]
    grids = [m.q_grid(y_test).tobytes() for m in fits]
    changes = [[h["q_change_max"] for h in m.history_] for m in fits]
    assert grids[0] == grids[1] == grids[2]
    assert changes[0] == changes[1] == changes[2]
    other = FQI(gamma=0.9, u_min=-2, u_max=2, n_iter=3, random_state=12).fit(y, u, y_next, j)
    assert other.q_grid(y_test).tobytes() != grids[0]


# ---------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(("kw", "message"), [
    ({"gamma": 1.0}, "gamma must be in"),
    ({"n_actions": 1}, "n_actions must be"),
    ({"n_actions": (3, 3)}, "n_actions must be"),
    ({"u_min": 1.0, "u_max": 1.0}, "u_min must be < u_max"),
    ({"n_iter": 0}, "n_iter must be an integer"),
    ({"min_samples_split": 1}, "min_samples_split must be"),
    ({"tol": 0.0}, "tol must be"),
])
def test_bad_hyper_parameters_are_named(kw, message):
    y, u, y_next, j = random_batch(0, n=20)
    with pytest.raises(ValueError, match=message):
        FQI(**kw).fit(y, u, y_next, j)
    with pytest.raises(ValueError, match=message):
        FQI(**kw).check_params(2, 1)


def test_get_params_round_trips_the_constructor():
    model = FQI(gamma=0.9, u_min=-2, u_max=3, n_actions=(5, 7), n_iter=7, tol=1e-3, n_jobs=2, random_state=4)
    clone = FQI(**model.get_params())
    assert clone.get_params() == model.get_params() and repr(clone) == repr(model)
    assert set(model.get_params()) == set(FQI.__init__.__code__.co_varnames[1:12])


def test_unfitted_and_shape_errors():
    with pytest.raises(NotFittedError, match="not fitted"):
        FQI().policy(np.zeros((1, 2)))
    y, u, y_next, j = random_batch(0, n=20)
    with pytest.raises(DimensionError, match="expected y"):
        FQI().fit(y, u, y_next, j[:-1])
    with pytest.raises(DimensionError, match="terminal must have shape"):
        FQI().fit(y, u, y_next, j, terminal=np.zeros(3, bool))
    model = FQI(u_min=-2, u_max=2, n_iter=1).fit(y, u, y_next, j)
    with pytest.raises(DimensionError, match=r"y must have shape \(n, 2\)"):
        model.policy(np.zeros((1, 3)))
    with pytest.raises(DimensionError, match="u must have shape"):
        model.q_value(y, u[:, :0])


@pytest.mark.parametrize(("kw", "message"), [
    ({"n_jobs": 0}, r"n_jobs must be None, a positive number of threads .* got 0; fix: n_jobs=1"),
    ({"n_jobs": 1.5}, "n_jobs must be None"),
    ({"random_state": np.random.default_rng(0)}, r"random_state must be an integer >= 0 or None, got "
                                                 r"Generator.*random_state=int\(rng.integers"),
    ({"random_state": -1}, "random_state must be an integer >= 0"),
    ({"max_features": 0.0}, r"max_features must be a float in \(0, 1\]"),
    ({"max_features": 4}, r"max_features .* integer in \[1, R \+ Q = 3 inputs\]"),
    ({"max_features": "all"}, "max_features must be"),
    ({"u_min": [-1.0, -1.0]}, r"u_min must be one number or 1 numbers .* shape \(2,\)"),
    ({"tol": True}, r"tol must be a number > 0 or None, got True \(not a bool\); fix"),  # was tol = 1
])
def test_bad_hyper_parameters_are_named_before_any_fit(kw, message):
    # these reached joblib, scikit-learn or numpy's SeedSequence, whose messages name none of them
    y, u, y_next, j = random_batch(0, n=20)
    with pytest.raises(ValueError, match=message):
        FQI(**kw).fit(y, u, y_next, j)
    with pytest.raises(ValueError, match=message):
        FQI(**kw).check_params(2, 1)


@pytest.mark.parametrize("kw", [{"n_jobs": -1}, {"n_jobs": None}, {"random_state": np.int64(3)},
                                {"max_features": 3}, {"max_features": "sqrt"}, {"max_features": None}])
def test_documented_hyper_parameters_are_accepted(kw):
    FQI(**kw).check_params(2, 1)


@pytest.mark.parametrize(("arg", "index", "value", "message"), [
    (0, (3, 0), np.nan, r"y contains NaN or inf \(first at row 3, column 0"),
    (2, (7, 1), np.nan, r"y_next contains NaN or inf \(first at row 7, column 1"),
    (1, (5, 0), np.inf, r"u contains NaN or inf \(first at row 5"),
    (3, 9, np.nan, r"j contains NaN or inf \(first at row 9"),
    (0, (2, 1), 1e39, r"y has a value beyond \+-3.40282e\+38 .* trees split on float32"),
])
def test_a_non_finite_sample_is_refused(arg, index, value, message):
    # the trees routed a NaN in y or y_next to a leaf: a finite Q and policy, silently
    data = list(random_batch(0, n=40))
    data[arg] = np.array(data[arg], dtype=float)
    data[arg][index] = value
    with pytest.raises(DataValueError, match=message):
        FQI(n_iter=1).fit(*data)


def test_no_transitions_and_fractional_terminal_flags_are_refused():
    y, u, y_next, j = random_batch(0, n=20)
    with pytest.raises(ValueError, match="fit needs at least one transition"):
        FQI().fit(y[:0], u[:0], y_next[:0], j[:0])
    for flag in (0.5, 2.0):  # gamma (1 - terminal) would be a weight, not a cut
        with pytest.raises(ValueError, match=rf"terminal must be boolean \(or 0/1\), got {flag} at row 0"):
            FQI().fit(y, u, y_next, j, np.full(len(j), flag))


def test_zero_one_terminal_flags_are_the_bool_flags_bit_for_bit():
    y, u, y_next, j = random_batch(3, n=60)
    flags = np.arange(60) % 7 == 0
    kw = dict(gamma=0.9, u_min=-2, u_max=2, n_actions=3, n_iter=3, n_estimators=5, random_state=1)
    q = [FQI(**kw).fit(y, u, y_next, j, t).q_value(y, u).tobytes()
         for t in (flags, flags.astype(int), flags.astype(float))]
    assert q[0] == q[1] == q[2]


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_observation_or_command_is_refused(bad):
    y, u, y_next, j = random_batch(0, n=40)
    model = FQI(u_min=-2, u_max=2, n_iter=1, n_estimators=3, random_state=0).fit(y, u, y_next, j)
    y_bad = np.array([[bad, 0.0]])
    with pytest.raises(DataValueError, match=r"y contains NaN or inf \(first at row 0, column 0"):
        model.policy(y_bad)  # answered the grid action 0 before
    with pytest.raises(DataValueError, match="y contains NaN or inf"):
        model.q_grid(y_bad)
    with pytest.raises(DataValueError, match="u contains NaN or inf"):
        model.q_value(y[:1], np.full((1, 1), bad))


def test_the_baselines_follow_scikit_learns_parameter_conventions():
    from sklearn.base import clone

    from baselines.global_lspi import GlobalLSPI

    for m in (FQI(gamma=0.9, n_iter=3), GlobalLSPI(gamma=0.9, n_centres=4)):
        c = clone(m)
        assert c is not m and c.get_params(deep=False) == m.get_params()
        assert c.set_params(gamma=0.5) is c and c.gamma == 0.5 and m.gamma == 0.9
        assert repr(c).startswith(f"{type(m).__name__}(gamma=0.5")
        with pytest.raises(ValueError, match=f"'gama' is not a parameter of {type(m).__name__}"):
            c.set_params(gama=0.5)
