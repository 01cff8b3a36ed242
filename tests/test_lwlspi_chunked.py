"""Memory bounded in N: the chunked accumulation equals the in-memory pass, for every chunk size
and every number of threads."""

import os
import platform
import subprocess
import sys
import warnings

import numpy as np
import pytest
from helpers import make_model, weighted_transitions

from lwlspi import LWLSPI
from lwlspi.chunked import chunk_rows, in_memory_bytes, parse_bytes
from lwlspi.features import n_features
from lwlspi.model import ChunkedLSTD, _InMemoryLSTD


@pytest.fixture(scope="module")
def data():
    return weighted_transitions(9, n_episodes=3, n_steps=150)


def fit(data, rows=None, **kw):
    y, u, yn, j, terminal, weight = data
    m = make_model(**kw)
    m._chunk_rows = rows
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return m.fit(y, u, yn, j, terminal=terminal, sample_weight=weight)


CONVERGING = {  # each converges (tol 1e-9) on these data, so rounding is not amplified
    "default": dict(sigma2=2.0, w_min=0.2, gamma=0.3),
    "blended, obs_scale": dict(sigma2=0.5, w_min=0.2, gamma=0.5, evaluation="blended", obs_scale="std"),
    "blended, damping": dict(sigma2=0.5, w_min=0.2, gamma=0.5, evaluation="blended", damping=0.3),
    "raw weights, damping": dict(sigma2=2.0, w_min=0.2, gamma=0.3, normalise_weights=False, damping=0.3),
    "select_iterate=heldout": dict(sigma2=2.0, w_min=0.2, gamma=0.3, select_iterate="heldout"),
}


