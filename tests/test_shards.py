"""task=from_dataset on a folder or glob of Parquet shards (pipeline.data.shards): the same
fit as one file, bad shards and bad globs refused in one line, streaming noise."""

import os
import warnings

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import cli as run_cli
from helpers import pendulum_data

from pipeline import config, run_experiment
from pipeline.config import ConfigError
from pipeline.data import shards
from pipeline.data.dataset import (
    DatasetError,
    DatasetWarning,
    dataset_from_arrays,
    read_dataset,
    write_dataset,
)
from pipeline.data.noise import add_noise
from sims.transitions import Transitions

FIT = ["task=from_dataset", "model.sigma2=2.0", "model.w_min=0.2", "model.gamma=0.3",
       "model.max_iter=60", "model.tol=1e-9", "eval.holdout_fraction=0.25"]
META = {"sample_period": 0.025, "action_bounds": {"low": [-5.0], "high": [5.0]}}


def transitions(n_episodes=4, n_steps=150, seed=0) -> Transitions:
    y, u, y_next, j = pendulum_data(np.random.default_rng(seed), n_episodes, n_steps)
    return dataset_from_arrays(y, u, y_next, j, episode=np.repeat(np.arange(n_episodes), n_steps),
                               dt=0.025)


def rows(tr: Transitions, a: int, b: int) -> Transitions:
    return type(tr)(**{f: getattr(tr, f)[a:b] for f in tr.__dataclass_fields__})


def write_shards(folder, tr: Transitions, cuts, meta=META):
    """Shards of the rows between the cuts (mid-episode cuts included)."""
    folder.mkdir(parents=True, exist_ok=True)
    edges = [0, *cuts, len(tr)]
    for i, (a, b) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
        write_dataset(folder / f"part-{i:03d}.parquet", rows(tr, a, b), meta)
    return folder


def cli(monkeypatch, capsys, *args):
    """(exit status, stderr lines) of `python -m pipeline ARGS` in this process."""
    code, _, err = run_cli(monkeypatch, capsys, *args)
    return code, err.strip().splitlines()


# =============================================================================================
# The same fit as one file
# =============================================================================================


def test_shards_give_the_fit_of_the_same_rows_in_one_file(tmp_path):
    from lwlspi import LWLSPI

    tr = transitions()
    one = write_dataset(tmp_path / "one.parquet", tr, META)
    folder = write_shards(tmp_path / "logs", tr, [100, 150, 380, 450])  # cuts inside episodes too
    results = {}
    for name, path in (("file", one), ("folder", folder), ("glob", f"{folder}/part-*.parquet")):
        cfg = config.compose([f"paths.out={tmp_path / 'out'}", *FIT, f"data.path={path}", "noise.level=0"])
        (res,) = run_experiment(cfg).tasks
        results[name] = res
    file, folder_res = results["file"], results["folder"]
    assert set(folder_res.entries[0]) == {"load", "noise", "fit", "fit_train", "diagnose"}
    assert folder_res.entries[0]["fit"].stage == "fit_shards"
    assert results["glob"].entries[0]["fit"].key == folder_res.entries[0]["fit"].key  # same shards
    a = LWLSPI.load(file.summary["policy_path"])
    b = LWLSPI.load(folder_res.summary["policy_path"])
    assert a.converged_ and b.converged_ and a.n_iter_ == b.n_iter_
    np.testing.assert_array_equal(a.centres_, b.centres_)
    np.testing.assert_allclose(b.theta_, a.theta_, rtol=1e-10, atol=1e-10 * np.abs(a.theta_).max())
    s, t = file.summary, folder_res.summary
    assert s["heldout_episodes"] == t["heldout_episodes"] and len(s["heldout_episodes"]) == 1
    for key in ("n_samples", "n_episodes", "n_models", "n_iter", "converged"):
        assert s[key] == t[key], key
    for key in ("td_rmse_heldout", "td_rmse_train", "support_min", "support_median", "on_bounds_fraction"):
        assert t[key] == pytest.approx(s[key], rel=1e-8), key


# =============================================================================================
# Refused, in one line
# =============================================================================================


def test_a_bad_shard_is_named_in_one_line(tmp_path, monkeypatch, capsys):
    tr = transitions()
    folder = write_shards(tmp_path / "logs", tr, [200, 400])
    t = pq.read_table(folder / "part-001.parquet")  # a value write_dataset would refuse
    cost = t.column("cost").to_numpy().copy()
    cost[7] = 1e300
    t = t.set_column(t.column_names.index("cost"), t.schema.field("cost"), pa.array(cost))
    pq.write_table(t, folder / "part-001.parquet")  # passes the footer check
    with pytest.raises(DatasetError) as info:
        shards.validate(shards.shard_paths(folder))
    assert "part-001.parquet" in str(info.value) and "column 'cost'" in str(info.value)
    assert "\n" not in str(info.value)
    code, err = cli(monkeypatch, capsys, f"paths.out={tmp_path / 'out'}", *FIT, f"data.path={folder}")
    assert code == 2 and len(err) == 1 and "part-001.parquet" in err[0] and "fix" in err[0], err


