"""Every bad input gets an error that names the argument, the value and the fix."""

import re

import numpy as np
import pytest

from lwlspi import LWLSPI, DimensionError, NotFittedError


def data(n=50, R=2, Q=1):
    rng = np.random.default_rng(0)
    return rng.normal(size=(n, R)), rng.uniform(-1, 1, (n, Q)), rng.normal(size=(n, R)), rng.normal(size=n)


def model(**kw):
    params = dict(sigma2=5.0, w_min=0.1, gamma=0.85, u_min=[-1.0], u_max=[1.0], max_iter=2)
    params.update(kw)
    return LWLSPI(**params)


@pytest.mark.parametrize(
    "kw, pattern",
    [
        (dict(gamma=1.2), r"gamma must be in \[0, 1\), got 1\.2: use a discount"),
        (dict(gamma=-0.1), r"gamma must be in \[0, 1\), got -0\.1"),
        (dict(gamma=1.0), r"gamma must be in \[0, 1\), got 1\.0"),
        (dict(w_min=0.0), r"w_min must be in \(0, 1\), got 0\.0: use an activation threshold"),
        (dict(w_min=1.0), r"w_min must be in \(0, 1\), got 1\.0"),
        (dict(sigma2=0.0), r"sigma2 must be > 0 .*got 0\.0: pass a positive width"),
        (dict(sigma2=-1.0), r"sigma2 must be > 0"),
        (dict(sigma2=[0.1, -0.2]), r"sigma2 must be > 0 .*\[0\.1, -0\.2\]"),
        (dict(sigma2=[0.1, 0.2, 0.3]), r"sigma2 must be a scalar or have shape \(2,\), got shape \(3,\)"),
        (dict(u_min=[1.0], u_max=[1.0]), r"u_min must be < u_max .*u_min\[0\]=1\.0 >= u_max\[0\]=1\.0: swap"),
        (dict(u_min=[2.0], u_max=[1.0]), r"u_min must be < u_max"),
        (dict(u_min=[-1.0, -1.0]), r"u_min must be a scalar or have shape \(1,\), got shape \(2,\)"),
        (dict(policy_improvement="newton"), r"policy_improvement must be 'box' or 'clip', got 'newton'"),
        (dict(max_iter=0), r"max_iter must be an integer >= 1, got 0"),
        (dict(max_iter=2.5), r"max_iter must be an integer >= 1, got 2\.5"),
        (dict(tol=-1.0), r"tol must be in \[0, inf\), got -1\.0"),
        (dict(ridge=float("nan")), r"ridge must be in \[0, inf\), got nan"),
        (dict(singular="inv"), r"singular must be 'lstsq' or 'solve', got 'inv'"),
        (dict(accumulation="loop"), r"accumulation must be 'matmul' or 'einsum', got 'loop'"),
        (dict(initial_policy=3), r"initial_policy must be None .* or a callable y -> u, got 3"),
        (dict(normalise_weights="yes"), r"normalise_weights must be True or False, got 'yes'"),
        (dict(rcond=0.0), r"rcond must be in \(0, 1\), got 0\.0"),
    ],
)
def test_bad_hyper_parameters_are_named_at_fit(kw, pattern):
    m = model(**kw)  # the constructor only stores
    with pytest.raises(ValueError, match=pattern):
        m.fit(*data())


def test_dimension_errors_are_value_errors():
    assert issubclass(DimensionError, ValueError)
    assert issubclass(NotFittedError, ValueError) and issubclass(NotFittedError, AttributeError)


@pytest.mark.parametrize(
    "which, value, exc, pattern",
    [
        (0, np.zeros(50), DimensionError, r"y must be a 2-d array .*got shape \(50,\).*reshape\(-1, 1\)"),
        (1, np.zeros((49, 1)), DimensionError, r"u must have shape \(50, 1\) to match y .*got \(49, 1\)"),
        (2, np.zeros((50, 3)), DimensionError, r"y_next must have shape \(50, 2\) to match y"),
        (3, np.zeros(49), DimensionError, r"j must have shape \(50,\)"),
        (3, np.zeros((50, 1)), DimensionError, r"j must be a 1-d array"),
        (1, np.zeros((50, 2)), DimensionError, r"u_min must be a scalar or have shape \(2,\)"),
    ],
)
def test_shape_errors_say_what_was_expected_and_found(which, value, exc, pattern):
    args = list(data())
    args[which] = value
    with pytest.raises(exc, match=pattern):
        model().fit(*args)


