"""Identities of the fitted estimator: derivatives, weights, determinism, persistence, terminals."""

import warnings

import numpy as np
import pytest
from helpers import make_model, pendulum_data

from lwlspi import LWLSPI, DataWeightWarning, local_derivatives, quadratic_features


@pytest.fixture(scope="module")
def data():
    return pendulum_data(np.random.default_rng(3))


@pytest.fixture(scope="module")
def fitted(data):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWeightWarning)
        return make_model().fit(*data)


@pytest.mark.parametrize("R, Q", [(2, 1), (1, 1), (3, 2), (0, 1), (4, 0)])
def test_quadratic_features_is_upper_triangle_of_outer_product(R, Q):
    rng = np.random.default_rng(0)
    y, u = rng.normal(size=(7, R)), rng.normal(size=(7, Q))
    phi = quadratic_features(y, u)
    d = R + Q
    assert phi.shape == (7, (d + 1) * (d + 2) // 2)
    z = np.column_stack([y, u, np.ones(7)])
    i, k = np.triu_indices(d + 1)
    np.testing.assert_array_equal(phi, np.einsum("ni,nk->nik", z, z)[:, i, k])
    assert np.all(phi[:, -1] == 1.0)
    # the layout of z[:, i] * z[:, k] (column-major): the BLAS sums over phi, and so every
    # committed number, depend on it, not only on the values
    assert phi.strides == (z[:, i] * z[:, k]).strides == (8, 8 * 7)


def test_local_derivatives_match_finite_differences_of_each_local_model():
    rng = np.random.default_rng(1)
    R, Q = 2, 2
    theta = rng.normal(size=(3, 15))
    L_u, L_y, l_1 = local_derivatives(theta, R, Q)
    y, u = rng.normal(size=(5, R)), rng.normal(size=(5, Q))
    h = 1e-4
    for i in range(Q):
        e = np.zeros(Q)
        e[i] = h
        fd = (quadratic_features(y, u + e) - quadratic_features(y, u - e)) @ theta.T / (2 * h)
        analytic = np.einsum("kr,nr->nk", L_y[:, i], y) + np.einsum("kq,nq->nk", L_u[:, i], u) + l_1[:, i]
        np.testing.assert_allclose(fd, analytic, rtol=1e-7, atol=1e-7)


def test_blended_gradient_matches_finite_differences_of_q_value(fitted, data):
    y = data[0][::37]
    u = np.random.default_rng(2).uniform(-5, 5, (y.shape[0], 1))
    h = 1e-4
    fd = (fitted.q_value(y, u + h) - fitted.q_value(y, u - h)) / (2 * h)
    L_u, L_y, l_1 = fitted.local_derivatives()
    w = fitted.weights(y)
    analytic = np.einsum("nk,kr,nr->n", w, L_y[:, 0], y) + np.einsum("nk,k->n", w, L_u[:, 0, 0]) * u[:, 0]
    analytic += w @ l_1[:, 0]
    np.testing.assert_allclose(fd, analytic, rtol=1e-6, atol=1e-6 * np.abs(analytic).max())


def test_policy_minimises_q_value_over_the_box(fitted, data):
    y = data[0][::23]
    u = fitted.policy(y)
    assert np.all((u >= -5.0) & (u <= 5.0))
    grid = np.linspace(-5, 5, 2001)
    q_grid = np.stack([fitted.q_value(y, np.full((y.shape[0], 1), g)) for g in grid], axis=1)
    q_pol = fitted.q_value(y, u)
    assert np.all(q_pol <= q_grid.min(axis=1) + 1e-9 * (1 + np.abs(q_grid).max()))


@pytest.mark.parametrize("kw", [{}, {"obs_scale": "std"}, {"obs_scale": "std", "max_memory": 20_000}])
def test_integer_sample_weights_equal_duplicated_rows(data, kw):
    """Also under obs_scale='std' (the mean and s.d. are weighted), in memory and chunked."""
    y, u, yn, j = data
    rng = np.random.default_rng(4)
    counts = rng.integers(0, 4, size=y.shape[0])
    counts[0] = 1  # allocation starts at the first datum with positive weight either way
    rep = np.repeat(np.arange(y.shape[0]), counts)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWeightWarning)
        a = make_model(max_iter=3, **kw).fit(y, u, yn, j, sample_weight=counts.astype(float))
        b = make_model(max_iter=3, **kw).fit(y[rep], u[rep], yn[rep], j[rep])
        c = make_model(max_iter=3, **kw).fit_chunks([(y[:200], u[:200], yn[:200], j[:200], None, counts[:200]),
                                                     (y[200:], u[200:], yn[200:], j[200:], None, counts[200:])])
    np.testing.assert_allclose(a.obs_shift_, b.obs_shift_, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(a.obs_scale_, b.obs_scale_, rtol=1e-12)
    np.testing.assert_allclose(c.obs_shift_, b.obs_shift_, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(c.obs_scale_, b.obs_scale_, rtol=1e-12)
    np.testing.assert_allclose(a.centres_, b.centres_, rtol=1e-12, atol=1e-12)
    scale = np.abs(b.theta_).max()
    for m in (a, c):
        np.testing.assert_allclose(m.theta_, b.theta_, rtol=1e-7, atol=1e-9 * scale)


def test_fitting_twice_gives_identical_theta(data, fitted):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWeightWarning)
        again = make_model().fit(*data)
    np.testing.assert_array_equal(again.theta_, fitted.theta_)
    np.testing.assert_array_equal(again.centres_, fitted.centres_)
    for a, b in zip(again.history_, fitted.history_, strict=True):
        np.testing.assert_array_equal(a["theta"], b["theta"])


def test_save_load_round_trips_exactly(tmp_path, fitted, data):
    path = tmp_path / "model.npz"
    fitted.save(path)
    loaded = LWLSPI.load(path)
    y = data[0]
    np.testing.assert_array_equal(loaded.policy(y), fitted.policy(y))
    np.testing.assert_array_equal(loaded.q_value(y, data[1]), fitted.q_value(y, data[1]))
    np.testing.assert_array_equal(loaded.theta_, fitted.theta_)
    assert loaded.n_iter_ == fitted.n_iter_ and loaded.converged_ == fitted.converged_
    assert loaded.get_params() == {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                                   for k, v in fitted.get_params().items()}
    for i in range(fitted.n_iter_ + 1):
        np.testing.assert_array_equal(loaded.policy_at(i)(y), fitted.policy_at(i)(y))
    for a, b in zip(loaded.history_, fitted.history_, strict=True):
        assert a["relative_change"] == b["relative_change"] and a["td_rms"] == b["td_rms"]


def test_callable_initial_policy_is_reported_lost_after_load(tmp_path, data):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWeightWarning)
        model = make_model(max_iter=2, initial_policy=lambda y: -y[:, :1]).fit(*data)
    path = tmp_path / "m.npz"
    model.save(path)
    loaded = LWLSPI.load(path)
    np.testing.assert_array_equal(loaded.policy_at(2)(data[0]), model.policy_at(2)(data[0]))
    with pytest.raises(ValueError, match="callable initial_policy"):
        loaded.policy_at(0)
    np.testing.assert_array_equal(model.policy_at(0)(data[0]), np.clip(-data[0][:, :1], -5, 5))