def test_a_glob_that_matches_nothing_is_refused_before_any_stage(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    code, err = cli(monkeypatch, capsys, f"paths.out={out}", *FIT, f"data.path={tmp_path}/none-*.parquet")
    assert code == 2 and len(err) == 1 and "matches no file" in err[0] and "fix" in err[0], err
    assert not out.exists()
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="holds no .parquet shard"):
        config.check(config.compose([f"paths.out={out}", *FIT, f"data.path={tmp_path / 'empty'}"]))


def test_the_einsum_reference_on_shards_is_refused_before_any_stage(tmp_path, monkeypatch, capsys):
    """accumulation=einsum runs on arrays in memory; on shards (fit_chunks) it was silently the
    matmul accumulation. Refused in one line before anything runs, as fit_chunks refuses it."""
    from lwlspi import LWLSPI

    folder = write_shards(tmp_path / "logs", transitions(), [300])
    out = tmp_path / "out"
    code, err = cli(monkeypatch, capsys, f"paths.out={out}", *FIT, f"data.path={folder}",
                    "model.accumulation=einsum")
    assert code == 2 and len(err) == 1 and "model.accumulation=matmul" in err[0], err
    assert not out.exists()
    y, u = np.zeros((3, 2)), np.zeros((3, 1))
    with pytest.raises(ValueError, match=r"accumulation='einsum' is the in-memory reference.*fit_chunks"):
        LWLSPI(sigma2=1.0, w_min=0.5, gamma=0.5, accumulation="einsum").fit_chunks([(y, u, y, u[:, 0])])
    from lwlspi.dask import fit_dask

    with pytest.raises(ValueError, match=r"accumulation='einsum' is the in-memory reference.*fit_dask"):
        fit_dask(LWLSPI(sigma2=1.0, w_min=0.5, gamma=0.5, accumulation="einsum"), [(y, u, y, u[:, 0])])


def test_shards_with_differing_schemas_are_refused(tmp_path, monkeypatch, capsys):
    tr = transitions()
    folder = write_shards(tmp_path / "logs", tr, [300])
    other = dict(META, action_bounds={"low": [-2.0], "high": [2.0]})
    write_dataset(folder / "part-001.parquet", rows(tr, 300, 600), other)
    with pytest.raises(ConfigError, match="part-001.parquet: its schema differs from the first shard"):
        config.check(config.compose([f"paths.out={tmp_path / 'out'}", *FIT, f"data.path={folder}"]))
    y2 = np.column_stack([tr.observation, tr.observation[:, :1]])  # three observation dimensions
    write_dataset(folder / "part-001.parquet", rows(tr, 300, 600).replace(
        observation=y2[300:600], next_observation=np.column_stack(
            [tr.next_observation, tr.next_observation[:, :1]])[300:600]), META)
    code, err = cli(monkeypatch, capsys, f"paths.out={tmp_path / 'out'}", *FIT, f"data.path={folder}")
    assert code == 2 and len(err) == 1 and "n_obs 3 (first shard: 2)" in err[0], err
    assert not (tmp_path / "out").exists()


def test_an_episode_coming_back_in_a_later_shard_is_refused(tmp_path):
    tr = transitions()
    folder = write_shards(tmp_path / "logs", tr, [300])
    write_dataset(folder / "part-002.parquet", rows(tr, 0, 10), META)  # episode 0 again
    with pytest.raises(DatasetError, match="part-002.parquet, column 'episode': episode 0 also appears"):
        shards.validate(shards.shard_paths(folder))


# =============================================================================================
# Streaming pieces
# =============================================================================================


def test_streamed_variance_equals_the_whole_column(tmp_path):
    tr = transitions()
    paths = shards.shard_paths(write_shards(tmp_path / "logs", tr, [1, 77, 300, 301]))
    var_y, var_j, n = shards.column_variance(paths)
    assert n == len(tr)
    np.testing.assert_allclose(var_y, tr.observation.var(axis=0), rtol=1e-12)
    assert var_j == pytest.approx(tr.cost.var(), rel=1e-12)


