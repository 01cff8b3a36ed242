"""Minari interop: to-minari then from-minari gives the same file; any local Minari dataset
imports with cost = -reward; the root is the one given, never ~/.minari."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("minari", reason="minari is a test dependency (pip install 'lwlspi[test]')")

from pipeline.data.dataset import DatasetError, read_dataset, write_dataset  # noqa: E402
from pipeline.data.minari_io import from_minari, to_minari  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _babble(tmp_path, system="pendulum", params=None, n_episodes=3, n_steps=30):
    import sims

    env = sims.make_system(system, **(params or {}))
    tr = sims.babble(env, np.random.default_rng(1), n_episodes, n_steps)
    meta = {"system": {"name": system, "params": params or {}}, "sample_period": env.dt,
            "action_bounds": {"low": env.u_min.tolist(), "high": env.u_max.tolist()}, "seed": 1}
    return write_dataset(tmp_path / "src.parquet", tr, meta)


def test_round_trip_gives_identical_bytes(tmp_path):
    src = _babble(tmp_path)
    folder = to_minari(src, "lwlspi/pendulum-v0", root=tmp_path / "minari")
    assert folder == (tmp_path / "minari" / "lwlspi/pendulum-v0").resolve() and folder.is_dir()
    back = from_minari("lwlspi/pendulum-v0", tmp_path / "back.parquet", root=tmp_path / "minari")
    assert back.read_bytes() == src.read_bytes()


def test_minari_sees_our_names_and_sign(tmp_path):
    import minari

    src = _babble(tmp_path, "door_push_obstacle", n_episodes=2, n_steps=10)
    to_minari(src, "lwlspi/door-v0", root=tmp_path / "m")
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path / "m")
    try:
        mds = minari.load_dataset("lwlspi/door-v0")
        episodes = list(mds.iterate_episodes())
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    ds = read_dataset(src)
    tr = ds.transitions()
    assert mds.total_episodes == 2 and mds.total_steps == len(tr)
    ep = episodes[1]
    rows = tr.episode == 1
    np.testing.assert_array_equal(ep.observations[:-1], tr.observation[rows])
    np.testing.assert_array_equal(ep.observations[-1], tr.next_observation[rows][-1])
    np.testing.assert_array_equal(ep.rewards, -tr.cost[rows])
    np.testing.assert_array_equal(ep.truncations, tr.truncated[rows])
    np.testing.assert_array_equal(ep.infos["state"][:-1], tr.state[rows])  # P = 3 with the jam flag
    np.testing.assert_array_equal(mds.action_space.high, ds.action_bounds[1])


def test_broken_reading_sequences_become_separate_episodes(tmp_path):
    from pipeline.data.dataset import dataset_from_arrays

    rng = np.random.default_rng(0)
    y = rng.normal(size=(11, 2))
    y_next = np.r_[y[1:], rng.normal(size=(1, 2))]
    y_next[4] += 1.0  # row 4's next reading is not row 5's reading (a dropped log row)
    tr = dataset_from_arrays(y, rng.normal(size=(11, 1)), y_next, rng.normal(size=11), dt=0.01)
    src = write_dataset(tmp_path / "log.parquet", tr, {"sample_period": 0.01,
                                                        "action_bounds": {"low": [-3], "high": [3]}})
    to_minari(src, "log-v0", root=tmp_path / "m")
    back = from_minari("log-v0", tmp_path / "back.parquet", root=tmp_path / "m")
    assert back.read_bytes() == src.read_bytes()


def test_a_foreign_minari_dataset_imports(tmp_path):
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(0)
    buffers = [EpisodeBuffer(id=i, observations=rng.normal(size=(6, 3)), actions=rng.uniform(-1, 1, (5, 2)),
                             rewards=rng.normal(size=5), terminations=np.r_[False, False, False, False, i == 0],
                             truncations=np.r_[False, False, False, False, i == 1]) for i in range(2)]
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path / "m")
    try:
        with pytest.warns(UserWarning):
            minari.create_dataset_from_buffers(
                "other/task-v1", buffers, data_format="arrow",
                observation_space=gym.spaces.Box(-np.inf, np.inf, (3,), np.float64),
                action_space=gym.spaces.Box(-1.0, 1.0, (2,), np.float64))
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    out = from_minari("other/task-v1", tmp_path / "task.parquet", root=tmp_path / "m", sample_period=0.05)
    ds = read_dataset(out)
    tr = ds.transitions()
    np.testing.assert_array_equal(tr.cost, -np.concatenate([b.rewards for b in buffers]))
    np.testing.assert_array_equal(tr.observation[:5], buffers[0].observations[:-1])
    np.testing.assert_array_equal(tr.next_observation[5:], buffers[1].observations[1:])
    assert tr.terminated.tolist() == [False] * 4 + [True] + [False] * 5
    assert tr.episode.tolist() == [0] * 5 + [1] * 5 and tr.time[6] == 0.05
    np.testing.assert_array_equal(ds.action_bounds[0], [-1.0, -1.0])
    assert ds.metadata["sample_period"] == 0.05 and ds.metadata["units"]["cost"]["name"] == "-reward"


def test_a_goal_conditioned_dict_dataset_imports_flattened(tmp_path):
    """A Dict observation space (observation, achieved_goal, desired_goal) was refused: its leaves
    are now concatenated in the space's order, or those of --observation-keys in the order given."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(1)
    space = gym.spaces.Dict({"observation": gym.spaces.Box(-np.inf, np.inf, (3,), np.float64),
                             "achieved_goal": gym.spaces.Box(-1.0, 1.0, (2,), np.float64),
                             "desired_goal": gym.spaces.Box(-1.0, 1.0, (2,), np.float64)})
    obs = [{k: rng.normal(size=(6, s.shape[0])) for k, s in space.spaces.items()} for _ in range(2)]
    buffers = [EpisodeBuffer(id=i, observations=obs[i], actions=rng.uniform(-1, 1, (5, 1)),
                             rewards=rng.normal(size=5), terminations=np.r_[False, False, False, False, True],
                             truncations=np.zeros(5, bool)) for i in range(2)]
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path / "m")
    try:
        with pytest.warns(UserWarning):
            minari.create_dataset_from_buffers("goal/reach-v0", buffers, data_format="arrow",
                                               observation_space=space,
                                               action_space=gym.spaces.Box(-1.0, 1.0, (1,), np.float64))
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    order = list(space.spaces)  # the space's own order of its keys
    ds = read_dataset(from_minari("goal/reach-v0", tmp_path / "all.parquet", root=tmp_path / "m"))
    tr = ds.transitions()
    np.testing.assert_array_equal(tr.observation[:5], np.concatenate([obs[0][k][:-1] for k in order], axis=1))
    np.testing.assert_array_equal(tr.next_observation[5:], np.concatenate([obs[1][k][1:] for k in order], axis=1))
    columns = ds.metadata["source"]["observation_columns"]
    assert [c["key"] for c in columns] == order and columns[-1]["columns"][1] == 7
    picked = read_dataset(from_minari("goal/reach-v0", tmp_path / "two.parquet", root=tmp_path / "m",
                                      observation_keys=["desired_goal", "observation"])).transitions()
    np.testing.assert_array_equal(picked.observation[:5],
                                  np.c_[obs[0]["desired_goal"][:-1], obs[0]["observation"][:-1]])
    with pytest.raises(DatasetError, match=r"no observation key 'goal'; its observation keys are"):
        from_minari("goal/reach-v0", tmp_path / "bad.parquet", root=tmp_path / "m", observation_keys=["goal"])
    with pytest.raises(DatasetError, match=r"no observation key given; its observation keys are "
                                           + ", ".join(order)):
        from_minari("goal/reach-v0", tmp_path / "bad.parquet", root=tmp_path / "m", observation_keys=[" "])
    assert not (tmp_path / "bad.parquet").exists()