def test_policy_at_rebuilds_each_iterate(fitted, data):
    y = data[0]
    np.testing.assert_array_equal(fitted.policy_at(0)(y), np.zeros((y.shape[0], 1)))
    np.testing.assert_array_equal(fitted.policy_at(fitted.n_iter_)(y), fitted.policy(y))
    assert len(fitted.history_) == fitted.n_iter_
    assert all({"relative_change", "td_rms", "theta", "cycle"} <= set(h) for h in fitted.history_)


@pytest.mark.parametrize("kw", [{}, dict(obs_scale="std"), dict(policy_improvement="clip"),
                                dict(initial_policy=lambda y: -y[:, :1])])
def test_policies_at_gives_the_bytes_of_each_policy_at(data, kw):
    """policies_at(its)(y)[k] is policy_at(its[k])(y[k]) bit for bit: pi_0, repeated and
    unordered iterations, and rows far outside the data (the fallback of a blended model that
    overflows, with its warning), which must not change the other rows."""
    from lwlspi import DivergenceWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWeightWarning)
        model = make_model(max_iter=4, **kw).fit(*data)
    rng = np.random.default_rng(8)
    its = [0, model.n_iter_, 1, 2, 1]
    y = rng.uniform(-4, 4, size=(len(its), 6, 2))
    y[2, 3] = [1e300, -1e300]  # this row falls back to 0; the other policies' rows do not
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        u = model.policies_at(its)(y)
    assert any(issubclass(w.category, DivergenceWarning) for w in caught)
    assert u.shape == (len(its), 6, 1)
    for k, i in enumerate(its):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DivergenceWarning)
            assert u[k].tobytes() == model.policy_at(i)(y[k]).tobytes()
    with pytest.raises(ValueError, match=r"policies_at\(\[0, 1\]\) expects y of shape \(2, n, R\)"):
        model.policies_at([0, 1])(y[0])
    for wrong in ([0, 9], [2.7], ["2"]):
        with pytest.raises(ValueError, match=r"i must be an integer in \[0, 4\]"):
            model.policies_at(wrong)