def test_streamed_noise_has_the_single_file_law_and_links_readings_across_shards(tmp_path):
    tr = transitions(n_episodes=4, n_steps=2000, seed=1)
    paths = shards.shard_paths(write_shards(tmp_path / "logs", tr, [1000, 2500, 6000]))
    out = tmp_path / "noisy"
    out.mkdir()
    names = shards.noisy_shards(paths, out, 0.1, np.random.default_rng(3), ("j", "y"), {"level": 0.1})
    noisy = [read_dataset(out / n).transitions() for n in names]
    y = np.concatenate([t.observation for t in noisy])
    y_next = np.concatenate([t.next_observation for t in noisy])
    same_episode = tr.episode[1:] == tr.episode[:-1]
    np.testing.assert_array_equal(y_next[:-1][same_episode], y[1:][same_episode])  # across cuts too
    e = y - tr.observation
    single = add_noise(tr, 0.1, np.random.default_rng(3)).observation - tr.observation
    assert not np.allclose(e, single)  # other draws ...
    np.testing.assert_allclose(e.var(axis=0), 0.1 * tr.observation.var(axis=0), rtol=0.1)  # ... same law
    np.testing.assert_allclose(single.var(axis=0), 0.1 * tr.observation.var(axis=0), rtol=0.1)
    j = np.concatenate([t.cost for t in noisy])
    assert np.var(j - tr.cost) == pytest.approx(0.1 * tr.cost.var(), rel=0.1)
    assert read_dataset(out / names[0]).metadata["noise"] == {"level": 0.1}
    unchanged = tmp_path / "zero"
    unchanged.mkdir()
    shards.noisy_shards(paths, unchanged, 0.0, np.random.default_rng(3), ("j", "y"), {"level": 0.0})
    for p, n in zip(paths, names, strict=True):
        np.testing.assert_array_equal(read_dataset(unchanged / n).arrays()[0], read_dataset(p).arrays()[0])


def test_a_glob_matching_another_kind_of_file_is_refused(tmp_path):
    write_shards(tmp_path / "logs", transitions(), [300])
    (tmp_path / "logs" / "part-notes.txt").write_text("x")
    with pytest.raises(DatasetError, match="part-notes.txt, which is not a .parquet file"):
        shards.shard_paths(f"{tmp_path}/logs/part-*")
    assert os.path.basename(shards.shard_paths(tmp_path / "logs")[0]) == "part-000.parquet"


def test_a_folder_lists_its_shards_as_the_shell_would_and_refuses_a_folder_among_them(tmp_path):
    """folder = folder/*.parquet: hidden files (macOS ._part-000.parquet) left out; a sub-folder
    named x.parquet (a Spark output) is no shard; a glob over folders is sorted as strings."""
    logs = write_shards(tmp_path / "logs", transitions(), [300])
    (logs / "._part-000.parquet").write_bytes(b"\0\0")  # AppleDouble junk: not listed
    assert [p.name for p in shards.shard_paths(logs)] == ["part-000.parquet", "part-001.parquet"]
    (logs / "zz_spark.parquet").mkdir()
    with pytest.raises(DatasetError, match="the folder holds .*zz_spark.parquet, which is a folder; fix: move it"):
        shards.shard_paths(logs)
    for day in ("day1", "day1-b"):
        write_shards(tmp_path / "v" / day, transitions(), [300])
    got = [str(p.relative_to(tmp_path / "v")) for p in shards.shard_paths(f"{tmp_path}/v/*/*.parquet")]
    assert got == sorted(got) and got[0].startswith("day1-b/")  # "-" sorts before "/"


def test_noisy_shards_through_the_pipeline_are_seeded_and_cached(tmp_path):
    folder = write_shards(tmp_path / "logs", transitions(), [250])
    cfg = config.compose([f"paths.out={tmp_path / 'out'}", *FIT, f"data.path={folder}", "noise.level=0.1",
                          "model.max_iter=2"])
    (first,) = run_experiment(cfg).tasks
    noisy = first.entries[0]["noise"]
    assert noisy.stage == "noise_shards" and first.by_stage["noise_shards"]["computed"] == 1
    paths = shards.entry_shards(noisy)
    assert [p.name for p in paths] == ["shard-00000.parquet", "shard-00001.parquet"]
    meta = read_dataset(paths[0]).metadata["noise"]
    assert meta["level"] == 0.1 and meta["sharded"] is True
    assert not np.array_equal(read_dataset(paths[0]).arrays()[0], read_dataset(folder / "part-000.parquet").arrays()[0])
    (again,) = run_experiment(cfg).tasks
    assert again.computed == 0 and again.entries[0]["fit"].key == first.entries[0]["fit"].key


