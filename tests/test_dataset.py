"""The Parquet dataset format: lossless, deterministic, and strict about bad files."""

from __future__ import annotations

import json
import os
import warnings

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.data.dataset import (
    METADATA_KEY,
    DatasetError,
    DatasetWarning,
    dataset_from_arrays,
    frame_to_transitions,
    load,
    read_dataset,
    transitions_to_frame,
    write_dataset,
)
from sims.transitions import Transitions

DT = 0.025


def _oscillator_transitions(seed: int = 0, n_episodes: int = 3, n_steps: int = 40) -> Transitions:
    """Babbling on a tiny damped oscillator, x = (q, qdot), y = (cos q, sin q, qdot)."""
    rng = np.random.default_rng(seed)
    rows = []
    for e in range(n_episodes):
        x = np.array([rng.uniform(-np.pi, np.pi), 0.0])
        for t in range(n_steps):
            u = rng.uniform(-2.0, 2.0, size=1)
            x_next = x + DT * np.array([x[1], -np.sin(x[0]) - 0.1 * x[1] + u[0]])
            rows.append((e, t, t * DT, x, u, float(x[0] ** 2 + 1e-3 * u[0] ** 2), x_next,
                         False, t == n_steps - 1))
            x = x_next
    obs = lambda x: np.array([np.cos(x[0]), np.sin(x[0]), x[1]])  # noqa: E731
    return Transitions(
        episode=np.array([r[0] for r in rows], np.int64),
        step=np.array([r[1] for r in rows], np.int64),
        time=np.array([r[2] for r in rows]),
        state=np.array([r[3] for r in rows]),
        observation=np.array([obs(r[3]) for r in rows]),
        action=np.array([r[4] for r in rows]),
        cost=np.array([r[5] for r in rows]),
        next_state=np.array([r[6] for r in rows]),
        next_observation=np.array([obs(r[6]) for r in rows]),
        terminated=np.array([r[7] for r in rows]),
        truncated=np.array([r[8] for r in rows]),
    )


META = {
    "system": {"name": "oscillator", "params": {"damping": 0.1}},
    "sample_period": DT,
    "control_period": DT,
    "action_bounds": {"low": [-2.0], "high": [2.0]},
    "units": {
        "observation": [{"name": "cos q", "unit": "1"}, {"name": "sin q", "unit": "1"},
                        {"name": "qdot", "unit": "rad/s"}],
        "action": [{"name": "tau", "unit": "N m"}],
        "cost": {"name": "j", "unit": "1"},
    },
    "seed": 7,
}


@pytest.fixture
def transitions() -> Transitions:
    return _oscillator_transitions()


@pytest.fixture
def good_file(tmp_path, transitions):
    return write_dataset(tmp_path / "good.parquet", transitions, META)


def test_round_trip_is_bit_identical(good_file, transitions):
    back = read_dataset(good_file).transitions()
    for name in Transitions.__dataclass_fields__:
        a, b = getattr(transitions, name), getattr(back, name)
        assert a.dtype.kind == b.dtype.kind, name
        assert a.shape == b.shape, name
        assert a.tobytes() == np.asarray(b, dtype=a.dtype).tobytes(), name


def test_metadata_round_trip_and_versions(good_file, transitions):
    ds = read_dataset(good_file)
    m = ds.metadata
    assert (m["format"], m["version"]) == ("lwlspi-transitions", 1)
    assert m["system"] == META["system"] and m["seed"] == 7
    assert {k: m["units"][k] for k in META["units"]} == META["units"]
    assert m["units"]["state"] == [{"name": "x0", "unit": ""}, {"name": "x1", "unit": ""}]  # default
    assert m["sample_period"] == DT and m["control_period"] == DT
    assert set(m["versions"]) == {"numpy", "polars", "pyarrow", "lwlspi"}
    assert (ds.n_obs, ds.n_act, ds.n_state, len(ds)) == (3, 1, 2, len(transitions))
    low, high = ds.action_bounds
    np.testing.assert_array_equal(low, [-2.0])
    np.testing.assert_array_equal(high, [2.0])


def test_diagnostic_columns_are_marked(good_file):
    schema = pq.read_schema(good_file)
    for name in ("state", "next_state"):
        assert schema.field(name).metadata[b"lwlspi.role"] == b"diagnostic"
    assert schema.field("observation").metadata[b"lwlspi.role"] == b"learner"
    assert json.loads(schema.metadata[METADATA_KEY])["diagnostic_columns"] == ["state", "next_state"]


