"""Global LSPI (baselines.global_lspi): bad input is refused before any work, with a message
naming the argument and the fix; valid input (bool or 0/1 flags, one n_centres for every
dimension or one per dimension) gives the same model as before."""

import numpy as np
import pytest

from baselines.global_lspi import GlobalLSPI
from lwlspi import DataValueError, DimensionError
from lwlspi.weights import normalised_weights

KW = dict(gamma=0.9, u_min=-2.0, u_max=2.0, n_centres=5, max_iter=4)


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(0)
    y = rng.uniform(-1, 1, (400, 2))
    u = rng.uniform(-2, 2, (400, 1))
    y_next = y + 0.05 * np.column_stack([y[:, 1], u[:, 0]])
    j = (y**2).sum(axis=1) + 0.1 * u[:, 0] ** 2
    return y, u, y_next, j


@pytest.fixture(scope="module")
def model(batch):
    return GlobalLSPI(**KW).fit(*batch)


def _with(arr, index, value):
    out = np.array(arr, dtype=float)
    out[index] = value
    return out


# ---- data: NaN and inf are refused, naming the array and the row ------------------------


@pytest.mark.parametrize(("arg", "index", "value", "message"), [
    (0, (3, 0), np.nan, r"y contains NaN or inf \(first at row 3, column 0"),
    (2, (7, 1), np.nan, r"y_next contains NaN or inf \(first at row 7, column 1"),
    (1, (5, 0), np.inf, r"u contains NaN or inf \(first at row 5"),
    (3, 9, np.nan, r"j contains NaN or inf \(first at row 9"),
])
def test_a_non_finite_sample_is_refused(batch, arg, index, value, message):
    # one NaN in y made the grid range NaN and dropped every centre: a constant policy, silently;
    # one NaN in j gave numpy's LinAlgError (and LAPACK's complaints on stderr)
    data = list(batch)
    data[arg] = _with(data[arg], index, value)
    with pytest.raises(DataValueError, match=message):
        GlobalLSPI(**KW).fit(*data)


def test_no_transitions_and_fractional_terminal_flags_are_refused(batch):
    y, u, y_next, j = batch
    with pytest.raises(ValueError, match="fit needs at least one transition"):
        GlobalLSPI(**KW).fit(y[:0], u[:0], y_next[:0], j[:0])
    with pytest.raises(ValueError, match=r"terminal must be boolean \(or 0/1\), got 0.5 at row 0"):
        GlobalLSPI(**KW).fit(y, u, y_next, j, np.full(len(j), 0.5))
    with pytest.raises(DimensionError, match=r"terminal must have shape \(400,\)"):
        GlobalLSPI(**KW).fit(y, u, y_next, j, np.zeros(3, bool))


def test_zero_one_terminal_flags_are_the_bool_flags_bit_for_bit(batch):
    flags = np.zeros(len(batch[3]), dtype=bool)
    flags[::37] = True
    as_bool = GlobalLSPI(**KW).fit(*batch, flags)
    as_int = GlobalLSPI(**KW).fit(*batch, flags.astype(int))
    as_float = GlobalLSPI(**KW).fit(*batch, flags.astype(float))
    assert as_bool.theta_.tobytes() == as_int.theta_.tobytes() == as_float.theta_.tobytes()


# ---- the grid: no surviving centre, a wrong n_centres length -----------------------------


def test_a_min_support_that_drops_every_grid_point_is_refused(batch):
    with pytest.raises(ValueError, match=r"min_support=1000000000.0 drops every one of the 25 grid "
                                         r"points .* lower min_support below that"):
        GlobalLSPI(**{**KW, "min_support": 1e9}).fit(*batch)
    # the largest support itself keeps that grid point: still a model
    full = GlobalLSPI(**{**KW, "min_support": 0.0}).fit(*batch)
    support = normalised_weights(batch[0], full.centres_, full.inv_sigma2_).sum(axis=0)
    kept = GlobalLSPI(**{**KW, "min_support": float(support.max())}).fit(*batch)
    assert kept.centres_.shape[0] == np.count_nonzero(support == support.max()) >= 1