def test_an_existing_path_with_glob_characters_is_that_one_file(tmp_path):
    """run[1].parquet (or a file under runs[2024]/, an .mcap too) was taken for a glob and refused
    as "the glob matches no file"; plain?.parquet as "a shard without metadata". A path that
    exists is the one file; a pattern that names no file is still a glob."""
    from pipeline.data.mcap_io import export_dataset

    tr = transitions(n_episodes=2, n_steps=50)
    folder = tmp_path / "runs[2024]"
    folder.mkdir()
    one = write_dataset(folder / "run[1].parquet", tr, META)
    log = export_dataset(one, folder / "log[1].mcap")
    plain = tmp_path / "plain?.parquet"
    pq.write_table(pq.read_table(one).replace_schema_metadata(None), plain)  # no lwlspi metadata
    for path in (one, log, plain):
        assert not shards.is_sharded(path) and not shards.is_sharded(str(path)), path
        with warnings.catch_warnings():  # the plain file's "assumed ..." line
            warnings.simplefilter("ignore", DatasetWarning)
            assert config.data_dims(path)[:2] in ((2, 1), (None, None)), path
            config.check(config.compose([f"paths.out={tmp_path / 'out'}", *FIT, f'data.path="{path}"']))
    assert shards.is_sharded(folder) and shards.is_sharded(f"{folder}/run*.parquet")
    assert [p.name for p in shards.shard_paths(folder)] == ["run[1].parquet"]
    assert shards.is_sharded(tmp_path / "run[2].parquet")  # no such file: a pattern (matching nothing)
    assert not (tmp_path / "out").exists()


def test_a_shard_that_is_no_parquet_file_says_so(tmp_path):
    folder = write_shards(tmp_path / "logs", transitions(), [300])
    (folder / "part-002.parquet").write_text("episode,step\n0,0\n")  # a CSV renamed
    with pytest.raises(DatasetError, match=r"part-002.parquet: not a Parquet file \(it starts with b'epis'"):
        shards.inspect(shards.shard_paths(folder))


# =============================================================================================
# Shards compared as the reader reads them; errors that name what differs
# =============================================================================================


def rewrite(path, edit):
    """The shard at `path` rewritten by pyarrow with edit(table) (its lwlspi metadata kept)."""
    t = pq.read_table(path)
    pq.write_table(edit(t).replace_schema_metadata(t.schema.metadata), path)


def test_shards_the_reader_casts_to_one_schema_give_the_same_fit(tmp_path):
    """Columns in another order, an int32 episode, a float32 cost or time in one shard: each such
    shard passes read_dataset alone (cast to the documented types), so the folder is accepted (it
    was refused as "its schema differs" with two full column lists). Columns are compared by
    name, after the reader's casts: an int32 episode holds the same ids, so the fit is the same
    bytes as the plain folder's."""
    tr = transitions()
    plain = write_shards(tmp_path / "plain", tr, [100, 380])
    mixed = write_shards(tmp_path / "mixed", tr, [100, 380])
    rewrite(mixed / "part-001.parquet", lambda t: t.select(t.column_names[::-1]))  # order only
    rewrite(mixed / "part-002.parquet", lambda t: t.set_column(0, "episode", t.column("episode").cast(pa.int32())))
    policies = {}
    for name, folder in (("plain", plain), ("mixed", mixed)):
        cfg = config.compose([f"paths.out={tmp_path / 'out'}", *FIT, f"data.path={folder}", "noise.level=0"])
        config.check(cfg)
        shards.validate(shards.shard_paths(folder))
        (res,) = run_experiment(cfg).tasks
        policies[name] = res.entries[0]["fit"].file("policy.npz").read_bytes()
    assert policies["mixed"] == policies["plain"]
    f32 = write_shards(tmp_path / "f32", tr, [100, 380])
    i = pq.read_schema(f32 / "part-001.parquet").names.index("cost")
    rewrite(f32 / "part-001.parquet", lambda t: t.set_column(i, "cost", t.column("cost").cast(pa.float32())))
    assert shards.validate(shards.shard_paths(f32)) == {"n_rows": len(tr), "n_episodes": 4}
    assert shards.inspect(shards.shard_paths(f32))["n_rows"] == len(tr)