def test_policies_side_by_side_give_the_bytes_of_each_policy(data):
    """policies_side_by_side(models)(y)[k] is models[k].policy(y[k]) bit for bit: models with
    their own centres and units, another box and another minimiser (minimised apart), and a row
    far outside the data (its fallback and warning change no other row)."""
    from lwlspi import DivergenceWarning
    from lwlspi.model import policies_side_by_side

    settings = [{}, dict(sigma2=0.3), dict(obs_scale="std"), dict(u_min=[-2.0], u_max=[3.0]),
                dict(policy_improvement="clip"), {}]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWeightWarning)
        models = [make_model(max_iter=3, **kw).fit(*(a[i::2] for a in data)) for i, kw in
                  zip([0, 1, 0, 1, 0, 0], settings, strict=True)]
    y = np.random.default_rng(9).uniform(-4, 4, size=(len(models), 7, 2))
    y[1, 2] = [1e300, -1e300]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        u = policies_side_by_side(models)(y)
    assert any(issubclass(w.category, DivergenceWarning) for w in caught) and u.shape == (6, 7, 1)
    for k, m in enumerate(models):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DivergenceWarning)
            assert u[k].tobytes() == m.policy(y[k]).tobytes()
    with pytest.raises(ValueError, match=r"of 6 models expects y of shape \(6, n, R\)"):
        policies_side_by_side(models)(y[:2])
    y2, u2, yn2, j2 = (np.asarray(a) for a in data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWeightWarning)
        two = make_model(max_iter=2, u_min=[-5.0, -5.0], u_max=[5.0, 5.0]).fit(
            y2, np.column_stack([u2, -u2]), yn2, j2)
    with pytest.raises(ValueError, match=r"one command width, got Q = \[1, 2\]"):
        policies_side_by_side([models[0], two])