def test_arrays_are_what_fit_takes(tmp_path, transitions):
    terminated = transitions.terminated.copy()
    terminated[10] = True
    path = write_dataset(tmp_path / "t.parquet", transitions.replace(terminated=terminated), META)
    y, u, y_next, j, terminal = read_dataset(path).arrays()
    assert y.shape == y_next.shape == (len(transitions), 3) and u.shape == (len(transitions), 1)
    assert j.shape == terminal.shape == (len(transitions),) and terminal.dtype == bool
    np.testing.assert_array_equal(terminal, terminated)  # truncated rows are not terminal
    assert transitions.truncated.any() and not terminal[transitions.truncated].any()
    np.testing.assert_array_equal(y, transitions.observation)


def test_polars_reads_it_in_three_lines(good_file):
    df = pl.read_parquet(good_file)
    assert df.columns[:9] == ["episode", "step", "time", "observation", "action", "cost",
                              "next_observation", "terminated", "truncated"]
    assert df.schema["observation"] == pl.Array(pl.Float64, 3)
    assert load(good_file).equals(df)


def test_same_input_gives_identical_bytes(tmp_path):
    a = write_dataset(tmp_path / "a.parquet", _oscillator_transitions(seed=3), META)
    b = write_dataset(tmp_path / "sub" / "b.parquet", _oscillator_transitions(seed=3), META)
    c = write_dataset(tmp_path / "c.parquet", _oscillator_transitions(seed=4), META)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


def test_write_is_atomic_and_rewrites_whole(tmp_path, transitions):
    path = tmp_path / "d.parquet"
    write_dataset(path, transitions, META)
    small = _oscillator_transitions(n_episodes=1, n_steps=5)
    write_dataset(path, small, META)
    assert len(read_dataset(path)) == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.parquet"]  # no temp file left
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's private 0600


def test_failed_write_leaves_no_temp_file(tmp_path, transitions):
    with pytest.raises(TypeError):
        write_dataset(tmp_path / "e.parquet", transitions, {**META, "bad": object()})
    assert list(tmp_path.iterdir()) == []


def test_write_validates_metadata(tmp_path, transitions):
    with pytest.raises(DatasetError, match="action_bounds"):
        write_dataset(tmp_path / "x.parquet", transitions, {"sample_period": DT})
    with pytest.raises(DatasetError, match="sample_period"):
        write_dataset(tmp_path / "x.parquet", transitions, {"action_bounds": META["action_bounds"]})
    with pytest.raises(DatasetError, match="action_bounds.low"):
        write_dataset(tmp_path / "x.parquet", transitions,
                      {**META, "action_bounds": {"low": [0, 0], "high": [1, 1]}})
    bad = transitions.observation.copy()
    bad[4, 1] = np.nan
    with pytest.raises(DatasetError, match="observation.*row 4"):
        write_dataset(tmp_path / "x.parquet", transitions.replace(observation=bad), META)


def test_write_takes_the_bounds_pair_that_the_reader_returns(tmp_path, good_file, transitions):
    """action_bounds=ds.action_bounds (a (low, high) pair, as documented) and (-2.0, 2.0) were an
    AttributeError; the pair is stored as {"low", "high"}: the same bytes as the mapping."""
    ds = read_dataset(good_file)
    for i, bounds in enumerate((ds.action_bounds, (-2.0, 2.0), [[-2], [2.0]])):
        again = write_dataset(tmp_path / f"pair{i}.parquet", transitions, {**META, "action_bounds": bounds})
        assert again.read_bytes() == good_file.read_bytes()


@pytest.mark.parametrize(("edit", "needles"), [
    ({"action_bounds": {"low": [float("nan")], "high": [2.0]}}, ("'action_bounds.low'", "finite", "nan")),
    ({"action_bounds": {"low": [-2.0], "high": [float("inf")]}}, ("'action_bounds.high'", "finite", "inf")),
    ({"action_bounds": {"low": ["a"], "high": [2.0]}}, ("'action_bounds.low'", "finite", "['a']")),
    ({"action_bounds": {"low": [True], "high": [2.0]}}, ("'action_bounds.low'", "finite")),
    ({"action_bounds": {"low": [[-2.0]], "high": [[2.0]]}}, ("'action_bounds.low'", "finite")),
    ({"action_bounds": {"low": [-2.0]}}, ("'action_bounds'", "{'low': [-2.0]}")),
    ({"action_bounds": "-2..2"}, ("'action_bounds'", "'-2..2'")),
    ({"action_bounds": (-2.0, 0.0, 2.0)}, ("'action_bounds'", "pair (low, high)")),
    ({"action_bounds": {"low": [3.0], "high": [2.0]}}, ("action_bounds.low[0] = 3.0 is above high[0]",)),
    ({"units": "SI"}, ("'units'", "'SI'")),
    ({"units": {"action": "N m"}}, ("'units.action'", "'N m'")),
    ({"sample_period": "fast"}, ("'sample_period'", "positive", "'fast'")),
    ({"sample_period": -0.025}, ("'sample_period'", "-0.025")),
    ({"control_period": 0}, ("'control_period'", "positive")),
], ids=["nan", "inf", "text", "bool", "nested", "no high", "a string", "a triple", "low above high",
        "units text", "units.action text", "period text", "period negative", "control zero"])