def test_shards_whose_columns_really_differ_are_named_by_column(tmp_path, monkeypatch, capsys):
    """A column only some shards have, or the same extra column in types the reader does not
    cast to one, or a type the reader refuses: one line naming the column (and both types)."""
    tr = transitions()
    folder = write_shards(tmp_path / "logs", tr, [300])
    second = folder / "part-001.parquet"
    rewrite(second, lambda t: t.append_column("note", pa.array(["x"] * t.num_rows)))
    with pytest.raises(DatasetError, match=r"part-001.parquet: its schema differs from the first shard "
                       r".*part-000.parquet: column 'note' is not in the first shard; fix: write every "
                       r"shard with the same columns$"):
        shards.inspect(shards.shard_paths(folder))
    rewrite(folder / "part-000.parquet", lambda t: t.append_column("note", pa.array(np.arange(t.num_rows))))
    code, err = cli(monkeypatch, capsys, f"paths.out={tmp_path / 'out'}", *FIT, f"data.path={folder}")
    assert code == 2 and len(err) == 1, err
    assert "column 'note' is string (first shard: int64)" in err[0] and "fix: write the column 'note' " \
        "with one type in every shard" in err[0], err
    assert "[(" not in err[0], err  # no column lists
    rewrite(second, lambda t: t.drop_columns(["note"]))
    with pytest.raises(DatasetError, match=r"part-001.parquet: .*: no column 'note' \(the first shard has it\)"):
        shards.inspect(shards.shard_paths(folder))
    rewrite(second, lambda t: t.append_column("note", pa.array(np.arange(t.num_rows))).set_column(
        t.column_names.index("cost"), "cost", pa.array(["1"] * t.num_rows)))
    with pytest.raises(DatasetError, match=r"part-001.parquet, column 'cost': expected float64, found string"):
        shards.inspect(shards.shard_paths(folder))  # the reader's own error, before any stage


def test_a_folder_with_shards_only_in_subfolders_suggests_the_glob_that_reads_them(tmp_path):
    """A Hive layout (folder/episode_group=0/part.parquet) was "the folder holds no .parquet
    shard". The line counts them and gives the ** glob, which reads them."""
    tr = transitions()
    hive = tmp_path / "hive"
    edges = [0, 300, 600]
    for g, (a, b) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
        (hive / f"episode_group={g}").mkdir(parents=True)
        write_dataset(hive / f"episode_group={g}" / "part.parquet", rows(tr, a, b), META)
    with pytest.raises(DatasetError) as info:
        shards.shard_paths(hive)
    msg = str(info.value)
    assert "subfolders hold 2 .parquet file(s) (e.g. episode_group=0/part.parquet)" in msg, msg
    suggested = msg.split("data.path='")[1].split("'")[0]
    assert suggested == f"{hive}/**/*.parquet"
    paths = shards.shard_paths(suggested)
    assert [p.parent.name for p in paths] == ["episode_group=0", "episode_group=1"]
    assert shards.validate(paths)["n_rows"] == len(tr)
    with pytest.raises(ConfigError, match=r"subfolders hold 2 .parquet file\(s\)"):
        config.check(config.compose([f"paths.out={tmp_path / 'out'}", *FIT, f"data.path={hive}"]))


def test_an_episode_coming_back_names_the_shards_between_and_the_name_order(tmp_path):
    """Names not zero-padded (part-0 ... part-10, cut inside episodes): part-10 sorts between
    part-1 and part-2. The line names the earlier shard and the one in between, says the order
    is the names' as strings and suggests zero-padding, which then reads."""
    tr = transitions(n_episodes=4, n_steps=50)
    folder = tmp_path / "logs"
    folder.mkdir()
    cuts = np.linspace(0, len(tr), 12).astype(int)  # 11 shards, cut inside episodes
    for i, (a, b) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
        write_dataset(folder / f"part-{i}.parquet", rows(tr, a, b), META)
    with pytest.raises(DatasetError) as info:
        shards.validate(shards.shard_paths(folder))
    msg = str(info.value)
    assert "part-2.parquet, column 'episode': episode 0 also appears in the earlier shard part-1.parquet, " \
        "with 1 shard(s) in between (part-10.parquet)" in msg, msg
    assert "sorted as strings" in msg and "fix: zero-pad the numbers (part-2.parquet -> part-00002.parquet)" in msg, msg
    for p in folder.iterdir():
        p.rename(folder / f"part-{int(p.stem.split('-')[1]):05d}.parquet")
    assert shards.validate(shards.shard_paths(folder)) == {"n_rows": len(tr), "n_episodes": 4}
    write_dataset(folder / "part-00011.parquet", rows(tr, 0, 10), META)  # padded: no name hint
    with pytest.raises(DatasetError) as info:
        shards.validate(shards.shard_paths(folder))
    msg = str(info.value)
    assert "episode 0 also appears in the earlier shard part-00002.parquet, with 8 shard(s) in between " \
        "(part-00003.parquet, part-00004.parquet, part-00005.parquet and 5 more); fix: keep each " \
        "episode's rows contiguous, in shard order" in msg, msg