def test_a_space_with_a_discrete_leaf_is_refused_naming_it(tmp_path):
    """Only Box leaves are imported: a Discrete one inside a Dict is one error naming the
    dataset, the space and the leaf, and nothing is written."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    space = gym.spaces.Dict({"observation": gym.spaces.Box(-np.inf, np.inf, (2,), np.float64),
                             "mode": gym.spaces.Discrete(3)})
    buffer = EpisodeBuffer(id=0, observations={"observation": np.zeros((4, 2)), "mode": np.zeros(4, np.int64)},
                           actions=np.zeros((3, 1)), rewards=np.zeros(3), terminations=np.zeros(3, bool),
                           truncations=np.r_[False, False, True])
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path / "m")
    try:
        with pytest.warns(UserWarning):
            minari.create_dataset_from_buffers("other/modes-v0", [buffer], data_format="arrow",
                                               observation_space=space,
                                               action_space=gym.spaces.Box(-1.0, 1.0, (1,), np.float64))
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    out = tmp_path / "modes.parquet"
    with pytest.raises(DatasetError, match=r"'other/modes-v0': its observation space mode is Discrete\(3\): "
                                           r"only Box spaces.*fix: flatten or convert"):
        from_minari("other/modes-v0", out, root=tmp_path / "m")
    assert not out.exists()


def test_missing_or_existing_names(tmp_path):
    src = _babble(tmp_path, n_episodes=1, n_steps=5)
    to_minari(src, "lwlspi/a-v0", root=tmp_path / "m")
    with pytest.raises(DatasetError, match=r"exists.*--overwrite"):
        to_minari(src, "lwlspi/a-v0", root=tmp_path / "m")
    to_minari(src, "lwlspi/a-v0", root=tmp_path / "m", overwrite=True)
    with pytest.raises(DatasetError, match=r"no local Minari dataset 'lwlspi/b-v0'.*lwlspi/a-v0.*nothing is downloaded"):
        from_minari("lwlspi/b-v0", tmp_path / "b.parquet", root=tmp_path / "m")


def test_command_line_uses_the_given_root_and_never_home(tmp_path):
    src = _babble(tmp_path, n_episodes=2, n_steps=8)
    env = {**os.environ, "HOME": str(tmp_path / "home"), "PYTHONPATH": str(ROOT)}
    env.pop("MINARI_DATASETS_PATH", None)
    work = tmp_path / "work"
    work.mkdir()
    run = [sys.executable, "-m", "pipeline.data.dataset"]
    subprocess.run(run + ["to-minari", str(src), "lwlspi/cli-v0"], cwd=work, env=env, check=True,
                   capture_output=True)
    assert (work / "datasets" / "minari" / "lwlspi" / "cli-v0" / "data").is_dir()
    subprocess.run(run + ["from-minari", "lwlspi/cli-v0", "back.parquet"], cwd=work, env=env,
                   check=True, capture_output=True)
    assert (work / "back.parquet").read_bytes() == src.read_bytes()
    assert not (tmp_path / "home" / ".minari").exists()
    bad = subprocess.run(run + ["from-minari", "nope-v0", "x.parquet", "--root", str(tmp_path / "r")],
                         cwd=work, env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "no local Minari dataset" in bad.stderr


def _cli(args, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("MINARI_DATASETS_PATH", None)
    return subprocess.run([sys.executable, "-m", "pipeline.data.dataset", *map(str, args)], cwd=cwd,
                          env=env, capture_output=True, text=True)


def _one_error_line(result, *parts):
    """Exit 2, one stderr line `error: ...` holding every part, no traceback."""
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1, result.stderr
    assert "Traceback" not in result.stderr
    for part in parts:
        assert part in result.stderr, (part, result.stderr)


@pytest.mark.parametrize("name", ["bad_name", "lwlspi/pendulum", "pendulum-v", "a b-v0", "../up-v0", "x/-v0"])
def test_an_id_without_a_version_is_refused_before_anything_is_written(tmp_path, name):
    """Minari's parse_dataset_id needs NAME-vN: an id without the suffix was a TypeError
    traceback that left a half-written NAME/data folder, which broke every later from-minari."""
    src = _babble(tmp_path, n_episodes=1, n_steps=5)
    root = tmp_path / "m"
    with pytest.raises(DatasetError, match=r"not a Minari dataset id.*NAME-vN.*fix: pass e\.g\. pendulum/babble-v0"):
        to_minari(src, name, root=root)
    assert not root.exists()
    with pytest.raises(DatasetError, match=r"not a Minari dataset id"):
        from_minari(name, tmp_path / "back.parquet", root=root)
    assert not root.exists() and not (tmp_path / "back.parquet").exists()


def test_command_line_refuses_a_bad_id_in_one_line_and_leaves_the_root_usable(tmp_path):
    src = _babble(tmp_path, n_episodes=1, n_steps=5)
    root = tmp_path / "m"
    _one_error_line(_cli(["to-minari", src, "bad_name", "--root", root], tmp_path),
                    "'bad_name' is not a Minari dataset id", "pendulum/babble-v0")
    assert not root.exists()
    assert _cli(["to-minari", src, "lwlspi/ok-v0", "--root", root], tmp_path).returncode == 0
    _one_error_line(_cli(["from-minari", "nope-v0", tmp_path / "x.parquet", "--root", root], tmp_path),
                    "no local Minari dataset 'nope-v0'", "lwlspi/ok-v0")
    assert not (tmp_path / "x.parquet").exists()
    assert sorted(p.name for p in root.iterdir()) == ["lwlspi"]  # no scratch folder left


def test_a_malformed_folder_in_the_root_is_named_not_a_traceback(tmp_path):
    """A `bad_name/data` folder (as an older version's failed write left it) made Minari's
    list_local_datasets raise a TypeError: from-minari now names the folder; a valid dataset
    beside it still loads."""
    src = _babble(tmp_path, n_episodes=1, n_steps=5)
    root = tmp_path / "m"
    to_minari(src, "lwlspi/ok-v0", root=root)
    (root / "bad_name" / "data").mkdir(parents=True)
    result = _cli(["from-minari", "nope-v0", tmp_path / "x.parquet", "--root", root], tmp_path)
    _one_error_line(result, "no local Minari dataset 'nope-v0'", "lwlspi/ok-v0",
                    f"remove {root.resolve() / 'bad_name'}")
    assert not (tmp_path / "x.parquet").exists()
    back = from_minari("lwlspi/ok-v0", tmp_path / "back.parquet", root=root)
    assert back.read_bytes() == src.read_bytes()


def test_a_damaged_dataset_folder_is_one_error(tmp_path):
    root = tmp_path / "m"
    (root / "empty-v0" / "data").mkdir(parents=True)
    out = tmp_path / "x.parquet"
    _one_error_line(_cli(["from-minari", "empty-v0", out, "--root", root], tmp_path),
                    "not a readable Minari dataset", "to-minari --overwrite")
    assert not out.exists()


def test_episode_data_minari_cannot_read_is_one_error_naming_the_folder(tmp_path):
    """A truncated part-0.arrow, or infos Minari wrote but cannot decode (1-D arrays), loaded
    fine and then failed in iterate_episodes with pyarrow's or Minari's traceback, exit 1."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    root = tmp_path / "m"
    to_minari(_babble(tmp_path, n_episodes=2, n_steps=5), "lwlspi/cut-v0", root=root)
    part = sorted((root / "lwlspi" / "cut-v0" / "data").rglob("part-0.arrow"))[-1]
    part.write_bytes(part.read_bytes()[:100])
    one = EpisodeBuffer(id=0, observations=np.arange(4.0)[:, None], actions=np.zeros((3, 1)),
                        rewards=np.ones(3), terminations=np.zeros(3, bool),
                        truncations=np.r_[False, False, True], infos={"step": np.arange(4)})
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        with pytest.warns(UserWarning):
            minari.create_dataset_from_buffers(
                "other/infos-v0", [one], data_format="arrow",
                observation_space=gym.spaces.Box(-np.inf, np.inf, (1,), np.float64),
                action_space=gym.spaces.Box(-1.0, 1.0, (1,), np.float64))
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    out = tmp_path / "x.parquet"
    for name in ("lwlspi/cut-v0", "other/infos-v0"):
        _one_error_line(_cli(["from-minari", name, out, "--root", root], tmp_path),
                        f"{(root / name).resolve()}: Minari cannot read its episode data",
                        "fix: write the dataset again")
        assert not out.exists()


@pytest.mark.parametrize("fault", [OSError("No space left on device"), ValueError("bad data")])
def test_a_failed_write_leaves_nothing_and_keeps_the_old_dataset(tmp_path, monkeypatch, fault):
    """Minari writes into a hidden scratch folder that is renamed into place only when complete:
    a failure at the end of Minari's write leaves no folder, and an --overwrite that fails keeps
    the old dataset whole."""
    import minari

    src = _babble(tmp_path, n_episodes=2, n_steps=5)
    root = tmp_path / "m"
    real = minari.create_dataset_from_buffers

    def failing(*args, **kwargs):
        real(*args, **kwargs)  # the whole dataset is on disk, then the failure
        raise fault

    monkeypatch.setattr(minari, "create_dataset_from_buffers", failing)
    with pytest.raises((OSError, DatasetError)) as info:
        to_minari(src, "lwlspi/new-v0", root=root)
    if isinstance(fault, ValueError):
        assert isinstance(info.value, DatasetError) and "Minari refused it" in str(info.value)
    assert list(root.iterdir()) == []
    monkeypatch.setattr(minari, "create_dataset_from_buffers", real)
    to_minari(src, "lwlspi/old-v0", root=root)
    (tmp_path / "o").mkdir()
    other = _babble(tmp_path / "o", n_episodes=1, n_steps=3)
    monkeypatch.setattr(minari, "create_dataset_from_buffers", failing)
    with pytest.raises((OSError, DatasetError)):
        to_minari(other, "lwlspi/old-v0", root=root, overwrite=True)
    assert sorted(p.name for p in root.iterdir()) == ["lwlspi"]
    assert sorted(p.name for p in (root / "lwlspi").iterdir()) == ["namespace_metadata.json", "old-v0"]
    back = from_minari("lwlspi/old-v0", tmp_path / "back.parquet", root=root)
    assert back.read_bytes() == src.read_bytes()


def test_overwrite_replaces_the_dataset_whole(tmp_path):
    src = _babble(tmp_path, n_episodes=2, n_steps=5)
    (tmp_path / "o").mkdir()
    other = _babble(tmp_path / "o", n_episodes=1, n_steps=3)
    root = tmp_path / "m"
    to_minari(src, "old-v0", root=root)
    to_minari(other, "old-v0", root=root, overwrite=True)
    assert sorted(p.name for p in root.iterdir()) == ["old-v0"]
    assert from_minari("old-v0", tmp_path / "back.parquet", root=root).read_bytes() == other.read_bytes()


def _foreign_box(root, dataset_id="other/box-v0"):
    """A Minari dataset of our own making with Box spaces (obs 3, action 2), 2 episodes of 5."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(0)
    buffers = [EpisodeBuffer(id=i, observations=rng.normal(size=(6, 3)), actions=rng.uniform(-1, 1, (5, 2)),
                             rewards=rng.normal(size=5), terminations=np.zeros(5, bool),
                             truncations=np.r_[False, False, False, False, True]) for i in range(2)]
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        with pytest.warns(UserWarning):
            minari.create_dataset_from_buffers(
                dataset_id, buffers, data_format="arrow",
                observation_space=gym.spaces.Box(-np.inf, np.inf, (3,), np.float64),
                action_space=gym.spaces.Box(-1.0, 1.0, (2,), np.float64))
    finally:
        del os.environ["MINARI_DATASETS_PATH"]
    return dataset_id


@pytest.mark.parametrize("period", [0, -1.0, float("nan"), float("inf"), "fast"])
def test_a_sample_period_that_is_not_positive_is_refused_before_anything_is_written(tmp_path, period):
    """--sample-period 0 or -1 wrote a file that check and read_dataset refuse (exit 0); nan and
    inf failed with a message about the 'time' field and a numpy RuntimeWarning."""
    import warnings

    name, out = _foreign_box(tmp_path / "m"), tmp_path / "x.parquet"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(DatasetError, match=r"^--sample-period must be a positive number of seconds "
                                               r"per step, got .*; fix: pass the dataset's step"):
            from_minari(name, out, root=tmp_path / "m", sample_period=period)
    assert not out.exists()
    if period == 0:
        _one_error_line(_cli(["from-minari", name, out, "--root", tmp_path / "m", "--sample-period", "0"],
                             tmp_path), "--sample-period must be a positive number", "got 0.0")
        assert not out.exists()


def test_an_output_that_is_a_folder_is_one_error_and_leaves_nothing(tmp_path):
    """OUT an existing folder: the final rename raised IsADirectoryError, a traceback with exit 1."""
    name, folder = _foreign_box(tmp_path / "m"), tmp_path / "out"
    folder.mkdir()
    _one_error_line(_cli(["from-minari", name, folder, "--root", tmp_path / "m"], tmp_path),
                    f"{folder}: is a folder, not a dataset file; fix: pass a file path")
    assert list(folder.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["m", "out"]
    (tmp_path / "afile").write_text("")  # a file where the output's folder should be
    with pytest.raises(DatasetError, match=r"afile/x\.parquet: cannot write the dataset file .*fix: pass a "
                                           r"writable file path"):
        from_minari(name, tmp_path / "afile" / "x.parquet", root=tmp_path / "m")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "m", "out"]


def test_observation_keys_on_a_box_space_say_it_has_none(tmp_path):
    """--observation-keys on a plain Box space said "its observation keys are ; fix: pass some of those"."""
    name, out = _foreign_box(tmp_path / "m"), tmp_path / "x.parquet"
    with pytest.raises(DatasetError) as info:
        from_minari(name, out, root=tmp_path / "m", observation_keys=["observation"])
    assert str(info.value) == (
        "'other/box-v0': its observations are a single array (a Box space of shape (3,)), not a dict, "
        "so there are no observation keys; fix: leave out --observation-keys, which applies only to "
        "Dict (or Tuple) observation spaces")
    assert not out.exists()