def test_write_refuses_malformed_metadata_naming_the_key_and_fix(tmp_path, transitions, edit, needles):
    """These were AttributeError, TypeError or bare ValueError (bounds), or written and then
    refused by every reader (periods): now one DatasetError naming the key, and nothing written."""
    with pytest.raises(DatasetError) as info:
        write_dataset(tmp_path / "x.parquet", transitions, {**META, **edit})
    message = str(info.value)
    assert message.startswith("write_dataset: ") and "fix:" in message and "\n" not in message, message
    for needle in needles:
        assert needle in message, message
    assert list(tmp_path.iterdir()) == []


def test_write_refuses_metadata_that_is_not_a_mapping(tmp_path, transitions):
    with pytest.raises(DatasetError, match="metadata must be a mapping of keys, found a list.*fix: pass a dict"):
        write_dataset(tmp_path / "x.parquet", transitions, [("sample_period", DT)])
    assert list(tmp_path.iterdir()) == []


def test_write_keeps_constant_commands_and_empty_files(tmp_path, transitions):
    """low == high (a command that stays put) and 0 rows (an empty shard) are written and read."""
    path = write_dataset(tmp_path / "flat.parquet", transitions,
                         {**META, "action_bounds": {"low": [0.0], "high": [0.0]}})
    assert read_dataset(path).action_bounds[0].tolist() == [0.0]
    empty = transitions.replace(**{f: getattr(transitions, f)[:0] for f in Transitions.__dataclass_fields__})
    assert len(read_dataset(write_dataset(tmp_path / "empty.parquet", empty, META))) == 0


def test_dataset_from_arrays_defaults(tmp_path):
    rng = np.random.default_rng(1)
    y = rng.normal(size=(11, 2))
    episode = np.array([0] * 6 + [1] * 5)
    t = dataset_from_arrays(y, rng.normal(size=(11, 1)), y, rng.normal(size=11),
                            episode=episode, dt=0.5)
    np.testing.assert_array_equal(t.step, [0, 1, 2, 3, 4, 5, 0, 1, 2, 3, 4])
    np.testing.assert_array_equal(t.time, t.step * 0.5)
    np.testing.assert_array_equal(np.flatnonzero(t.truncated), [5, 10])
    assert not t.terminated.any() and t.state.shape == (11, 0)
    path = write_dataset(tmp_path / "u.parquet", t, {"sample_period": 0.5,
                                                     "action_bounds": {"low": [-1], "high": [1]}})
    ds = read_dataset(path)
    assert "state" not in ds.frame.columns and ds.transitions().state.shape == (11, 0)
    with pytest.raises(DatasetError, match="y_next"):
        dataset_from_arrays(y, y[:, :1], y[:, :1], y[:, 0])


def test_frame_conversion_is_lossless(transitions):
    back = frame_to_transitions(transitions_to_frame(transitions))
    for name in Transitions.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(back, name), getattr(transitions, name))


# ---------------------------------------------------------------------------------------------
# Bad files: each error names the file, the column and the fix
# ---------------------------------------------------------------------------------------------


def _rewrite(src, dst, edit_table=None, edit_meta=None):
    table = pq.read_table(src)
    meta = json.loads(table.schema.metadata[METADATA_KEY])
    if edit_table is not None:
        table = edit_table(table)
    if edit_meta is not None:
        edit_meta(meta)
    table = table.replace_schema_metadata({METADATA_KEY: json.dumps(meta).encode()})
    pq.write_table(table, dst)
    return dst


def _replace_column(table, name, array):
    i = table.column_names.index(name)
    return table.set_column(i, pa.field(name, array.type), array)


def _expect(path, *needles):
    with pytest.raises(DatasetError) as info:
        read_dataset(path)
    message = str(info.value)
    assert str(path) in message
    assert "fix:" in message
    for needle in needles:
        assert needle in message, message
    return message


def test_missing_column(tmp_path, good_file):
    bad = _rewrite(good_file, tmp_path / "missing.parquet",
                   edit_table=lambda t: t.drop_columns(["cost"]))
    _expect(bad, "'cost'", "missing")


def test_missing_diagnostics_are_allowed(tmp_path, good_file):
    ok = _rewrite(good_file, tmp_path / "nodiag.parquet",
                  edit_table=lambda t: t.drop_columns(["state", "next_state"]))
    assert read_dataset(ok).transitions().state.shape[1] == 0