@pytest.mark.parametrize("which, name", [(0, "y"), (1, "u"), (2, "y_next"), (3, "j")])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_and_inf_are_rejected_with_their_position(which, name, bad):
    args = [a.copy() for a in data()]
    args[which].flat[7] = bad
    with pytest.raises(ValueError, match=rf"{name} contains NaN or inf \(first at index .*remove or impute"):
        model().fit(*args)


def test_empty_data_is_rejected():
    with pytest.raises(ValueError, match=r"y is empty .*at least one transition"):
        model().fit(np.zeros((0, 2)), np.zeros((0, 1)), np.zeros((0, 2)), np.zeros(0))


def test_bad_terminal_and_sample_weight():
    y, u, yn, j = data()
    with pytest.raises(DimensionError, match=r"terminal must have shape \(50,\), got \(3,\)"):
        model().fit(y, u, yn, j, terminal=np.zeros(3, bool))
    with pytest.raises(ValueError, match=r"terminal must be boolean"):
        model().fit(y, u, yn, j, terminal=np.full(50, 2))
    with pytest.raises(ValueError, match=r"sample_weight must be >= 0, got -1\.0 at row 0"):
        model().fit(y, u, yn, j, sample_weight=-np.ones(50))
    with pytest.raises(ValueError, match=r"sample_weight contains NaN or inf"):
        model().fit(y, u, yn, j, sample_weight=np.full(50, np.nan))


def test_use_before_fit_raises_not_fitted():
    m = model()
    for call in (lambda: m.policy(np.zeros((1, 2))), lambda: m.q_value(np.zeros((1, 2)), np.zeros((1, 1))),
                 lambda: m.policy_at(0), lambda: m.save("x.npz")):
        with pytest.raises(NotFittedError, match=r"not fitted yet: call fit"):
            call()


def test_prediction_inputs_are_checked():
    m = model().fit(*data())
    with pytest.raises(DimensionError, match=r"y must have 2 columns .*got shape \(4, 3\)"):
        m.policy(np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"y contains NaN"):
        m.policy(np.array([[np.nan, 0.0]]))
    with pytest.raises(DimensionError, match=r"u must have shape \(4, 1\), got \(4, 2\)"):
        m.q_value(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"i must be an integer in \[0, 2\]"):
        m.policy_at(3)


def test_bad_initial_policy_output():
    with pytest.raises(DimensionError, match=r"initial_policy must map y of shape \(50, 2\) to u of shape \(50, 1\), got \(50, 2\)"):
        model(initial_policy=lambda y: y).fit(*data())


def test_load_rejects_foreign_files(tmp_path):
    path = tmp_path / "other.npz"
    np.savez(path, header=np.str_('{"format": "something-else"}'))
    with pytest.raises(ValueError, match="not an LWLSPI model file"):
        LWLSPI.load(path)


def test_a_file_that_is_no_model_is_named_as_such(tmp_path):
    """Garbage bytes, one .npy array, another .npz, a foreign header: one ValueError saying the
    file is not a model LWLSPI.save wrote (never numpy's advice to allow pickles)."""
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip file at all")
    one = tmp_path / "one.npy"
    np.save(one, np.arange(3))
    other = tmp_path / "other.npz"
    np.savez(other, a=np.arange(3))
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, header=np.array('{"format": "something-else"}'))
    for path, reason in ((garbage, "numpy cannot read it as .npz"), (one, "holds one array"),
                         (other, "no 'header' entry"), (foreign, "format 'something-else'")):
        with pytest.raises(ValueError) as info:
            LWLSPI.load(path)
        msg = str(info.value)
        assert msg.startswith(f"{path} is not an LWLSPI model file") and reason in msg, msg
        assert "pickle" not in msg
    with pytest.raises(FileNotFoundError):
        LWLSPI.load(tmp_path / "missing.npz")


def test_policy_of_no_rows_is_empty_and_one_sample_gets_the_right_hint():
    m = model().fit(*data())
    assert m.policy(np.zeros((0, 2))).shape == (0, 1)
    assert m.q_value(np.zeros((0, 2)), np.zeros((0, 1))).shape == (0,)
    with pytest.raises(DimensionError, match=r"x.reshape\(1, -1\) for one sample"):
        m.policy(np.array([0.1, -0.2]))
    with pytest.raises(ValueError, match="fit needs at least one transition"):
        model().fit(np.zeros((0, 2)), np.zeros((0, 1)), np.zeros((0, 2)), np.zeros(0))


