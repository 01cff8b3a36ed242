"""lwlspi.dask: the chunked accumulation on a Dask LocalCluster of 2 worker processes equals the
single-process fit (fit_chunks on the same shards, bit for bit)."""

import functools
import sys
import warnings

import numpy as np
import pytest
from helpers import make_model, pendulum_data

pytest.importorskip("distributed", reason="the [dask] extra (pip install lwlspi[dask]) is not installed")

from lwlspi.dask import fit_dask  # noqa: E402


def shards_of(n_shards=3, seed=3):
    y, u, yn, j = pendulum_data(np.random.default_rng(seed), n_episodes=3, n_steps=150)
    terminal = np.zeros(y.shape[0], dtype=bool)
    terminal[::11] = True
    idx = np.array_split(np.arange(y.shape[0]), n_shards)
    return [(y[i], u[i], yn[i], j[i], terminal[i], None) for i in idx]


def load_shard(i):
    """A shard made on the worker (as a loader of a file would)."""
    return shards_of()[i]


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as c:
        yield c


@pytest.mark.parametrize("kw", [dict(max_iter=4), dict(evaluation="blended", obs_scale="std", max_iter=5),
                                dict(evaluation="blended", damping=0.5, max_iter=5),
                                dict(select_iterate="heldout", max_iter=3)])
def test_the_cluster_fit_equals_the_single_process_fit(client, kw):
    shards = shards_of()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = make_model(max_memory=None, **kw).fit_chunks(shards)
        got = fit_dask(make_model(**kw), shards, client=client)
        loaded = fit_dask(make_model(**kw), [functools.partial(load_shard, i) for i in range(3)], client=client)
    for m in (got, loaded):
        assert m.n_iter_ == ref.n_iter_ and m.selected_iteration_ == ref.selected_iteration_
        assert m.centres_.tobytes() == ref.centres_.tobytes()
        for a, b in zip(m.history_, ref.history_, strict=True):
            assert a["theta"].tobytes() == b["theta"].tobytes() and a["td_rms"] == b["td_rms"]
    # and the single-process chunked fit equals fit on the concatenated arrays to rounding
    y = np.concatenate([s[0] for s in shards])
    np.testing.assert_allclose(got.policy(y), ref.policy(y), rtol=0, atol=0)


def test_mirror_on_the_cluster_equals_fit_chunks_with_mirror(client):
    """The shards, then their mirror images (made on the workers), as fit_chunks reads them."""
    kw = dict(max_iter=3, obs_scale="std", mirror=([-1, -1], [-1]))
    shards = shards_of()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = make_model(max_memory=None, **kw).fit_chunks(shards)
        got = fit_dask(make_model(**kw), shards, client=client)
        plain = fit_dask(make_model(max_iter=3, obs_scale="std"), shards, client=client)
    assert got.centres_.tobytes() == ref.centres_.tobytes()
    assert got.theta_.tobytes() == ref.theta_.tobytes()
    # the standardisation of data + images is centred on the mirror plane (the data's is not)
    assert np.abs(got.obs_shift_).max() < 1e-12 < np.abs(plain.obs_shift_).max()
    with pytest.raises(ValueError, match="one sign per observation"):
        fit_dask(make_model(mirror=([1, -1, -1], [-1])), shards, client=client)


def test_empty_shards_are_left_out_as_fit_chunks_leaves_out_empty_chunks(client):
    y, u, yn, j, t, s = shards_of(2)[0]
    empty = (y[:0], u[:0], yn[:0], j[:0], t[:0], None)
    shards = [empty, *shards_of(2), empty]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = make_model(max_memory=None, max_iter=3).fit_chunks(shards)
        got = fit_dask(make_model(max_iter=3), shards, client=client)
    assert got.theta_.tobytes() == ref.theta_.tobytes()
    with pytest.raises(ValueError, match="every shard is empty"):
        fit_dask(make_model(), [empty, empty], client=client)


def test_the_default_is_a_local_cluster_of_two_processes():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = fit_dask(make_model(max_iter=2), shards_of(2))
        ref = make_model(max_iter=2, max_memory=None).fit_chunks(shards_of(2))
    assert m.theta_.tobytes() == ref.theta_.tobytes()


def test_the_core_does_not_import_dask():
    import subprocess

    code = "import lwlspi, sys; print(any(m.split('.')[0] in ('dask', 'distributed') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_bad_arguments_are_refused_before_a_cluster_starts(monkeypatch):
    """n_workers < 1 (a cluster without workers waits forever) and no shards: refused at once;
    LocalCluster is never called."""
    import distributed

    def no_cluster(*a, **k):
        raise AssertionError("a LocalCluster was started")

    monkeypatch.setattr(distributed, "LocalCluster", no_cluster)
    for model, shards, kw, needle in (
            (make_model(), shards_of(2), {"n_workers": 0}, "n_workers must be an integer >= 1"),
            (make_model(), shards_of(2), {"n_workers": -1}, "n_workers must be an integer >= 1"),
            (make_model(), shards_of(2), {"n_workers": True}, "n_workers must be an integer >= 1"),
            (make_model(), [], {}, "fit_dask got no shards")):
        with pytest.raises(ValueError, match=needle):
            fit_dask(model, shards, **kw)


def test_a_bad_shard_is_named(client):
    shards = shards_of()
    y, u, yn, j, terminal, s = shards[1]
    y = y.copy()
    y[4, 0] = np.nan
    shards[1] = (y, u, yn, j, terminal, s)
    with pytest.raises(ValueError, match=r"^shard 1: y contains NaN"):
        fit_dask(make_model(max_iter=2), shards, client=client)
    # a refit that fails leaves the earlier fit whole (as fit and fit_chunks do)
    m = fit_dask(make_model(max_iter=2), shards_of(), client=client)
    before = {k: v for k, v in vars(m).items() if k.endswith("_")}
    from lwlspi import DataWeightWarning

    constant = [(y, np.zeros_like(u), yn, j, t, s) for y, u, yn, j, t, s in shards_of()]
    with pytest.warns(DataWeightWarning, match=r"u\[:, \[0\]\] takes one value"):
        fit_dask(make_model(max_iter=1), constant, client=client)
    failing = functools.partial(np.broadcast_to, shape=(1, 5))  # pi_0 raises, on the workers
    with pytest.raises(ValueError, match="broadcast"):
        fit_dask(m.set_params(sigma2=0.5, initial_policy=failing), shards_of(), client=client)
    assert all(getattr(m, k) is v for k, v in before.items())


def test_unequal_weights_standardise_as_fit_chunks(client):
    shards = [(y, u, yn, j, t, 1.0 + (np.arange(len(y)) % 3)) for y, u, yn, j, t, _ in shards_of()]
    kw = dict(obs_scale="std", max_iter=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = make_model(max_memory=None, **kw).fit_chunks(shards)
        got = fit_dask(make_model(**kw), shards, client=client)
    assert got.obs_shift_.tobytes() == ref.obs_shift_.tobytes()
    assert got.obs_scale_.tobytes() == ref.obs_scale_.tobytes()
    assert got.theta_.tobytes() == ref.theta_.tobytes()