@pytest.mark.parametrize(("n_centres", "message"), [
    ([3, 4, 5], r"n_centres must be one integer >= 0 or 2 integers >= 1 .* got \[3, 4, 5\] "
                r"\(3 values for R = 2\)"),
    ([[3, 4]], "n_centres must be one integer"),
    ([3], r"got \[3\] \(1 values for R = 2\)"),  # one value is an int, as FQI's n_actions (was taken)
    ("5", "n_centres must be one integer"),
    (2.5, "n_centres must be one integer"),
])
def test_a_bad_n_centres_names_the_expected_length(batch, n_centres, message):
    with pytest.raises(ValueError, match=message):
        GlobalLSPI(**{**KW, "n_centres": n_centres}).fit(*batch)
    with pytest.raises(ValueError, match=message):
        GlobalLSPI(**{**KW, "n_centres": n_centres}).check_params(2, 1)


def test_one_n_centres_per_dimension_and_one_for_all_agree(batch):
    same = GlobalLSPI(**{**KW, "n_centres": [5, 5]}).fit(*batch)
    assert same.theta_.tobytes() == GlobalLSPI(**KW).fit(*batch).theta_.tobytes()


@pytest.mark.parametrize(("kw", "message"), [
    ({"u_min": [-2.0, -1.0]}, r"u_min must be one number or 1 numbers .* of shape \(2,\)"),
    ({"u_max": np.nan}, r"u_min must be < u_max and both finite, got \[-2.\] and \[nan\]"),
    ({"u_max": np.inf}, r"u_min must be < u_max and both finite, got \[-2.\] and \[inf\] .* fix"),  # was LAPACK
    ({"u_min": -np.inf, "u_max": np.inf}, r"u_min must be < u_max and both finite"),
    ({"max_iter": True}, r"max_iter must be an integer >= 1 \(not a bool\), got True; fix"),  # was 1 iteration
    ({"u_min": "low"}, "u_min must be an array of numbers"),
])
def test_bad_bounds_are_named(batch, kw, message):
    with pytest.raises(ValueError, match=message):
        GlobalLSPI(**{**KW, **kw}).fit(*batch)


# ---- the policy: inside [u_min, u_max] or an error --------------------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_observation_is_refused(model, bad):
    y = np.array([[bad, 0.0]])
    with pytest.raises(DataValueError, match=r"y contains NaN or inf \(first at row 0, column 0"):
        model.policy(y)
    with pytest.raises(DataValueError, match="y contains NaN or inf"):
        model.policy_at(1)(y)
    with pytest.raises(DataValueError, match="y contains NaN or inf"):
        model.q_value(y, np.zeros((1, 1)))
    with pytest.raises(DataValueError, match="u contains NaN or inf"):
        model.q_value(np.zeros((1, 2)), np.full((1, 1), bad))
    with pytest.raises(DimensionError, match=r"u must have shape \(1, 1\)"):
        model.q_value(np.zeros((1, 2)), np.zeros((1, 2)))


def test_the_policy_of_finite_observations_is_inside_the_box(model):
    y = np.random.default_rng(1).uniform(-1e6, 1e6, (50, 2))
    pi = model.policy(y)
    assert np.all((pi >= -2.0) & (pi <= 2.0))
    with pytest.raises(DimensionError, match=r"reshape\(1, -1\)"):
        model.policy(y[0])


# ---- parameters -------------------------------------------------------------------------


def test_get_params_and_repr_round_trip_the_constructor(model):
    params = model.get_params()
    assert set(params) == set(GlobalLSPI.__init__.__code__.co_varnames[1:12])
    assert params["n_centres"] == 5 and params["u_min"] == -2.0
    clone = GlobalLSPI(**params)
    assert clone.get_params() == params and repr(clone) == repr(model)
    assert repr(model).startswith("GlobalLSPI(gamma=0.9, u_min=-2.0, u_max=2.0, n_centres=5,")
    assert GlobalLSPI(**params).check_params(2, 1).get_params() == params