def test_a_damaged_model_file_is_refused_at_load(tmp_path):
    """A missing entry, an array of the wrong shape, a 'std' model without its scaling: refused
    by load (not a matmul error in policy, not a silent identity scaling)."""
    good = tmp_path / "good.npz"
    model(obs_scale="std").fit(*data()).save(good)
    with np.load(good) as f:
        entries = {k: f[k] for k in f.files}
    cases = {"history_td_rms": "it has no 'history_td_rms'", "theta": "'theta' has shape",
             "obs_shift": "needs 'obs_shift' and 'obs_scale'"}
    for key, needle in cases.items():
        damaged = dict(entries)
        if key == "theta":
            damaged["theta"] = entries["theta"][:-1]
        else:
            damaged.pop(key)
        path = tmp_path / f"no_{key}.npz"
        np.savez(path, **damaged)
        with pytest.raises(ValueError, match=re.escape(needle)) as info:
            LWLSPI.load(path)
        assert str(info.value).startswith(f"{path} is a damaged LWLSPI model file")
    np.testing.assert_array_equal(LWLSPI.load(good).policy(data()[0]), LWLSPI.load(good).policy(data()[0]))


def test_a_source_that_changes_between_passes_is_refused():
    y, u, yn, j = data(600)
    chunks = [(y[a:a + 100], u[a:a + 100], yn[a:a + 100], j[a:a + 100]) for a in range(0, 600, 100)]
    for later in (chunks[:-2], chunks + chunks[:1]):
        calls = []

        def source(later=later, calls=calls):
            calls.append(1)
            return iter(chunks if len(calls) == 1 else later)

        with pytest.raises(ValueError, match="the source gave .* rows on this pass and 600 on the first"):
            model().fit_chunks(source)


def test_scikit_learn_can_clone_and_set_params():
    from sklearn.base import clone

    m = model(gamma=0.7, mirror=([1, -1], [-1]))
    c = clone(m)
    assert c is not m and c.get_params() == m.get_params() and c.get_params(deep=False) == m.get_params()
    assert c.set_params(gamma=0.5, max_iter=3) is c and (c.gamma, c.max_iter, m.gamma) == (0.5, 3, 0.7)
    with pytest.raises(ValueError, match="'gama' is not a parameter of LWLSPI"):
        c.set_params(gama=0.5)
    with pytest.raises(ValueError, match=r"gamma must be in \[0, 1\)"):
        c.set_params(gamma=2.0).fit(*data())


def test_given_centres_dimensions_and_complex_values_are_checked():
    y, u, yn, j = data()
    for centres, needle in ((np.zeros((0, 2)), r"centres must have shape \(K, 2\) with K >= 1, got \(0, 2\)"),
                            (np.zeros((3, 1)), r"centres must have shape \(K, 2\) with K >= 1, got \(3, 1\)"),
                            (np.array([[0.0, np.nan]]), "centres contains NaN or inf")):
        for fit in ("fit", "fit_chunks"):
            m = model(centres=centres)
            with pytest.raises(ValueError, match=needle):
                m.fit(y, u, yn, j) if fit == "fit" else m.fit_chunks([(y, u, yn, j)])
    for n_obs, n_act in ((-1, 1), (0, 1), (2, 0), (2.5, 1), (True, 1)):
        with pytest.raises(ValueError, match=r"must be an integer >= 1 \(a number of dimensions\)"):
            model().check_params(n_obs, n_act)
    with pytest.raises(ValueError, match="y must be real numbers, got complex values"):
        model().fit(y + 1j, u, yn, j)


def test_fit_chunks_takes_empty_chunks_and_loaders():
    """Chunks may have any length, 0 included, and may be callables returning one (as fit_dask
    takes them): the same fit as the list of arrays."""
    import functools

    y, u, yn, j = data(300)
    parts = [(y[a:a + 100], u[a:a + 100], yn[a:a + 100], j[a:a + 100]) for a in range(0, 300, 100)]
    empty = (y[:0], u[:0], yn[:0], j[:0])
    ref = model(max_memory=None).fit_chunks(parts)
    got = model(max_memory=None).fit_chunks([empty, parts[0], functools.partial(lambda p: p, parts[1]),
                                             empty, parts[2]])
    assert got.theta_.tobytes() == ref.theta_.tobytes()


