"""Numerical safety: a fit that stops being finite never returns as converged, and never NaN."""

import warnings

import numpy as np
import pytest
from helpers import make_model, pendulum_data

import lwlspi.model
from lwlspi import LWLSPI, DataValueError, DivergenceError, DivergenceWarning
from lwlspi.model import _relative_changes


def expanding(n=200, seed=0):
    """y_next = 1.5 y + 0.1 u: every successor lies outside the data's range, so the blended
    fitted-Q sweep multiplies the y^2 coefficient by about gamma * 1.5^2 > 1 per iteration."""
    rng = np.random.default_rng(seed)
    y = rng.uniform(-1, 1, (n, 1))
    u = rng.uniform(-1, 1, (n, 1))
    return y, u, 1.5 * y + 0.1 * u, y[:, 0] ** 2 + 0.1 * u[:, 0] ** 2


def blended(**kw):
    return LWLSPI(**{**dict(sigma2=100.0, w_min=0.5, gamma=0.95, max_iter=2000, evaluation="blended"), **kw})


def test_a_diverging_fit_keeps_its_last_finite_iterate_and_says_so():
    data = expanding()
    with pytest.warns(DivergenceWarning, match=r"diverged at iteration (\d+): td_rms is not finite .*keeps iterate"):
        m = blended().fit(*data)
    last = m.history_[-1]
    assert not m.converged_ and m.n_iter_ == last["iteration"] < 2000
    assert last["diverged"] == {"iteration": m.n_iter_ + 1, "quantity": "td_rms", "models": [0]}
    assert all(np.isfinite(h["td_rms"]) and np.all(np.isfinite(h["theta"])) for h in m.history_)
    np.testing.assert_array_equal(m.theta_, last["theta"])
    # it really was growing geometrically (not a one-off NaN): theta ~ 2^n
    growth = [h["relative_change"] for h in m.history_[10:]]
    assert min(growth) > 0.5
    u = m.policy(data[0])
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1.0)


def test_on_divergence_raise_names_the_iteration_and_the_models():
    with pytest.raises(DivergenceError, match=r"diverged at iteration \d+: td_rms .*on_divergence='raise'") as e:
        blended(on_divergence="raise").fit(*expanding())
    assert isinstance(e.value, ArithmeticError)
    assert e.value.quantity == "td_rms" and e.value.models == [0] and e.value.iteration > 10


def test_the_divergence_is_saved_with_the_model(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DivergenceWarning)
        m = blended().fit(*expanding())
    m.save(tmp_path / "m.npz")
    again = LWLSPI.load(tmp_path / "m.npz")
    assert again.history_[-1]["diverged"] == m.history_[-1]["diverged"] and not again.converged_