@pytest.mark.parametrize(("kept", "missing"), [("state", "next_state"), ("next_state", "state")])
def test_a_state_column_needs_its_partner(tmp_path, good_file, transitions, kept, missing):
    """A plain file with `state` but no `next_state` was read, then transitions() (the fit, the
    MCAP export, to-minari) crashed with a KeyError; `next_state` alone was refused as "rows
    have 2 entries, expected 0". Both name the missing column and the fix, with or without metadata."""
    bad = _rewrite(good_file, tmp_path / "half.parquet", edit_table=lambda t: t.drop_columns([missing]))
    _expect(bad, f"column {missing!r}", f"{kept!r} is present but {missing!r} is missing",
            f"add the column {missing!r}", f"drop the column {kept!r}")
    frame = pl.read_parquet(_plain(tmp_path, transitions))
    plain = tmp_path / "half_plain.parquet"
    frame.with_columns(pl.Series(kept, getattr(transitions, kept).tolist())).write_parquet(plain)
    message = _expect(plain, f"column {missing!r}", f"{kept!r} is present but {missing!r} is missing")
    assert "expected 0" not in message


def test_uint64_ids_beyond_int64_are_refused_not_wrapped(tmp_path, transitions):
    """uint64 episode ids >= 2**63 were cast to negative int64 ids; below 2**63 they are ids."""
    frame = pl.read_parquet(_plain(tmp_path, transitions))
    big = tmp_path / "big_ids.parquet"
    ids = transitions.episode.astype(np.uint64) + np.uint64(2**63 + 1)
    frame.with_columns(pl.Series("episode", ids, dtype=pl.UInt64)).write_parquet(big)
    _expect(big, "column 'episode'", f"holds {2**63 + 3}, beyond int64", "renumber the episodes")
    steps = tmp_path / "big_steps.parquet"
    frame.with_columns(pl.Series("step", transitions.step.astype(np.uint64) + np.uint64(2**63),
                                 dtype=pl.UInt64)).write_parquet(steps)
    _expect(steps, "column 'step'", "beyond int64")
    small = tmp_path / "small_ids.parquet"
    frame.with_columns(pl.Series("episode", transitions.episode.astype(np.uint64) + np.uint64(2**62),
                                 dtype=pl.UInt64)).write_parquet(small)
    with pytest.warns(DatasetWarning):
        episode = read_dataset(small).transitions().episode
    np.testing.assert_array_equal(episode, transitions.episode + 2**62)


def test_wrong_list_dimension(tmp_path, good_file):
    def shrink(t):
        y = np.asarray(read_dataset(good_file).arrays()[0])[:, :2]
        arr = pa.FixedSizeListArray.from_arrays(pa.array(y.reshape(-1)), 2)
        return _replace_column(t, "observation", arr)

    bad = _rewrite(good_file, tmp_path / "dims.parquet", edit_table=shrink)
    _expect(bad, "'observation'", "expected 3")


def test_ragged_lists(tmp_path, good_file):
    def ragged(t):
        rows = [list(r) for r in read_dataset(good_file).arrays()[2]]
        rows[7] = rows[7][:2]
        return _replace_column(t, "next_observation", pa.array(rows, type=pa.list_(pa.float64())))

    bad = _rewrite(good_file, tmp_path / "ragged.parquet", edit_table=ragged)
    _expect(bad, "'next_observation'", "row 7")


def test_plain_lists_of_the_right_size_are_accepted(tmp_path, good_file):
    def as_lists(t):
        rows = [list(r) for r in read_dataset(good_file).arrays()[0]]
        return _replace_column(t, "observation", pa.array(rows, type=pa.list_(pa.float64())))

    ok = _rewrite(good_file, tmp_path / "lists.parquet", edit_table=as_lists)
    np.testing.assert_array_equal(read_dataset(ok).arrays()[0], read_dataset(good_file).arrays()[0])


@pytest.mark.parametrize("column", ["cost", "observation", "action"])
def test_nan_or_inf(tmp_path, good_file, column):
    def poison(t):
        values = _column(good_file, column).copy()
        values.reshape(len(values), -1)[5, 0] = np.inf if column == "action" else np.nan
        if values.ndim == 1:
            return _replace_column(t, column, pa.array(values))
        arr = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])
        return _replace_column(t, column, arr)

    bad = _rewrite(good_file, tmp_path / f"nan_{column}.parquet", edit_table=poison)
    _expect(bad, f"'{column}'", "NaN or inf", "row 5")


def _column(path, name):
    ds = read_dataset(path)
    y, u, y_next, j, _ = ds.arrays()
    return {"cost": j, "observation": y, "action": u}[name]