def test_the_saved_bytes_do_not_depend_on_n_jobs(tmp_path):
    y, u, yn, j = data(400)
    for n_jobs in (1, 2):
        model(n_jobs=n_jobs, max_memory=20_000).fit(y, u, yn, j).save(tmp_path / f"m{n_jobs}.npz")
    assert (tmp_path / "m1.npz").read_bytes() == (tmp_path / "m2.npz").read_bytes()
    assert LWLSPI.load(tmp_path / "m2.npz").n_jobs == 1


@pytest.mark.parametrize("path", ["fit", "fit_chunks", "chunked"])
def test_a_fit_that_raises_leaves_the_earlier_fit_whole(path):
    """The centres of a failed refit used to stay with the earlier theta (a mixed model, or a
    raw numpy error from policy()); now a fit replaces the fitted state whole or not at all."""
    from lwlspi import DivergenceError

    y, u, yn, j = data(200)
    kw = dict(max_memory=20_000) if path == "chunked" else {}
    m = model(**kw).fit(y, u, yn, j)
    before = {k: v for k, v in vars(m).items() if k.endswith("_")}
    policy = m.policy(y[:5])

    def bad_start(states):
        raise DivergenceError("stop", 1, "theta", [0])

    m.set_params(initial_policy=bad_start, sigma2=0.5)  # other centres, then the fit raises
    with pytest.raises(DivergenceError):
        m.fit_chunks([(y, u, yn, j)]) if path == "fit_chunks" else m.fit(y, u, yn, j)
    after = {k: v for k, v in vars(m).items() if k.endswith("_")}
    assert after.keys() == before.keys()
    assert all(after[k] is before[k] for k in before)
    assert m.policy(y[:5]).tobytes() == policy.tobytes()
    fresh = model(initial_policy=bad_start)
    with pytest.raises(DivergenceError):
        fresh.fit(y, u, yn, j)
    with pytest.raises(NotFittedError):
        fresh.policy(y[:1])
    assert not [k for k in vars(fresh) if k.endswith("_")]


def test_save_is_whole_or_not_at_all(tmp_path, monkeypatch):
    """A write that fails part way (disk full) leaves the earlier file at the path, and no
    temporary file beside it; the saved file has the ordinary permissions."""
    y, u, yn, j = data(100)
    m = model().fit(y, u, yn, j)
    target = tmp_path / "m.npz"
    m.save(target)
    good = target.read_bytes()
    assert target.stat().st_mode & 0o777 == 0o666 & ~__import__("lwlspi.files").files.umask()

    def full(file, **arrays):
        file.write(b"PK partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", full)
    with pytest.raises(OSError, match="No space left"):
        m.save(target)
    assert target.read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == ["m.npz"]


def test_the_exported_helpers_take_scalars_and_name_a_wrong_shape():
    """allocate_centres took only an (R,) inv_sigma2 (TypeError on a float), box_minimise only
    (Q,) bounds (IndexError; clip_minimise takes scalars), local_derivatives any M (a bare
    broadcast error), and box_minimise H and g of different rows or commands (a reshape error). Scalars now mean every dimension, with the same bytes as the arrays."""
    from lwlspi import allocate_centres, box_minimise, local_derivatives
    from lwlspi.weights import allocate_centres_sequential

    y = np.random.default_rng(1).normal(size=(300, 2))
    for alloc in (allocate_centres, allocate_centres_sequential):
        assert alloc(y, 2.0, 0.1).tobytes() == alloc(y, np.array([2.0, 2.0]), 0.1).tobytes()
        assert alloc(y, np.float64(2.0), 0.1).shape[1] == 2
        with pytest.raises(ValueError, match=r"inv_sigma2 must be a scalar or have shape \(2,\)"):
            alloc(y, [1.0, 2.0, 3.0], 0.1)
    rng = np.random.default_rng(2)
    A = rng.normal(size=(50, 2, 2))
    H, g = A @ np.swapaxes(A, 1, 2), rng.normal(size=(50, 2))
    assert box_minimise(H, g, -1, 1).tobytes() == box_minimise(H, g, [-1.0, -1.0], [1.0, 1.0]).tobytes()
    with pytest.raises(ValueError, match=r"u_max must be a scalar or have shape \(2,\)"):
        box_minimise(H, g, -1, [1.0, 1.0, 1.0])
    for bad_H, bad_g in ((H[:49], g), (H, g[:, :1]), (H[:, 0], g), (H, g[:, 0])):
        with pytest.raises(ValueError, match=r"box_minimise expects H of shape \(n, Q, Q\) and g of shape \(n, Q\)"):
            box_minimise(bad_H, bad_g, -1, 1)
    with pytest.raises(ValueError, match=r"theta must have shape \(K, 10\) for n_obs=2 and n_act=1"):
        local_derivatives(np.zeros((3, 9)), 2, 1)