@pytest.mark.parametrize("at, quantity", [(1, "theta"), (3, "theta"), (3, "A_k")])
def test_a_non_finite_theta_or_A_k_stops_the_fit_with_the_models_named(monkeypatch, at, quantity):
    """Inject NaN into theta (via the solver) or A_k (via the statistics) at one iteration."""
    data = pendulum_data(np.random.default_rng(0))
    calls = {"n": 0}
    solve = lwlspi.model.ScaledSystems.solve
    statistics = lwlspi.model._InMemoryLSTD.statistics

    def bad_solve(self, b):
        theta, n_def = solve(self, b)
        calls["n"] += 1
        if quantity == "theta" and calls["n"] == at:
            theta = theta.copy()
            theta[[1, 4], 2] = np.nan
        return theta, n_def

    def bad_statistics(self, theta_old):
        A, b = statistics(self, theta_old)
        if quantity == "A_k" and calls["n"] == at - 1:
            A = A.copy()
            A[[0, 5], 1, 1] = np.inf
        return A, b

    monkeypatch.setattr(lwlspi.model.ScaledSystems, "solve", bad_solve)
    monkeypatch.setattr(lwlspi.model._InMemoryLSTD, "statistics", bad_statistics)
    m = make_model(max_iter=6, tol=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", lwlspi.DataWeightWarning)
        if at == 1:  # nothing finite to keep: an error even with on_divergence="fallback"
            with pytest.raises(DivergenceError, match=r"iteration 1: theta .*2 local model\(s\) \[1, 4\] \(no finite"):
                m.fit(*data)
            return
        with pytest.warns(DivergenceWarning, match=rf"iteration {at}: {quantity} is not finite"):
            m.fit(*data)
    models = [1, 4] if quantity == "theta" else [0, 5]
    assert m.n_iter_ == at - 1 and not m.converged_
    assert m.history_[-1]["diverged"] == {"iteration": at, "quantity": quantity, "models": models}


def test_relative_change_of_a_non_finite_theta_is_nan_never_zero():
    past = np.ones((2, 3, 4))
    theta = np.ones((3, 4))
    assert _relative_changes(theta, past).tolist() == [0.0, 0.0]
    theta[1, 2] = np.nan
    assert np.isnan(_relative_changes(theta, past)).all()
    past[0, 0, 0] = np.nan
    assert np.isnan(_relative_changes(np.ones((3, 4)), past)[0])
    # huge but finite: the norms do not overflow
    big = np.full((1, 3, 4), 1e200)
    np.testing.assert_allclose(_relative_changes(1.5 * big[0], big), [0.5])


@pytest.mark.parametrize("which, name", [(0, "y"), (1, "u"), (2, "y_next"), (3, "j")])
def test_values_that_would_overflow_the_features_are_refused(which, name):
    args = [a.copy() for a in pendulum_data(np.random.default_rng(0), n_episodes=1, n_steps=50)]
    args[which].reshape(args[which].shape[0], -1)[17, 0] = 1e300
    with pytest.raises(DataValueError, match=rf"{name} has a value beyond \+-1e\+50 \(first at .*row 17, "
                                             rf"value 1e\+300\): .*overflow float64; rescale {name}"):
        make_model().fit(*args)


def test_overflowing_weights_and_bounds_are_refused():
    y, u, yn, j = pendulum_data(np.random.default_rng(0), n_episodes=1, n_steps=50)
    with pytest.raises(DataValueError, match=r"sample_weight has a value beyond .*row 3"):
        make_model().fit(y, u, yn, j, sample_weight=np.where(np.arange(50) == 3, 1e300, 1.0))
    with pytest.raises(ValueError, match=r"u_max must be within \+-1e\+50"):
        make_model(u_max=[1e300]).fit(y, u, yn, j)


def test_policy_is_finite_for_any_finite_input():
    y, u, yn, j = pendulum_data(np.random.default_rng(0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", lwlspi.DataWeightWarning)
        m = make_model().fit(y, u, yn, j)
    far = np.array([[1e300, -1e300], [1e200, 3.0], [0.1, 0.2]])
    with pytest.warns(DivergenceWarning, match=r"not finite at 2 of 3 states \(first row 0\)"):
        out = m.policy(far)
    assert np.all(np.isfinite(out)) and np.all(np.abs(out) <= 5.0)
    assert out[0, 0] == out[1, 0] == 0.0
    np.testing.assert_allclose(out[2], m.policy(far[2:])[0], rtol=1e-12)
    with pytest.warns(DivergenceWarning):
        assert np.all(np.isfinite(m.policy_at(1)(far)))


@pytest.mark.parametrize("Q, improvement", [(2, "box"), (3, "box"), (4, "box"), (2, "clip"), (4, "clip")])
def test_policy_falls_back_with_a_warning_in_every_dimension(Q, improvement):
    """Far outside the data the blended quadratic overflows: for every Q and both minimisers the
    command there is 0 clipped into the box, with the warning (the face enumeration kept its
    first candidate silently; pinv of a NaN H raised LinAlgError), and the other rows' commands
    are the ones they get alone (to rounding: a matrix product of 1 row sums in another order)."""
    rng = np.random.default_rng(0)
    lo, hi = np.array([-1.0, 0.0, 2.0, -3.0])[:Q], np.array([3.0, 0.5, 5.0, -1.0])[:Q]
    y = rng.uniform(-1, 1, (1500, 2))
    u = rng.uniform(lo, hi, (1500, Q))
    j = (y**2).sum(axis=1) + ((u - 1) ** 2).sum(axis=1)
    m = LWLSPI(sigma2=0.5, w_min=0.2, gamma=0.8, u_min=lo, u_max=hi, max_iter=3,
               policy_improvement=improvement).fit(y, u, y + 0.01 * rng.normal(size=y.shape), j)
    far = np.array([[1e155, 0.0], [0.1, 0.1], [1e200, -3.0]])
    with pytest.warns(DivergenceWarning, match=r"not finite at 2 of 3 states \(first row 0\)"):
        out = m.policy(far)
    np.testing.assert_array_equal(out[[0, 2]], np.clip(np.zeros((2, Q)), lo, hi))
    np.testing.assert_allclose(out[1], m.policy(far[1:2])[0], rtol=1e-12, atol=1e-12)


def cart_pole(rng, n_episodes, dt=0.02, f_max=10.0):
    """Random forces on the classic cart-pole (y = x, xdot, q, qdot), started anywhere inside the
    failure angle; an episode ends (terminal) when |q| > 0.2095 rad or |x| > 2.4 m."""
    g, m_c, m_p, half = 9.8, 1.0, 0.1, 0.5
    x = np.column_stack([rng.uniform(-0.5, 0.5, n_episodes), rng.uniform(-0.5, 0.5, n_episodes),
                         rng.uniform(-0.2, 0.2, n_episodes), rng.uniform(-1, 1, n_episodes)])
    alive = np.ones(n_episodes, dtype=bool)
    rows = []
    while alive.any():
        f = rng.uniform(-f_max, f_max, n_episodes)
        c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
        temp = (f + m_p * half * x[:, 3] ** 2 * s) / (m_c + m_p)
        qdd = (g * s - c * temp) / (half * (4 / 3 - m_p * c**2 / (m_c + m_p)))
        xdd = temp - m_p * half * qdd * c / (m_c + m_p)
        xn = x + dt * np.column_stack([x[:, 1], xdd, x[:, 3], qdd])
        end = (np.abs(xn[:, 2]) > 0.2095) | (np.abs(xn[:, 0]) > 2.4)
        cost = x[:, 2] ** 2 + 0.01 * x[:, 0] ** 2 + 0.001 * f**2 + end
        rows.append((x[alive], f[alive, None], xn[alive], cost[alive], end[alive]))
        alive &= ~end
        x = xn
    return [np.concatenate(a) for a in zip(*rows, strict=True)]


@pytest.mark.slow
def test_the_issue_s_balancing_task_diverges_safely():
    """Issue 10: 4-D balancing, random data, terminal transitions, obs_scale=std,
    evaluation=blended, max_iter=1000 went NaN near iteration 400 and came back converged_ =
    True. Here about 5 % of the transitions are terminal; theta grows geometrically until
    the TD error overflows after a few hundred iterations (15-40 s: marked slow)."""
    y, u, yn, j, terminal = cart_pole(np.random.default_rng(0), 300)
    assert terminal.mean() > 0.05
    m = LWLSPI(sigma2=0.3, w_min=0.03, gamma=0.9, u_min=-10, u_max=10, max_iter=1000,
               obs_scale="std", evaluation="blended")
    with pytest.warns(DivergenceWarning, match="diverged at iteration"):
        m.fit(y, u, yn, j, terminal=terminal)
    assert not m.converged_ and m.n_iter_ < 1000
    assert np.isfinite([h["td_rms"] for h in m.history_]).all()
    assert np.median([h["relative_change"] for h in m.history_[50:]]) > 1.0  # geometric growth
    assert np.all(np.isfinite(m.policy(y))) and np.all(np.isfinite(m.policy(yn)))


@pytest.mark.parametrize("n_jobs", [1, 2])
def test_the_chunked_pass_names_the_models_of_a_diverging_td_error_as_the_in_memory_one(n_jobs):
    """The chunked pass finds the models nearest the samples whose TD error overflowed from each
    chunk's s delta^2 and largest hat w (two numbers a row, not the (N, K) weights): the same
    iteration and models as in memory, and no overflow warning from the threads."""
    data = expanding(n=600)
    kw = dict(sigma2=0.02, w_min=0.5, max_iter=2000)
    with pytest.warns(DivergenceWarning):
        ref = blended(**kw, max_memory=None).fit(*data)
    m = blended(**kw, n_jobs=n_jobs)
    m._chunk_rows = 64
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        m.fit(*data)
    assert ref.centres_.shape[0] > 3 and len(ref.history_[-1]["diverged"]["models"]) > 1
    assert m.history_[-1]["diverged"] == ref.history_[-1]["diverged"]
    assert [type(w.message) for w in seen] == [DivergenceWarning], [str(w.message) for w in seen]