def test_unknown_version(tmp_path, good_file):
    bad = _rewrite(good_file, tmp_path / "v99.parquet", edit_meta=lambda m: m.update(version=99))
    _expect(bad, "version 99")


def test_wrong_type(tmp_path, good_file):
    def as_float(t):
        return _replace_column(t, "terminated", pa.array(np.zeros(t.num_rows)))

    bad = _rewrite(good_file, tmp_path / "type.parquet", edit_table=as_float)
    _expect(bad, "'terminated'", "bool")


def test_interleaved_episodes(tmp_path, good_file):
    def shuffle(t):
        return t.take(np.r_[0:5, 60:65, 5:60, 65:t.num_rows])

    bad = _rewrite(good_file, tmp_path / "interleaved.parquet", edit_table=shuffle)
    _expect(bad, "'episode'", "contiguous")


def test_truncated_file(tmp_path, good_file):
    data = good_file.read_bytes()
    bad = tmp_path / "truncated.parquet"
    bad.write_bytes(data[: len(data) // 2])
    _expect(bad, "truncated or corrupt")


def test_not_a_parquet_file(tmp_path):
    """A CSV or .npz renamed to .parquet was called "truncated or corrupt"; it is no Parquet file."""
    bad = tmp_path / "notes.parquet"
    bad.write_text("episode,step\n0,0\n")
    message = _expect(bad, "not a Parquet file", "b'epis'", "dataset_from_arrays")
    assert "truncated" not in message
    npz = tmp_path / "arrays.parquet"
    with open(npz, "wb") as stream:
        np.savez(stream, y=np.zeros(3))
    assert "truncated" not in _expect(npz, "not a Parquet file", "b'PK")
    empty = tmp_path / "empty.parquet"
    empty.write_bytes(b"")
    _expect(empty, "not a Parquet file", "empty")


def test_a_folder_is_not_a_dataset_file(tmp_path, good_file, capsys):
    """A folder of shards was "no such dataset file"; it is a folder, and the line says what to pass."""
    from pipeline.data import dataset

    message = _expect(tmp_path, "a folder, not a dataset file", "pass one of its .parquet files",
                      f"data.path={tmp_path}")
    assert "no such" not in message
    assert dataset.main(["check", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {tmp_path}: a folder") and err.count("\n") == 1, err


def test_foreign_parquet_file(tmp_path):
    bad = tmp_path / "foreign.parquet"
    pl.DataFrame({"a": [1, 2]}).write_parquet(bad)
    _expect(bad, "lwlspi.dataset")


def test_missing_file(tmp_path):
    with pytest.raises(DatasetError, match="no such dataset file"):
        read_dataset(tmp_path / "nope.parquet")


# ---------------------------------------------------------------------------------------------
# Plain Parquet without our metadata; invalid metadata; names and units of the systems
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("steps", "found"), [
    (lambda s: s[::-1].copy(), "step 38 follows step 39 within episode 0"),   # reversed
    (lambda s: np.where(s == 7, 6, s), "step 6 follows step 6 within episode 0"),  # a repeat
])
def test_steps_must_increase_within_an_episode(tmp_path, good_file, steps, found):
    def edit(t):
        step = t.column("step").to_numpy().copy()
        first = t.column("episode").to_numpy() == 0
        step[first] = steps(step[first])
        return _replace_column(t, "step", pa.array(step))

    bad = _rewrite(good_file, tmp_path / "steps.parquet", edit_table=edit)
    _expect(bad, "'step'", found, "sort the rows by (episode, step)")


def test_write_refuses_steps_that_go_back(tmp_path, transitions):
    step = transitions.step.copy()
    step[3] = step[2]
    with pytest.raises(DatasetError, match="row 3: step 2 follows step 2 within episode 0"):
        write_dataset(tmp_path / "back.parquet", transitions.replace(step=step), {"sample_period": DT})
    assert not list(tmp_path.iterdir())


def test_write_refuses_interleaved_episodes_as_the_reader_does(tmp_path, transitions):
    # rows of episode 0, then 1, then 0 again: the reader refuses such a file, so no writer makes one
    order = np.r_[0:5, 40:45, 5:40, 45:len(transitions)]
    shuffled = Transitions(**{f: getattr(transitions, f)[order] for f in transitions.__dataclass_fields__})
    message = "an episode is split over several blocks of rows.*row 10 starts episode 0 again.*sort the rows"
    with pytest.raises(DatasetError, match=message):
        write_dataset(tmp_path / "split.parquet", shuffled, META)
    assert not list(tmp_path.iterdir())
    y = np.arange(4.0)
    with pytest.raises(DatasetError, match="dataset_from_arrays: an episode is split.*row 2 starts episode 0"):
        dataset_from_arrays(y, np.ones(4), y + 1, np.zeros(4), episode=[0, 1, 0, 1], dt=0.1)
    sorted_rows = dataset_from_arrays(y, np.ones(4), y + 1, np.zeros(4), episode=[0, 0, 1, 1], dt=0.1)
    assert sorted_rows.step.tolist() == [0, 1, 0, 1]


def test_steps_may_start_late_or_skip(tmp_path, good_file):
    """A cropped or subsampled log: increasing steps, not from 0 or with gaps, are accepted."""
    def edit(t):
        return _replace_column(t, "step", pa.array(5 + 2 * t.column("step").to_numpy()))

    ds = read_dataset(_rewrite(good_file, tmp_path / "gaps.parquet", edit_table=edit))
    assert ds.transitions().step[0] == 5


def test_an_empty_plain_file_says_it_has_no_rows(tmp_path, transitions):
    path = _plain(tmp_path, transitions)
    pl.read_parquet(path).head(0).write_parquet(path)
    _expect(path, "holds no rows")


def _plain(tmp_path, transitions, name="plain.parquet", drop=()):
    y, u, y_next = transitions.observation, transitions.action, transitions.next_observation
    frame = pl.DataFrame({
        "episode": transitions.episode, "step": transitions.step, "time": transitions.time,
        "observation": y.tolist(), "action": u.tolist(), "cost": transitions.cost,
        "next_observation": y_next.tolist(), "terminated": transitions.terminated,
        "truncated": transitions.truncated,
    }).drop(list(drop))
    path = tmp_path / name
    frame.write_parquet(path)
    return path


def test_plain_parquet_is_read_with_one_warning(tmp_path, transitions):
    from pipeline.data.dataset import DatasetWarning

    path = _plain(tmp_path, transitions)
    with pytest.warns(DatasetWarning) as caught:
        ds = read_dataset(path)
    assert len(caught) == 1
    text = str(caught[0].message)
    assert "\n" not in text and str(path) in text
    assert f"sample_period = {DT:g} s" in text and "3 episodes" in text and "min" in text
    u = transitions.action
    assert ds.metadata["sample_period"] == pytest.approx(DT, rel=1e-12)
    np.testing.assert_array_equal(ds.action_bounds[0], u.min(axis=0))
    np.testing.assert_array_equal(ds.action_bounds[1], u.max(axis=0))
    for a, b in zip(ds.arrays(), (transitions.observation, u, transitions.next_observation,
                                  transitions.cost, transitions.terminated), strict=True):
        np.testing.assert_array_equal(a, b)
    # a dataset written from it carries the assumptions as real metadata
    again = read_dataset(write_dataset(tmp_path / "again.parquet", ds.transitions(), ds.metadata))
    assert again.metadata["source"]["plain_parquet"] == "plain.parquet"


def test_the_frame_of_a_plain_file_has_the_documented_types(tmp_path, transitions):
    """load() of a plain file kept List(Float64) columns (to_numpy() an object array of rows)
    and an Int32 episode or Int64 time as they were; docs/datasets.md: pl.Array, (N, R)."""
    path = _plain(tmp_path, transitions)
    frame = pl.read_parquet(path).with_columns(pl.col("episode").cast(pl.Int32),
                                               pl.col("time").cast(pl.Int64))
    frame.write_parquet(path)
    with pytest.warns(DatasetWarning):
        df = load(path)
    R, Q = transitions.observation.shape[1], transitions.action.shape[1]
    assert df.schema["observation"] == pl.Array(pl.Float64, R) == df.schema["next_observation"]
    assert df.schema["action"] == pl.Array(pl.Float64, Q)
    assert (df.schema["episode"], df.schema["step"], df.schema["time"]) == (pl.Int64, pl.Int64, pl.Float64)
    np.testing.assert_array_equal(df["observation"].to_numpy(), transitions.observation)
    np.testing.assert_array_equal(df["episode"].to_numpy(), transitions.episode)
    np.testing.assert_array_equal(df["time"].to_numpy(), frame["time"].to_numpy().astype(np.float64))
    good = read_dataset(write_dataset(tmp_path / "good.parquet", transitions, META))
    assert good._table.schema == pq.read_schema(tmp_path / "good.parquet")  # ours: as written


def test_plain_parquet_with_only_the_learner_columns(tmp_path, transitions):
    from pipeline.data.dataset import DatasetWarning

    path = _plain(tmp_path, transitions, drop=("episode", "step", "time", "terminated", "truncated"))
    with pytest.warns(DatasetWarning, match=r"one episode.*sample_period = 1 s \(no 'time' column\)"):
        ds = read_dataset(path)
    tr = ds.transitions()
    assert (tr.episode == 0).all() and tr.step.tolist() == list(range(len(ds)))
    assert tr.truncated.tolist() == [False] * (len(ds) - 1) + [True] and not tr.terminated.any()
    np.testing.assert_array_equal(tr.time, np.arange(len(ds), dtype=float))


def test_plain_parquet_is_still_validated(tmp_path, transitions):
    bad = _plain(tmp_path, transitions, drop=("cost",))
    _expect(bad, "'cost'", "no 'lwlspi.dataset' metadata")
    rows = transitions.observation.tolist()
    rows[4] = rows[4][:2]
    frame = pl.read_parquet(_plain(tmp_path, transitions, name="p2.parquet"))
    bad = tmp_path / "ragged_plain.parquet"
    frame.with_columns(pl.Series("observation", rows)).write_parquet(bad)
    with warnings.catch_warnings():  # a refused file gets its error alone, no "assumed ..." warning
        warnings.simplefilter("error")
        _expect(bad, "'observation'", "row 4")


def test_the_command_line_prints_a_warning_of_ours_as_one_line(tmp_path, transitions):
    import subprocess
    import sys

    path = _plain(tmp_path, transitions)
    done = subprocess.run([sys.executable, "-m", "pipeline.data.dataset", "check", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"DatasetWarning: {path}: a plain Parquet file"), lines


@pytest.mark.parametrize("edit, needles", [
    ("json list", ()),
    (lambda m: m.update(n_obs="three"), ("'n_obs'", "integer", "'three'")),
    (lambda m: m.update(sample_period="fast"), ("'sample_period'", "positive", "'fast'")),
    (lambda m: m.update(sample_period=0), ("'sample_period'", "positive", "found 0")),
    (lambda m: m.update(sample_period=-0.025), ("'sample_period'", "-0.025")),
    (lambda m: m.update(action_bounds=[-2, 2]), ("'action_bounds'",)),
    (lambda m: m.update(action_bounds={"low": ["a"], "high": [2]}), ("action_bounds.low", "finite")),
    (lambda m: m.update(action_bounds={"low": [3.0], "high": [2.0]}), ("above high[0]",)),
])
def test_invalid_metadata(tmp_path, good_file, edit, needles):
    if edit == "json list":  # the metadata document is a JSON list instead of an object
        table = pq.read_table(good_file)
        bad = tmp_path / "list.parquet"
        pq.write_table(table.replace_schema_metadata({METADATA_KEY: b"[1, 2, 3]"}), bad)
        _expect(bad, "JSON list", "expected an object")
        return
    bad = _rewrite(good_file, tmp_path / "meta.parquet", edit_meta=edit)
    _expect(bad, *needles)


def test_nan_in_metadata_json(tmp_path, good_file):
    table = pq.read_table(good_file)
    meta = json.loads(table.schema.metadata[METADATA_KEY])
    meta["sample_period"] = float("nan")
    bad = tmp_path / "nan_meta.parquet"
    pq.write_table(table.replace_schema_metadata({METADATA_KEY: json.dumps(meta).encode()}), bad)
    _expect(bad, "'sample_period'", "nan")


@pytest.mark.parametrize("column", ["cost", "observation", "next_observation", "action", "time"])
def test_overflowing_values(tmp_path, good_file, column):
    def huge(t):
        col = t.column(column).combine_chunks()
        if pa.types.is_fixed_size_list(col.type):
            values = col.flatten().to_numpy().copy()
            values[9 * col.type.list_size + 1 if col.type.list_size > 1 else 9] = 1e300
            arr = pa.FixedSizeListArray.from_arrays(pa.array(values), col.type.list_size)
        else:
            values = col.to_numpy().copy()
            values[9] = -1e300
            arr = pa.array(values)
        return _replace_column(t, column, arr)

    bad = _rewrite(good_file, tmp_path / f"huge_{column}.parquet", edit_table=huge)
    _expect(bad, f"'{column}'", "row 9", "overflow")


def test_write_refuses_overflowing_values(tmp_path, transitions):
    cost = transitions.cost.copy()
    cost[3] = 1e300
    with pytest.raises(DatasetError, match=r"'cost'.*row 3.*overflow"):
        write_dataset(tmp_path / "x.parquet", transitions.replace(cost=cost), META)


@pytest.mark.parametrize("system, obs, act, state", [
    ({"name": "pendulum", "params": {}}, [("q", "rad"), ("qdot", "rad/s")], [("tau", "N m")],
     [("q", "rad"), ("qdot", "rad/s")]),
    ({"name": "pendulum", "params": {"sensor": "cos_sin"}},
     [("cos q", "1"), ("sin q", "1"), ("qdot", "rad/s")], [("tau", "N m")], [("q", "rad"), ("qdot", "rad/s")]),
    ({"name": "door_push_obstacle", "params": {}},
     [("r_x", "m"), ("r_y", "m"), ("rdot_x", "m/s"), ("rdot_y", "m/s")], [("u_x", "N"), ("u_y", "N")],
     [("q", "rad"), ("qdot", "rad/s"), ("jammed", "1")]),
])
def test_generated_files_carry_names_and_units(tmp_path, system, obs, act, state):
    import sims

    env = sims.make_system(system["name"], **system["params"])
    tr = sims.babble(env, np.random.default_rng(0), 1, 5)
    meta = {"system": system, "sample_period": env.dt,
            "action_bounds": {"low": env.u_min.tolist(), "high": env.u_max.tolist()}}
    units = read_dataset(write_dataset(tmp_path / "d.parquet", tr, meta)).metadata["units"]
    pairs = {k: [(d["name"], d["unit"]) for d in units[k]] for k in ("observation", "action", "state")}
    assert pairs == {"observation": obs, "action": act, "state": state}
    assert len(obs) == env.n_obs and len(state) == env.n_state
    # the caller's units win; an unknown system keeps the neutral names
    mine = read_dataset(write_dataset(tmp_path / "e.parquet", tr, {**meta, "system": "robot"}))
    assert mine.metadata["units"]["observation"][0] == {"name": "y0", "unit": ""}


def test_dataset_from_arrays_refuses_ids_a_cast_would_change():
    """0.2 and 0.7 would both become episode 0, 2**63 + 1 would wrap around: refused, naming
    the fix; integral floats and any integer dtype are taken as they are."""
    rng = np.random.default_rng(2)
    y, u, j = rng.normal(size=(40, 2)), rng.normal(size=(40, 1)), rng.normal(size=40)
    for bad, needle in ((np.repeat([0.2, 0.7, 1.5, 1.9], 10), "must hold integers, got dtype float64"),
                        (np.repeat(np.array(["e0", "e1"]), 20), "must hold integers, got dtype <U2"),
                        (np.repeat(np.array([2**63 + 1, 5], dtype=np.uint64), 20), "beyond int64"),
                        (np.repeat([np.nan, 1.0], 20), "must hold integers")):
        with pytest.raises(DatasetError, match=needle) as info:
            dataset_from_arrays(y, u, y, j, episode=bad, dt=0.1)
        assert "np.unique(labels, return_inverse=True)" in str(info.value)
    for ok in (np.repeat([3.0, 1.0], 20), np.repeat(np.array([7, 9], dtype=np.uint8), 20)):
        t = dataset_from_arrays(y, u, y, j, episode=ok, dt=0.1)
        np.testing.assert_array_equal(t.episode, ok.astype(np.int64))
        np.testing.assert_array_equal(t.step, np.tile(np.arange(20), 2))
    with pytest.raises(DatasetError, match="step must hold integers"):
        dataset_from_arrays(y, u, y, j, step=np.arange(40) + 0.5, dt=0.1)


def test_dataset_from_arrays_reads_one_dimension_as_a_column_and_checks_dt():
    rng = np.random.default_rng(3)
    y, u, j = rng.normal(size=30), rng.normal(size=30), rng.normal(size=30)
    t = dataset_from_arrays(y, u, y + 1.0, j, dt=0.1)
    assert t.observation.shape == (30, 1) and t.action.shape == (30, 1)
    np.testing.assert_array_equal(t.next_observation[:, 0], y + 1.0)
    for dt in (0.0, -0.01, float("nan"), float("inf")):
        with pytest.raises(DatasetError, match="dt must be a positive number of seconds"):
            dataset_from_arrays(y, u, y, j, dt=dt)


def test_a_time_column_that_disagrees_with_sample_period_is_warned_about(tmp_path):
    """The learner discounts by the metadata's sample_period; a time column stepping otherwise
    (dataset_from_arrays' default dt=1.0 with a 50 ms log) is said at write, not silently kept."""
    rng = np.random.default_rng(4)
    y, u, j = rng.normal(size=(30, 2)), rng.normal(size=(30, 1)), rng.normal(size=30)
    meta = {"sample_period": 0.05, "action_bounds": {"low": [-1.0], "high": [1.0]}}
    with pytest.warns(DatasetWarning, match="steps by 1 s per sample but the metadata's sample_period is 0.05 s"):
        write_dataset(tmp_path / "a.parquet", dataset_from_arrays(y, u, y, j), meta)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        write_dataset(tmp_path / "b.parquet", dataset_from_arrays(y, u, y, j, dt=0.05), meta)
        skipped = dataset_from_arrays(y, u, y, j, step=np.arange(30) * 3, dt=0.05)  # subsampled: no
        write_dataset(tmp_path / "c.parquet", skipped, meta)                       # consecutive steps