@pytest.mark.parametrize("kw, pattern", [
    (dict(terminal=[0.5] + [0] * 49), r"terminal must be boolean \(or 0/1\), got 0\.5 at row 0: pass True"),
    (dict(sample_weight=[1.0] * 7 + [-2.0] + [1.0] * 42), r"sample_weight must be >= 0, got -2\.0 at row 7: pass 0"),
    (dict(sample_weight=[0.0] * 50), r"at least one positive entry, got all 0: give"),
])
def test_bad_data_values_name_the_row_and_the_fix(kw, pattern):
    y, u, yn, j = data()
    with pytest.raises(ValueError, match=pattern):
        model().fit(y, u, yn, j, **kw)


@pytest.mark.parametrize("kw, pattern", [
    (dict(u_min=-np.inf), r"u_min must be finite, got -inf: pass the finite limits"),
    (dict(sigma2=None), r"sigma2 must be a number or an array of numbers, got None"),
    (dict(sigma2=True), r"sigma2 must be a number or an array of numbers, got True"),
    (dict(max_memory="0.5"), r"max_memory must be at least 1 byte, got '0\.5'"),
    (dict(max_memory=True), r"max_memory must be None, a number of bytes"),
])
def test_bad_parameters_name_the_fix(kw, pattern):
    with pytest.raises(ValueError, match=pattern):
        model(**kw).fit(*data())


def test_a_float_number_of_bytes_is_a_budget_and_a_changing_source_is_named():
    y, u, yn, j = data(300)
    assert model(max_memory=1e16).fit(y, u, yn, j).theta_.tobytes() == \
        model(max_memory=10**16).fit(y, u, yn, j).theta_.tobytes()
    with pytest.raises(TypeError, match=r"fit_chunks needs a list of chunks .* got NoneType"):
        model().fit_chunks(None)
    passes = []

    def source():  # one column more from the second pass on
        passes.append(1)
        w = y if len(passes) == 1 else np.hstack([y, y[:, :1]])
        return iter([(w, u, w, j)])

    with pytest.raises(ValueError, match=r"gave chunks of 3 and 1 columns \(chunk 0\) on this pass and 2 and 1 on the first"):
        model().fit_chunks(source)


def test_warnings_name_the_caller_s_line():
    """The DataWeightWarning and the DivergenceWarning named a line inside lwlspi (so Python's
    default filter showed one per lwlspi line, whoever called); they name the caller's line."""
    import warnings

    from lwlspi import DataWeightWarning

    y, u, yn, j = data()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = model(sigma2=0.01, w_min=0.5).fit(y, u, yn, j)
        m.policy(np.full((1, 2), 1e200))
    kinds = {w.category.__name__: w.filename for w in caught}
    assert issubclass(DataWeightWarning, UserWarning) and set(kinds) >= {"DataWeightWarning", "DivergenceWarning"}
    assert set(kinds.values()) == {__file__}, kinds


@pytest.mark.parametrize("how", ["fit", "fit_chunks"])
def test_a_command_that_never_varies_is_warned_of(how):
    """u constant in the data: the box minimiser then reported a bang-bang policy as converged,
    and clip a zero one, neither with a word. Now a DataWeightWarning names the dimension."""
    import warnings

    from lwlspi import DataWeightWarning

    y, u, yn, j = data(200, Q=2)
    u[:, 1] = 0.25
    for kw in (dict(), dict(sample_weight=np.r_[np.ones(199), 0.0])):
        with pytest.warns(DataWeightWarning, match=r"u\[:, \[1\]\] takes one value in every transition fitted \(\[0\.25\]\)"):
            m = model(u_min=[-1.0, -1.0], u_max=[1.0, 1.0])
            m.fit(y, u, yn, j, **kw) if how == "fit" else m.fit_chunks([(y, u, yn, j, None, kw.get("sample_weight"))])
    u[-1, 1] = 0.5  # varies, but only in a row of weight 0: still one value in the data fitted
    with pytest.warns(DataWeightWarning, match=r"takes one value"):
        model(u_min=[-1.0, -1.0], u_max=[1.0, 1.0]).fit(y, u, yn, j, sample_weight=np.r_[np.ones(199), 0.0])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model(u_min=[-1.0, -1.0], u_max=[1.0, 1.0]).fit(y, u, yn, j)
    assert not [w for w in caught if "takes one value" in str(w.message)]