@pytest.mark.parametrize("name", CONVERGING)
@pytest.mark.parametrize("rows", [1, 7, 64, 333, 100000])
def test_chunked_equals_in_memory_to_1e_10(data, name, rows):
    kw = dict(CONVERGING[name], tol=1e-9, max_iter=60)
    ref = fit(data, **kw, max_memory=None)
    got = fit(data, rows=rows, **kw)
    assert ref.converged_ and got.converged_ and got.n_iter_ == ref.n_iter_
    np.testing.assert_array_equal(got.centres_, ref.centres_)
    scale = np.abs(ref.theta_).max()
    np.testing.assert_allclose(got.theta_, ref.theta_, rtol=1e-10, atol=1e-10 * scale)
    for a, b in zip(got.history_, ref.history_, strict=True):
        np.testing.assert_allclose(a["td_rms"], b["td_rms"], rtol=1e-10)
        if "bellman_residual" in b:
            np.testing.assert_allclose(a["bellman_residual"], b["bellman_residual"], rtol=1e-10)
    assert got.selected_iteration_ == ref.selected_iteration_
    y = data[0]
    np.testing.assert_allclose(got.policy(y), ref.policy(y), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("name", ["default", "blended, damping"])
def test_chunks_of_several_outer_product_blocks_agree_to_1e_10(name):
    """A chunk's weighted outer products are summed in blocks of about 2^18 values
    (ChunkKernel.outer: 2621 rows for A^phi at M = 10, 6553 for the u-columns), the in-memory
    pass's in blocks of 32768 rows: chunks of 8000 rows, several blocks each, agree to 1e-10."""
    big = weighted_transitions(9, n_episodes=80, n_steps=200)  # 16000 rows
    kw = dict(CONVERGING[name], tol=1e-9, max_iter=60)
    ref = fit(big, **kw, max_memory=None)
    got = fit(big, rows=8000, **kw)
    assert ref.converged_ and got.converged_ and got.n_iter_ == ref.n_iter_
    scale = np.abs(ref.theta_).max()
    np.testing.assert_allclose(got.theta_, ref.theta_, rtol=1e-10, atol=1e-10 * scale)
    assert not np.array_equal(got.theta_, ref.theta_)  # another order of summation, not the same path


@pytest.mark.parametrize("kw", [{}, dict(evaluation="blended", max_iter=6),
                                dict(evaluation="blended", damping=0.5, max_iter=6), dict(select_iterate="train")])
def test_every_n_jobs_gives_the_same_bytes(data, kw):
    a = fit(data, rows=50, n_jobs=1, **kw)
    b = fit(data, rows=50, n_jobs=2, **kw)
    assert a.theta_.tobytes() == b.theta_.tobytes()
    for ha, hb in zip(a.history_, b.history_, strict=True):
        assert ha["theta"].tobytes() == hb["theta"].tobytes() and ha["td_rms"] == hb["td_rms"]


def test_the_default_budget_keeps_the_reproduction_s_sizes_in_memory():
    """N up to 21000 and K up to 300 (the committed reproduction) run the in-memory pass at the
    default budget, so they are bit-identical to max_memory=None; 10^6 x 200 models do not."""
    M = n_features(2, 1)
    budget = parse_bytes(LWLSPI().max_memory)
    assert in_memory_bytes(21000, 300, M) <= budget
    assert in_memory_bytes(10**6, 200, M) > budget
    assert in_memory_bytes(21000, 300, n_features(4, 1)) <= budget


def test_the_path_is_chosen_from_the_budget(data, monkeypatch):
    seen = []
    for cls in (ChunkedLSTD, _InMemoryLSTD):
        orig = cls.__init__

        def spy(self, *a, _orig=orig, **k):
            seen.append(type(self).__name__)
            _orig(self, *a, **k)

        monkeypatch.setattr(cls, "__init__", spy)
    small = fit(data, max_memory=10_000, max_iter=3)   # 10 kB: chunks
    default = fit(data, max_iter=3)
    none = fit(data, max_memory=None, max_iter=3)
    assert seen == ["ChunkedLSTD", "_InMemoryLSTD", "_InMemoryLSTD"]
    assert default.theta_.tobytes() == none.theta_.tobytes()
    np.testing.assert_allclose(small.theta_, none.theta_, rtol=1e-6, atol=1e-8 * np.abs(none.theta_).max())


def test_sizes_and_budgets():
    assert parse_bytes("2GB") == 2 * 10**9 and parse_bytes("1.5GiB") == int(1.5 * 2**30)
    assert parse_bytes("512MB") == 512 * 10**6 and parse_bytes(4096) == 4096 and parse_bytes(None) is None
    for bad in ("lots", "-1GB", 0, "2 XB"):
        with pytest.raises(ValueError, match="max_memory must be"):
            parse_bytes(bad)
    M = n_features(2, 1)
    rows = chunk_rows(parse_bytes("2GB"), 200, M)
    assert 256 <= rows and rows * 200 <= 2**21 + 256 * 200   # about 16 MB of weights per chunk
    assert chunk_rows(100_000, 200, M) * 2 * 8 * 6 * 200 <= 100_000  # two chunks within the budget
    # threads: their chunks' working sets within the other half of the budget (it was passed by
    # half again with n_jobs=2 at small budgets); at the default, n_jobs as asked
    from lwlspi.chunked import _row_bytes, chunk_threads

    for budget in (10**5, 5 * 10**7, 3 * 10**8):
        rows = chunk_rows(budget, 200, M)
        threads = chunk_threads(budget, rows, 200, M, 8)
        assert 1 <= threads <= 8 and threads * rows * _row_bytes(200, M) <= max(budget // 2, rows * _row_bytes(200, M))
    assert chunk_threads(10**5, chunk_rows(10**5, 200, M), 200, M, 2) == 2
    assert chunk_threads(parse_bytes("2GB"), rows, 200, M, 4) == 4 and chunk_threads(None, 10, 200, M, 3) == 3


def test_the_chunks_are_even_in_number_and_nearly_equal_in_size():
    """Two threads end a pass together: an even number of chunks, the last one nearly full, at
    most `rows` each; one chunk where the rows fit in one (the in-memory bytes stay put)."""
    from lwlspi.chunked import even_chunks

    assert even_chunks(10**6, 23301) == 22728 and even_chunks(10**7, 23301) == 23256
    for rows in (1, 3, 50, 256, 23301):
        for N in list(range(1, 3000)) + [10**5 + 1, 10**6, 10**7 + 3]:
            r = even_chunks(N, rows)
            n, wanted = -(-N // r), -(-N // rows)
            assert 1 <= r <= rows
            if wanted == 1:
                assert r == rows
            elif wanted + wanted % 2 <= r:
                assert n == wanted + wanted % 2 and N - (n - 1) * r >= r - n


def as_chunks(data, sizes):
    """The data cut into consecutive chunks of the given sizes (the last takes the rest)."""
    y, u, yn, j, terminal, weight = data
    cuts = np.cumsum(sizes)
    cuts = cuts[cuts < y.shape[0]]
    return [tuple(a[idx] for a in (y, u, yn, j, terminal, weight))
            for idx in np.split(np.arange(y.shape[0]), cuts)]


@pytest.mark.parametrize("name", CONVERGING)
@pytest.mark.parametrize("sizes, rows", [([450], None), ([1, 99, 200], None), ([130] * 4, 17)])
def test_fit_chunks_equals_fit_on_the_concatenated_arrays(data, name, sizes, rows):
    kw = dict(CONVERGING[name], tol=1e-9, max_iter=60)
    ref = fit(data, **kw, max_memory=None)
    m = make_model(**kw)
    m._chunk_rows = rows
    chunks = as_chunks(data, sizes)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = m.fit_chunks(chunks)                       # a list: re-iterable
        again = make_model(**kw).fit_chunks(lambda: iter(chunks))  # a function: a fresh iterator
    assert got.converged_ and got.n_iter_ == ref.n_iter_
    if "obs_scale" not in kw:  # the allocation carries over from chunk to chunk: the same centres
        np.testing.assert_array_equal(got.centres_, ref.centres_)
    np.testing.assert_allclose(got.centres_, ref.centres_, rtol=1e-12, atol=1e-14)  # std: rounding
    np.testing.assert_allclose(got.obs_shift_, ref.obs_shift_, rtol=1e-12)
    np.testing.assert_allclose(got.obs_scale_, ref.obs_scale_, rtol=1e-12)
    scale = np.abs(ref.theta_).max()
    np.testing.assert_allclose(got.theta_, ref.theta_, rtol=1e-10, atol=1e-10 * scale)
    np.testing.assert_allclose(again.theta_, ref.theta_, rtol=1e-10, atol=1e-10 * scale)
    assert got.selected_iteration_ == ref.selected_iteration_


@pytest.mark.parametrize("name", ["default", "blended, obs_scale", "select_iterate=heldout"])
def test_fit_chunks_with_mirror_equals_fit_with_mirror(data, name):
    """mirror in fit_chunks: each pass reads the chunks, then their mirror images (the rows of
    fit's mirror_transitions), so the same centres and theta as fit, to rounding."""
    kw = dict(CONVERGING[name], tol=1e-9, max_iter=60)
    mirror = ([-1, -1], [-1])  # the pendulum in (q, qdot): q -> -q, tau -> -tau
    ref = fit(data, **kw, mirror=mirror, max_memory=None)
    plain = fit(data, **kw, max_memory=None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = make_model(**kw, mirror=mirror).fit_chunks(as_chunks(data, [1, 99, 200]))
    assert ref.converged_ and got.converged_ and got.n_iter_ == ref.n_iter_
    assert ref.centres_.shape[0] > plain.centres_.shape[0]  # the images cover new states
    np.testing.assert_allclose(got.centres_, ref.centres_, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(got.obs_shift_, ref.obs_shift_, rtol=1e-12, atol=1e-14)
    scale = np.abs(ref.theta_).max()
    np.testing.assert_allclose(got.theta_, ref.theta_, rtol=1e-10, atol=1e-10 * scale)
    assert got.selected_iteration_ == ref.selected_iteration_
    with pytest.raises(ValueError, match="one sign per observation"):
        make_model(mirror=([1, -1, -1], [-1])).fit_chunks(as_chunks(data, [200]))


def test_fit_chunks_reads_short_chunks_and_names_a_bad_one(data):
    y, u, yn, j, terminal, weight = data
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        short = make_model(max_iter=2).fit_chunks([(y[:200], u[:200], yn[:200], j[:200]),
                                                   (y[200:], u[200:], yn[200:], j[200:], None, None)])
        full = make_model(max_iter=2, max_memory=None).fit(y, u, yn, j)
    np.testing.assert_allclose(short.theta_, full.theta_, rtol=1e-9, atol=1e-9 * np.abs(full.theta_).max())
    bad = y[200:].copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match=r"chunk 1 \(rows from 200\): y contains NaN .*row 5"):
        make_model().fit_chunks([(y[:200], u[:200], yn[:200], j[:200]), (bad, u[200:], yn[200:], j[200:])])
    with pytest.raises(TypeError, match="several times"):
        make_model().fit_chunks(c for c in [(y, u, yn, j)])
    with pytest.raises(ValueError, match="gave no chunks"):
        make_model().fit_chunks([])


def test_a_chunk_may_have_no_weight_and_pi_0_sees_observations_as_given(data):
    """A chunk whose sample weights are all 0 is allowed (the total must be positive), and with
    obs_scale="std" a callable initial policy gets the observations in the user's units, in fit
    as in policy_at(0)."""
    y, u, yn, j, terminal, weight = data
    seen = []

    def pi0(obs):
        seen.append(obs.copy())
        return -0.1 * obs[:, :1]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = make_model(max_iter=2, obs_scale="std", initial_policy=pi0).fit(y, u, yn, j)
        chunked = make_model(max_iter=2, obs_scale="std", initial_policy=pi0)
        chunked.fit_chunks([(y[:100], u[:100], yn[:100], j[:100], None, np.zeros(100)),
                            (y[100:], u[100:], yn[100:], j[100:])])
    np.testing.assert_allclose(seen[0], yn, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.concatenate(seen[1:]), yn, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(m.policy_at(0)(yn), np.clip(-0.1 * yn[:, :1], -5, 5))
    ref = make_model(max_iter=2, max_memory=None, obs_scale="std", initial_policy=pi0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref.fit(y, u, yn, j, sample_weight=np.r_[np.zeros(100), np.ones(y.shape[0] - 100)])
    np.testing.assert_allclose(chunked.theta_, ref.theta_, rtol=1e-9, atol=1e-9 * np.abs(ref.theta_).max())


def test_the_largest_reproduction_fit_is_bit_identical_at_the_default_budget():
    """N = 21000 transitions and K near 300 models (the committed reproduction's largest): the
    default budget runs the in-memory pass, so the bytes equal max_memory=None's."""
    rng = np.random.default_rng(0)
    y = np.column_stack([rng.uniform(-np.pi, np.pi, 21000), rng.uniform(-6, 6, 21000)])
    u = rng.uniform(-5, 5, (21000, 1))
    yn = y + 0.025 * np.column_stack([y[:, 1], u[:, 0] + 9.81 * np.sin(y[:, 0])])
    j = -np.exp(-((np.cos(y[:, 0]) - 1.0) ** 2)) + 0.01 * u[:, 0] ** 2
    fits = []
    for budget in ("2GB", None):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fits.append(LWLSPI(sigma2=0.025, w_min=0.03, u_min=-5, u_max=5, max_iter=2,
                               max_memory=budget).fit(y, u, yn, j))
    assert 250 <= fits[0].centres_.shape[0] <= 400
    assert fits[0].theta_.tobytes() == fits[1].theta_.tobytes()
    assert [h["td_rms"] for h in fits[0].history_] == [h["td_rms"] for h in fits[1].history_]


@pytest.mark.parametrize("n_jobs", [1, 2])
def test_weights_kept_between_passes_change_nothing(data, n_jobs):
    """Within the budget the first chunks keep hat w at y and ybar between passes (half the
    budget): the bytes equal those of recomputing them every pass."""
    kw = dict(evaluation="blended", max_iter=4, n_jobs=n_jobs)
    kept = make_model(max_memory="1GB", **kw)      # every chunk's weights kept
    some = make_model(max_memory=40_000, **kw)     # a few chunks' weights kept
    none = make_model(max_memory=2_000, **kw)      # none: 2 kB holds no chunk's weights
    for m in (kept, some, none):
        m._chunk_rows = 40
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m.fit(*data[:4], terminal=data[4], sample_weight=data[5])
    assert kept.theta_.tobytes() == some.theta_.tobytes() == none.theta_.tobytes()
    assert [h["td_rms"] for h in kept.history_] == [h["td_rms"] for h in none.history_]


@pytest.mark.parametrize("spill", [False, True])
def test_the_successor_rows_are_found_once_per_chunk_where_its_weights_are_kept(data, tmp_path, spill, monkeypatch):
    """Which rows' successors are the next rows does not depend on the policy: a chunk whose weights
    are kept (in memory, or on the spill file) keeps it too, and every later pass reads it."""
    import lwlspi.chunked as ch

    found, real = [], ch.successor_rows
    monkeypatch.setattr(ch, "successor_rows", lambda y, y_next: found.append(y.shape[0]) or real(y, y_next))
    budget = 40_000 if spill else "1GB"  # a few chunks in memory and the rest spilled, or all in memory
    m = make_model(max_memory=budget, max_iter=5, spill_dir=tmp_path if spill else None)
    m._chunk_rows = 40
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m.fit(*data[:4], terminal=data[4], sample_weight=data[5])
    N = data[0].shape[0]
    assert m.n_iter_ == 5 and found == [min(40, N - a) for a in range(0, N, 40)]  # once per chunk


@pytest.mark.parametrize("n_jobs", [1, 2])
@pytest.mark.parametrize("kw", [dict(evaluation="blended", max_iter=4), dict(select_iterate="train", max_iter=3)])
def test_weights_spilled_to_a_file_change_nothing_and_the_file_goes(data, tmp_path, n_jobs, kw, monkeypatch):
    """spill_dir: the weights the memory cache does not hold are written once and read back at
    every pass; the bytes equal those of recomputing them, the weights are computed once per
    chunk, and the file is gone after the fit (an unnamed temporary file)."""
    import lwlspi.chunked as ch
    import lwlspi.weights as w

    calls, scoring = [], []
    real, real_scores = w.in_blocks, ch.ChunkKernel.bellman_squares

    def counted(f, y, *a):  # the rows whose weights a pass computes (not the selection's own)
        if not scoring:
            calls.append(y.shape[0])
        return real(f, y, *a)

    def scores(*a):
        scoring.append(1)
        try:
            return real_scores(*a)
        finally:
            scoring.pop()

    monkeypatch.setattr(ch, "in_blocks", counted)
    monkeypatch.setattr(w, "in_blocks", counted)  # the successors that are not the next row's y
    monkeypatch.setattr(ch.ChunkKernel, "bellman_squares", scores)
    fits = {}
    for spill in (None, tmp_path):
        calls.clear()
        m = make_model(max_memory=40_000, n_jobs=n_jobs, spill_dir=spill, **kw)  # a few chunks in memory
        m._chunk_rows = 40
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            m.fit(*data[:4], terminal=data[4], sample_weight=data[5])
        fits[spill is None] = m, sum(calls)
    (spilled, computed_spilled), (recomputed, computed) = fits[False], fits[True]
    assert spilled.theta_.tobytes() == recomputed.theta_.tobytes()
    for a, b in zip(spilled.history_, recomputed.history_, strict=True):
        assert a["theta"].tobytes() == b["theta"].tobytes() and a["td_rms"] == b["td_rms"]
    assert spilled.selected_iteration_ == recomputed.selected_iteration_
    y, y_next = data[0], data[2]
    N = y.shape[0]
    shared = [a % 40 != 39 and a + 1 < N and np.array_equal(y_next[a], y[a + 1]) for a in range(N)]
    assert 0 < sum(shared) < N  # episodes: most successors are the next row's y, in its chunk
    assert computed_spilled == 2 * N - sum(shared) < computed  # hat w at y and at ybar, once per row
    assert list(tmp_path.iterdir()) == []


def test_a_spill_that_cannot_be_written_warns_once_and_recomputes(data, tmp_path, monkeypatch):
    import os

    import lwlspi.chunked as ch

    ref = make_model(max_memory=2_000, max_iter=3, spill_dir=None)
    ref._chunk_rows = 40
    m = make_model(max_memory=2_000, max_iter=3, spill_dir=str(tmp_path))
    m._chunk_rows = 40
    writes, real = [], os.pwritev

    def full(fd, buffers, offset):
        writes.append(offset)
        if len(writes) > 3:
            raise OSError(28, os.strerror(28))
        return real(fd, buffers, offset)

    monkeypatch.setattr(ch.os, "pwritev", full, raising=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ref.fit(*data[:4], terminal=data[4], sample_weight=data[5])
        m.fit(*data[:4], terminal=data[4], sample_weight=data[5])
    spill = [w for w in caught if "spill_dir" in str(w.message)]
    assert len(spill) == 1 and "No space left on device" in str(spill[0].message)
    assert "free disk space there or pass another spill_dir" in str(spill[0].message)
    assert len(writes) == 4  # no write tried after the failure
    assert m.theta_.tobytes() == ref.theta_.tobytes()


def test_spill_dir_must_be_an_existing_folder_and_is_not_saved(data, tmp_path):
    with pytest.raises(ValueError, match="spill_dir must be 'auto', None or an existing folder, got .*create it first"):
        make_model(spill_dir=str(tmp_path / "missing")).fit(*data[:4])
    with pytest.raises(ValueError, match=r"spill_dir '/proc': cannot create a file there \(.*\): pass a writable folder"):
        make_model(spill_dir="/proc").fit(*data[:4])  # a folder nothing can be written to, root or not
    m = make_model(max_iter=1, spill_dir=tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m.fit(*data[:4])
    m.save(tmp_path / "m.npz")
    assert LWLSPI.load(tmp_path / "m.npz").spill_dir == "auto"  # the default, not what this fit used


def _spills(monkeypatch):
    """Record the folder of every spill file a fit opens."""
    import lwlspi.chunked as ch

    folders, real = [], ch._Spill.__init__

    def init(self, folder, N, K):
        folders.append(folder)
        real(self, folder, N, K)

    monkeypatch.setattr(ch._Spill, "__init__", init)
    return folders


def test_spill_dir_auto_is_the_temp_folder_on_a_disk_with_room(data, tmp_path, monkeypatch):
    """The default, "auto": the weights the memory cache cannot hold go to the temp folder (the
    same bytes as recomputing them); not where that folder is in memory (tmpfs) or short of room,
    and not where the memory cache holds every chunk."""
    import shutil
    import tempfile

    import lwlspi.chunked as ch

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    folders = _spills(monkeypatch)

    def fit(**kw):
        m = make_model(max_iter=3, **kw)
        m._chunk_rows = 40
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return m.fit(*data[:4], terminal=data[4], sample_weight=data[5])

    ref = fit(max_memory=2_000, spill_dir=None)
    assert folders == []
    auto = fit(max_memory=2_000)  # no chunk's weights in memory: all of them on the file
    assert folders == [str(tmp_path)] and list(tmp_path.iterdir()) == []
    assert auto.theta_.tobytes() == ref.theta_.tobytes()
    fit(max_memory="1GB")  # every chunk's weights in memory: no file
    assert folders == [str(tmp_path)]

    K, N = ref.centres_.shape[0], data[0].shape[0]
    assert ch.auto_spill_folder(16 * K * N) == str(tmp_path)
    monkeypatch.setattr(ch, "file_system_type", lambda folder: "tmpfs")
    assert ch.auto_spill_folder(16 * K * N) is None
    fit(max_memory=2_000)
    assert folders == [str(tmp_path)]
    monkeypatch.setattr(ch, "file_system_type", lambda folder: "ext4")

    def refused(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    with monkeypatch.context() as m:  # the file cannot be created there: recomputed, no error
        m.setattr(ch.tempfile, "TemporaryFile", refused)
        assert fit(max_memory=2_000).theta_.tobytes() == ref.theta_.tobytes()
    assert folders == [str(tmp_path)] * 2
    free = shutil.disk_usage(tmp_path).free
    assert ch.auto_spill_folder(free // 2) == str(tmp_path)
    assert ch.auto_spill_folder(free // 2 + 2**20) is None  # more than half the free space


def test_file_system_type_reads_the_folders_mount():
    """/proc/self/mountinfo, matched by the device number: /proc is "proc" on every Linux."""
    import os

    from lwlspi.chunked import file_system_type

    if not os.path.exists("/proc/self/mountinfo"):
        pytest.skip("no /proc/self/mountinfo: not Linux")
    assert file_system_type("/proc") == "proc"
    assert file_system_type("/no/such/folder") is None


@pytest.mark.parametrize("weights", ["normalised_weights", "raw_activation"])
def test_weight_blocks_of_any_size_give_the_same_bytes(weights):
    """The threads compute the weights in larger blocks than one worker does (fewer numpy calls,
    less GIL time): every block size must give the same arrays."""
    import lwlspi.weights as w

    rng = np.random.default_rng(4)
    y, centres = rng.normal(size=(5000, 3)), rng.normal(size=(37, 3))
    inv = 1.0 / np.array([0.2, 0.5, 0.1])
    f = getattr(w, weights)
    whole = f(y, centres, inv)
    for elements in (1 << 10, 1 << 16, 1 << 18, 1 << 30):
        np.testing.assert_array_equal(w.in_blocks(f, y, centres, inv, elements), whole)


def test_threads_shorten_the_switch_interval_only_while_they_run(data, monkeypatch):
    """With n_jobs > 1 the chunks run under a 0.2 ms switch interval (a thread back from numpy
    waits less for the GIL); the interpreter's own value is back after the fit, also after an
    error, and one worker never changes it."""
    import sys

    import lwlspi.chunked as ch

    seen = []
    kernel_improve = ch.ChunkKernel.improve

    def spy(self, *a, **k):
        seen.append(sys.getswitchinterval())
        return kernel_improve(self, *a, **k)

    monkeypatch.setattr(ch.ChunkKernel, "improve", spy)
    before = sys.getswitchinterval()
    fit(data, rows=64, max_memory="1GB", n_jobs=2, max_iter=3)
    assert seen and max(seen) <= ch._THREAD_SWITCH_S and sys.getswitchinterval() == before
    seen.clear()
    fit(data, rows=64, max_memory="1GB", n_jobs=1, max_iter=3)
    assert seen and set(seen) == {before}
    monkeypatch.setattr(ch.ChunkKernel, "improve", lambda *a, **k: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        fit(data, rows=64, max_memory="1GB", n_jobs=2, max_iter=3)
    assert sys.getswitchinterval() == before


@pytest.mark.parametrize("fails", [None, "setup", "improve"])
def test_the_passes_of_a_fit_share_one_pool_of_threads_stopped_with_blas_restored_after(data, monkeypatch, fails):
    """n_jobs = 2: every pass of a fit runs on the same two threads, with BLAS at one thread; after
    the fit, or a fit that raised in its first pass or a later one, the threads are gone and BLAS
    has its threads back."""
    import threading

    from threadpoolctl import threadpool_info, threadpool_limits

    import lwlspi.chunked as ch

    names, blas = set(), []

    def spied(name):
        real = getattr(ch.ChunkKernel, name)

        def spy(self, *a, **k):
            names.add(threading.current_thread().name)
            blas.append({lib["num_threads"] for lib in threadpool_info()})
            if name == fails:
                raise ZeroDivisionError
            return real(self, *a, **k)
        return spy

    for name in ("setup", "improve"):
        monkeypatch.setattr(ch.ChunkKernel, name, spied(name))
    threads = set(threading.enumerate())
    with threadpool_limits(limits=2):
        want = [lib["num_threads"] for lib in threadpool_info()]
        if fails:
            with pytest.raises(ZeroDivisionError):
                fit(data, rows=64, max_memory="1GB", n_jobs=2, max_iter=4)
        else:
            fit(data, rows=64, max_memory="1GB", n_jobs=2, max_iter=4)
        assert [lib["num_threads"] for lib in threadpool_info()] == want
    assert len(names) == 2 and threading.current_thread().name not in names
    assert blas and all(seen == {1} for seen in blas)
    assert set(threading.enumerate()) <= threads  # joined at the end of the fit


def test_unit_sample_weights_use_the_weights_as_they_are():
    # without sample weights (s = 1 everywhere) the data weights are hat w itself, not a product
    # written for every chunk at every pass: the same bytes, as x * 1.0 is x
    from lwlspi.chunked import _times_s

    rng = np.random.default_rng(2)
    w = rng.random((300, 7)) * np.logspace(-300, 0, 300)[:, None]
    w[::5] = 0.0
    for s in (np.ones(300), rng.random(300), np.r_[np.ones(299), 0.0]):
        got = _times_s(w, s)
        assert got.shape == (7, 300)
        assert got.tobytes(order="A") == (w * s[:, None]).T.tobytes(order="A")
        assert np.shares_memory(got, w) == bool(np.all(s == 1.0))


_ARENAS = """
import ctypes, sys, tempfile, warnings
import numpy as np
from lwlspi import LWLSPI

rng = np.random.default_rng(0)
y = rng.uniform(-3, 3, (20000, 2)); u = rng.uniform(-1, 1, (20000, 1))
yn = y + 0.05 * rng.standard_normal(y.shape); j = (y ** 2).sum(axis=1)
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    LWLSPI(sigma2=1.0, w_min=0.3, max_iter=3, max_memory="300kB", n_jobs=2).fit(y, u, yn, j)
libc = ctypes.CDLL(None)
libc.fopen.restype = ctypes.c_void_p
with tempfile.NamedTemporaryFile(suffix=".xml") as f:
    fp = libc.fopen(f.name.encode(), b"w")
    libc.malloc_info(0, ctypes.c_void_p(fp))
    libc.fclose(ctypes.c_void_p(fp))
    print(open(f.name).read().count("<heap nr="))
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's malloc arenas")
def test_threads_share_one_malloc_arena_unless_the_user_chose(tmp_path):
    """The chunks' threads allocate from glibc's main arena (their own arenas gave back and faulted
    in their pages at every chunk); a limit the user set in the environment is kept."""
    def heaps(**env):
        run_env = {k: v for k, v in os.environ.items() if k not in ("MALLOC_ARENA_MAX", "GLIBC_TUNABLES")}
        out = subprocess.run([sys.executable, "-c", _ARENAS], env=dict(run_env, **env), check=True,
                             capture_output=True, text=True, cwd=tmp_path)
        return int(out.stdout.split()[-1])

    assert heaps() == 1
    assert heaps(MALLOC_ARENA_MAX="8") > 1  # the user's setting: each thread its own arena