def test_terminal_transition_drops_successor_term(data):
    y, u, yn, j = data
    term = np.zeros(y.shape[0], dtype=bool)
    term[::5] = True
    other = yn.copy()
    other[term] = np.random.default_rng(5).normal(scale=3.0, size=(term.sum(), 2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWeightWarning)
        a = make_model(max_iter=3).fit(y, u, yn, j, terminal=term)
        b = make_model(max_iter=3).fit(y, u, other, j, terminal=term)
        c = make_model(max_iter=3).fit(y, u, other, j)
        # all terminal: LSTD is weighted least squares of j on phi, model by model
        d = make_model(max_iter=1, ridge=0.0).fit(y, u, yn, j, terminal=np.ones(y.shape[0], dtype=bool))
    np.testing.assert_allclose(a.theta_, b.theta_, rtol=1e-9, atol=1e-12)
    assert not np.allclose(a.theta_, c.theta_)
    Phi = quadratic_features(y, u)
    w = d.weights(y)
    for k in range(d.centres_.shape[0]):
        sw = np.sqrt(w[:, k])
        ref = np.linalg.lstsq(Phi * sw[:, None], j * sw, rcond=None)[0]
        np.testing.assert_allclose(Phi @ d.theta_[k], Phi @ ref, rtol=1e-6, atol=1e-6)


def test_low_weight_models_are_warned_about(data):
    y, u, yn, j = data
    with pytest.warns(DataWeightWarning, match="min_weight"):
        make_model(max_iter=1, min_weight=1e9).fit(y, u, yn, j)


@pytest.mark.parametrize("tol", [0.3, 1.0])
def test_history_records_a_cycle_exactly_when_theta_repeats(data, tol):
    from lwlspi.model import _relative_changes

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataWeightWarning)
        model = make_model(max_iter=12, tol=tol, policy_improvement="clip").fit(*data)
    thetas = np.stack([h["theta"] for h in model.history_])
    for i, h in enumerate(model.history_):
        if h["relative_change"] < tol:  # converged at this iterate: no cycle check
            assert model.converged_ and i == model.n_iter_ - 1
            continue
        close = np.flatnonzero(_relative_changes(thetas[i], thetas[: max(i - 1, 0)]) < tol)
        if close.size:
            assert h["cycle"] == {"repeats_iteration": int(close[0]) + 1, "period": i - int(close[0])}
        else:
            assert h["cycle"] is None


@pytest.mark.parametrize("K", [6, 40])
@pytest.mark.parametrize("tol", [1e-6, 1e-3, 0.5])
def test_the_cycle_check_finds_the_matches_a_full_comparison_finds(tol, K):
    """_cycle prunes past iterates by a bound from their norms, a block of models at a time
    (40 models: three blocks); the matches are those of comparing against every past iterate,
    also at relative changes just below and above tol, with zero rows, huge values and changes
    that keep every norm (a rotation)."""
    from lwlspi.model import _cycle, _norms, _relative_changes

    rng = np.random.default_rng(3)
    M, T = 5, 300
    past = rng.normal(size=(T, K, M)) * rng.choice([1e-3, 1.0, 1e150], size=(T, 1, 1))
    past[::7, 2] = 0.0
    found = 0
    for trial in range(200):
        theta = past[rng.integers(T)].copy()
        scale = rng.choice([0.0, 0.5, 0.9, 0.999, 1.0, 1.001, 1.1, 3.0])
        if trial % 3 == 1:  # rotated: every norm kept, relative change scale * tol
            e = rng.normal(size=(K, M))
            e -= np.sum(e * theta, axis=1, keepdims=True) / np.maximum(np.sum(theta * theta, axis=1, keepdims=True), 1e-300) * theta
            e /= np.linalg.norm(e, axis=1, keepdims=True)
            a = 2 * np.arcsin(min(scale * tol / 2, 1.0))
            theta = np.cos(a) * theta + np.sin(a) * np.linalg.norm(theta, axis=1, keepdims=True) * e
        else:
            theta *= 1 + scale * tol * rng.choice([-1, 1], size=(K, 1))
        if trial % 5 == 0:
            theta = rng.normal(size=(K, M))
        want = np.flatnonzero(_relative_changes(theta, past) < tol)
        got = _cycle(theta, _norms(theta), past, np.stack([_norms(p) for p in past]), tol, T + 2)
        if want.size:
            found += 1
            assert got == {"repeats_iteration": int(want[0]) + 1, "period": T + 1 - int(want[0])}
        else:
            assert got is None
    assert 20 < found < 200  # both outcomes were exercised


def test_the_norms_of_one_iterate_are_those_of_the_stack():
    from lwlspi.model import _norms

    stack = np.random.default_rng(0).normal(size=(50, 7, 15)) * 10.0 ** np.arange(-100, 150, 5)[:, None, None]
    rows = np.stack([_norms(s) for s in stack])
    assert rows.tobytes() == _norms(stack).tobytes()