# ---- the global_lspi stage is tested as long as the LWLSPI rows it is paired with -------------


@pytest.mark.parametrize(("duration", "expected"), [(0.5, 20), (10.0, 400)])
def test_the_stage_tests_for_the_paired_rows_duration_not_the_babbling_length(tmp_path, monkeypatch,
                                                                                duration, expected):
    import sims
    from pipeline.params import seed_doc, seed_for
    from pipeline.report.baseline_stages import global_lspi

    lengths, rollout = [], sims.rollout
    monkeypatch.setattr(sims, "rollout", lambda env, policy, starts, n, **kw: (
        lengths.append(n), rollout(env, policy, starts, n, **kw))[1])
    global_lspi({"settings": {"sensor": "wrapped", "gamma": 0.85, "n_centres": 5, "width": 1.0, "max_iter": 2},
                 "data": {"n_episodes": 2, "n_steps": 100}, "seed": seed_doc(seed_for(0, 0, "generate")),
                 "duration": duration}, {}, tmp_path)
    assert lengths == [expected]  # duration / dt (0.025 s), not data.n_steps = 100


@pytest.mark.filterwarnings("error::RuntimeWarning")  # the overflow is named, not warned of first
@pytest.mark.parametrize("kw", [{"n_centres": 5}, {"n_centres": 0, "poly_degree": 2}])
def test_data_too_large_for_float64_name_the_rescaling(batch, kw):
    # y * 1e200: "lower min_support" (wrong advice) with the RBF grid, a LAPACK error without
    y, u, y_next, j = batch
    with pytest.raises(DataValueError, match=r"are not finite .* \|y\| 9.99e\+199.*fix: rescale y and y_next"):
        GlobalLSPI(**{**KW, **kw}).fit(y * 1e200, u, y_next * 1e200, j)


def test_policy_at_before_fit_is_not_fitted():
    from lwlspi import NotFittedError

    with pytest.raises(NotFittedError, match=r"not fitted yet: call fit"):
        GlobalLSPI(**KW).policy_at(1)


# ---- the policy's columns of Psi^T Psibar, recomputed alone: the bytes of the whole product --


@pytest.mark.parametrize("F", [5, 16, 17, 31, 33, 45, 64, 65, 300, 627])
@pytest.mark.parametrize("N", [400, 4001])
def test_the_policys_columns_recomputed_alone_are_the_bytes_of_the_whole_product(F, N):
    from baselines.global_lspi import _policy_columns, _update_columns

    rng = np.random.default_rng(F * N)
    Psi, old, new = (rng.normal(size=(N, F)) for _ in range(3))
    B = 3  # q(u) = (1, u, u^2): every third column stays
    cols = _policy_columns(F, B)
    new[:, ::B] = old[:, ::B]
    C = Psi.T @ old
    _update_columns(C, Psi.T, new, cols)
    np.testing.assert_array_equal(C, Psi.T @ new)


def test_the_fit_with_the_policys_columns_alone_is_the_fit_with_the_whole_product(batch, monkeypatch):
    import baselines.global_lspi as G

    fast = GlobalLSPI(**dict(KW, max_iter=6)).fit(*batch)
    monkeypatch.setattr(G, "_update_columns", lambda C, Psi_t, Psi_next, cols: C.__setitem__(
        slice(None), Psi_t @ Psi_next))  # the whole product at every iteration, as before
    whole = GlobalLSPI(**dict(KW, max_iter=6)).fit(*batch)
    assert fast.n_iter_ == whole.n_iter_ >= 3
    for a, b in zip(fast.history_, whole.history_, strict=True):
        np.testing.assert_array_equal(a["theta"], b["theta"])
