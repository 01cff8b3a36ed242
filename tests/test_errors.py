"""Failure behaviour (issue 10): every user error is one line with exit 2, nothing is written
outside paths.out, a failure during the stages leaves a run folder with error.json and a failed
run-table row, bugs keep their traceback and exit 1, and kills, full disks and damaged caches
heal or say what to do.

Most cases run the CLI's own code in this process (`pipeline.__main__.cli` with sys.argv set:
the same precheck and Hydra main as ``python -m pipeline``), with faults injected by monkeypatch;
a few run ``python -m pipeline`` for real (a kill, a real tmpfs that is full or read-only).
The damaged run table is tested in tests/test_runs.py (moved aside, rebuilt, warned).
"""

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import PROJECT_ROOT, cli, pipeline_env

import lwlspi
import pipeline.__main__ as entry
from pipeline import config, records
from pipeline import io as pio
from pipeline import runs as R
from pipeline.cache import Cache, verify
from pipeline.data.dataset import METADATA_KEY, dataset_from_arrays, write_dataset
from pipeline.errors import REPORT
from pipeline.paths import Paths

TINY = ["trials=1", "data.n_samples=400", "eval.duration=1.0", "model.max_iter=2"]
FIT = ["task=from_dataset", "model.sigma2=1", "model.w_min=0.1", "model.gamma=0.85", "model.max_iter=2"]
SAMPLE_MCAP = PROJECT_ROOT / "datasets" / "samples" / "pendulum_rollout.mcap"


# =============================================================================================
# Helpers
# =============================================================================================


def one_line(code: int, err: str, *needles: str) -> str:
    """The exit status is 2 and stderr is one line holding every needle, without a traceback."""
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def refused_before_work(monkeypatch, capsys, out: Path, *args, needles=()) -> str:
    """One line, exit 2, and nothing at all written: no run folder, no cache."""
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *args)
    line = one_line(code, err, *needles)
    assert not out.exists() or not any(out.iterdir()), sorted(out.rglob("*"))
    return line


def run_folder(out: Path) -> Path:
    (folder,) = [p.parent for p in (out / "outputs").rglob(".hydra")]
    return folder


def failed_run(out: Path, status: str = "failed") -> tuple[dict, dict]:
    """The run folder of a run that failed during its stages: error.json and pipeline.log,
    no metrics; and its one row in the run table."""
    folder = run_folder(out)
    assert (folder / "pipeline.log").is_file() and (folder / "error.json").is_file()
    assert not (folder / "metrics.parquet").exists() and not (folder / "summary.json").exists()
    doc = json.loads((folder / "error.json").read_text())
    assert doc["status"] == status
    (row,) = R.read_runs(out).iter_rows(named=True)
    assert row["status"] == status and row["run_id"] == doc["run_id"]
    return doc, row


def _dataset(path: Path, y, u, y_next, j, episodes: int, bounds=(-1.0, 1.0)) -> Path:
    n_act = np.asarray(u).reshape(len(y), -1).shape[1]
    tr = dataset_from_arrays(y, u, y_next, j, episode=np.repeat(np.arange(episodes), len(y) // episodes), dt=0.05)
    return write_dataset(path, tr, {"sample_period": 0.05, "action_bounds": {"low": [bounds[0]] * n_act,
                                                                              "high": [bounds[1]] * n_act}})


def _remeta(source: Path, target: Path, change) -> Path:
    table = pq.read_table(source)
    meta = change(json.loads(table.schema.metadata[METADATA_KEY]))
    pq.write_table(table.replace_schema_metadata({**table.schema.metadata, METADATA_KEY: json.dumps(meta).encode()}),
                   target)
    return target


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """A good dataset file and damaged variants of it."""
    d = tmp_path_factory.mktemp("files")
    rng = np.random.default_rng(0)
    y = rng.normal(size=(300, 2))
    u = rng.uniform(-1, 1, (300, 1))
    f = {"good": _dataset(d / "good.parquet", y, u, y + 0.1 * rng.normal(size=(300, 2)), (y**2).sum(1), 3)}
    f["wide"] = _dataset(d / "wide.parquet", y, u, y, (y**2).sum(1), 3, bounds=(-10.0, 10.0))
    y3 = rng.normal(size=(300, 3))
    f["obs3"] = _dataset(d / "obs3.parquet", y3, rng.uniform(-1, 1, (300, 2)), y3, (y3**2).sum(1), 3)
    f["meta_list"] = _remeta(f["good"], d / "meta_list.parquet", lambda m: [m])
    f["n_obs_text"] = _remeta(f["good"], d / "n_obs_text.parquet", lambda m: {**m, "n_obs": "two"})
    f["period_text"] = _remeta(f["good"], d / "period_text.parquet", lambda m: {**m, "sample_period": "fast"})
    f["period_zero"] = _remeta(f["good"], d / "period_zero.parquet", lambda m: {**m, "sample_period": 0})
    f["period_neg"] = _remeta(f["good"], d / "period_neg.parquet", lambda m: {**m, "sample_period": -0.05})
    table = pq.read_table(f["good"])
    cost = table.column("cost").to_numpy().copy()
    cost[5] = 1e300
    pq.write_table(table.set_column(table.column_names.index("cost"), "cost", pa.array(cost)), d / "huge.parquet")
    f["huge"] = d / "huge.parquet"
    raw = f["good"].read_bytes()
    (d / "cut.parquet").write_bytes(raw[: len(raw) // 2])
    f["cut"] = d / "cut.parquet"
    (d / "text.mcap").write_bytes(b"not an MCAP log\n" * 20)
    f["text_mcap"] = d / "text.mcap"
    log = SAMPLE_MCAP.read_bytes()
    (d / "cut.mcap").write_bytes(log[: len(log) // 2])
    f["cut_mcap"] = d / "cut.mcap"
    (d / "head.mcap").write_bytes(log[:40])
    f["head_mcap"] = d / "head.mcap"
    # y_next = 1.5 y + 0.1 u: the blended fitted-Q sweep grows without bound (tests/test_lwlspi_divergence.py)
    y1, u1 = rng.uniform(-1, 1, (200, 1)), rng.uniform(-1, 1, (200, 1))
    f["expanding"] = _dataset(d / "expanding.parquet", y1, u1, 1.5 * y1 + 0.1 * u1, y1[:, 0]**2 + 0.1 * u1[:, 0]**2, 4)
    return f


@pytest.fixture
def out(tmp_path) -> Path:
    return tmp_path / "out"


# =============================================================================================
# paths.out and names: nothing is written outside paths.out
# =============================================================================================


def test_an_empty_paths_out_is_refused_and_nothing_lands_in_the_working_folder(tmp_path):
    """As a real process started in an empty folder: before the fix it wrote .cache/, runs/, ...
    at the file-system root."""
    proc = subprocess.run([sys.executable, "-m", "pipeline", "paths.out=", *TINY], cwd=tmp_path,
                          capture_output=True, text=True, env=pipeline_env(), timeout=120)
    one_line(proc.returncode, proc.stderr, "paths.out must be a folder, got an empty value")
    assert list(tmp_path.iterdir()) == [] and not Path("/.cache").exists() and not Path("/runs").exists()
    assert not Path("/outputs").exists() and not Path("/reports").exists()


@pytest.mark.parametrize(("value", "needle"), [
    ("/", "paths.out must not be the file-system root"),
    ("/ paths.runs=/", "paths.out must not be the file-system root"),
    ("OUT paths.runs=/", "paths.runs must not be the file-system root"),
    ("OUT paths.cache=/", "paths.cache must not be the file-system root"),
    ("FILE", "is a file: choose another folder"),
    ("FILE/below", "is a file: choose another folder"),
])
def test_paths_out_the_root_or_a_file_is_refused(monkeypatch, capsys, tmp_path, value, needle):
    (tmp_path / "FILE").write_text("x")
    value = value.replace("FILE", str(tmp_path / "FILE")).replace("OUT", str(tmp_path / "out"))
    root = set(os.listdir("/"))
    code, _, err = cli(monkeypatch, capsys, *f"paths.out={value}".split(), *TINY)
    one_line(code, err, needle)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE"]
    assert set(os.listdir("/")) == root  # before: /runs.parquet, /fit/, /noise/, ... with paths.runs=/


def test_a_read_only_or_unwritable_paths_out_is_refused(monkeypatch, capsys, tmp_path):
    """A read-only file system (statvfs says ST_RDONLY), and a folder without write access (root
    ignores chmod, so os.access is what is injected); a real read-only mount: below."""
    out = tmp_path / "ro"
    out.mkdir()
    real = os.statvfs

    class ReadOnly:
        def __init__(self, st):
            self.st = st

        def __getattr__(self, name):
            return os.ST_RDONLY | self.st.f_flag if name == "f_flag" else getattr(self.st, name)

    monkeypatch.setattr(os, "statvfs", lambda p: ReadOnly(real(p)) if Path(p) == out else real(p))
    refused_before_work(monkeypatch, capsys, out, *TINY, needles=("paths.out is on a read-only file system",
                                                                  str(out)))
    monkeypatch.setattr(os, "statvfs", real)
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == out else real_access(p, mode))
    refused_before_work(monkeypatch, capsys, out, *TINY, needles=("paths.out is not writable", "point it to"))


def _mount_tmpfs(target: Path, options: str) -> bool:
    target.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(target)],
                          capture_output=True).returncode == 0


@pytest.fixture
def tmpfs(tmp_path):
    """mount(options) -> a fresh tmpfs; unmounted afterwards. Skips (with the reason shown) where
    this process may not mount (not root, or no CAP_SYS_ADMIN); the injected cases above and
    below cover the same code without a mount."""
    mounted = []

    def mount(name: str, options: str) -> Path:
        target = tmp_path / name
        if not _mount_tmpfs(target, options):
            pytest.skip("cannot mount a tmpfs here (needs root with CAP_SYS_ADMIN); "
                        "the injected EROFS/ENOSPC tests cover the same paths")
        mounted.append(target)
        return target

    yield mount
    for target in mounted:
        subprocess.run(["umount", str(target)], capture_output=True)


def test_a_real_read_only_mount_is_refused_before_any_work(tmpfs):
    ro = tmpfs("ro", "size=1m,ro")
    proc = subprocess.run([sys.executable, "-m", "pipeline", f"paths.out={ro}", *TINY], cwd=PROJECT_ROOT,
                          capture_output=True, text=True, env=pipeline_env(), timeout=120)
    one_line(proc.returncode, proc.stderr, str(ro))
    assert list(ro.iterdir()) == []


def test_a_real_full_disk_mid_run_is_one_line_naming_enospc(tmpfs):
    full = tmpfs("full", "size=64k")
    proc = subprocess.run([sys.executable, "-m", "pipeline", f"paths.out={full}", "trials=1",
                           "data.n_samples=4000", "eval.duration=1.0", "model.max_iter=2"], cwd=PROJECT_ROOT,
                          capture_output=True, text=True, env=pipeline_env(), timeout=120)
    one_line(proc.returncode, proc.stderr, "ENOSPC", "the disk is full: free space")


@pytest.mark.parametrize("args", [
    ["name=/elsewhere/x"],
    ["name=../../x"],
    ["name=.hidden"],
    ["tasks=[{task:pendulum,label:../up}]"],
])
def test_names_that_would_escape_paths_out_are_refused(monkeypatch, capsys, out, args):
    refused_before_work(monkeypatch, capsys, out, *TINY, *args, needles=("cannot be a file name under paths.out",
                                                                        "use letters, digits"))
    assert not Path("/elsewhere").exists()


def test_a_policy_name_under_from_dataset_cannot_escape(monkeypatch, capsys, out, files):
    refused_before_work(monkeypatch, capsys, out, *FIT, f"data.path={files['good']}", "name=/elsewhere/p",
                        needles=("name '/elsewhere/p' cannot be a file name",))
    assert not Path("/elsewhere/p.npz").exists()


@pytest.mark.parametrize("args", [[], ["hydra.run.dir="], ["hydra.run.dir=TMP/elsewhere"]])
def test_the_run_folder_must_be_under_paths_out(monkeypatch, capsys, tmp_path, out, args):
    """An empty hydra.run.dir put a whole run folder into the working folder (the checkout)."""
    monkeypatch.chdir(tmp_path)
    if not args:  # under paths.out: accepted (checked without running: --dry-run)
        code, stdout, err = cli(monkeypatch, capsys, "--dry-run", f"paths.out={out}", *TINY,
                                f"hydra.run.dir={out}/outputs/mine")
        assert code == 0 and "nothing was run" in stdout, err
        return
    args = [a.replace("TMP", str(tmp_path)) for a in args]
    line = refused_before_work(monkeypatch, capsys, out, *TINY, *args)
    assert "hydra.run.dir must be" in line
    assert list(tmp_path.iterdir()) == []  # neither the working folder nor TMP/elsewhere


# =============================================================================================
# A user's file: bad data is one line, found before any stage
# =============================================================================================


@pytest.mark.parametrize(("name", "needles"), [
    ("meta_list", ["metadata is a JSON list, expected an object"]),
    ("n_obs_text", ["metadata 'n_obs' must be a positive integer, found 'two'"]),
    ("period_text", ["metadata 'sample_period' must be a positive number of seconds, found 'fast'"]),
    ("period_zero", ["'sample_period' must be a positive number", "found 0"]),
    ("period_neg", ["'sample_period' must be a positive number", "found -0.05"]),
    ("huge", ["column 'cost'", "1e+300 at row 5", "fix: drop those rows"]),
    ("cut", ["not a readable Parquet file, it is truncated or corrupt"]),
    ("text_mcap", ["not an MCAP file"]),
    ("cut_mcap", ["truncated or corrupt", "mcap recover"]),
    ("head_mcap", ["truncated or corrupt"]),
])
def test_bad_data_is_one_line_naming_the_file_before_any_stage(monkeypatch, capsys, out, files, name, needles):
    line = refused_before_work(monkeypatch, capsys, out, *FIT, f"data.path={files[name]}",
                               needles=(str(files[name]), "fix", *needles))
    assert "gamma" not in line  # sample_period <= 0 was reported as "gamma must be in [0, 1), got 1.08"


def test_bad_data_from_a_real_process_is_not_a_hydra_traceback(out, files):
    proc = subprocess.run([sys.executable, "-m", "pipeline", f"paths.out={out}", *FIT, f"data.path={files['huge']}"],
                          cwd=PROJECT_ROOT, capture_output=True, text=True, env=pipeline_env(), timeout=120)
    one_line(proc.returncode, proc.stderr, "column 'cost'")
    assert not out.exists()


@pytest.mark.parametrize(("args", "needles"), [
    (["data.path=FOLDER"], ["data.path must be an existing .parquet or .mcap file"]),
    (["data.path=LOOP"], ["data.path must be an existing .parquet or .mcap file"]),
    (["data.path=MISSING"], ["data.path must be an existing"]),
    (["data.path=TEXT"], ["data.path must end in .parquet or .mcap"]),
    (["data.path=NONUTF8"], ["not UTF-8", "rename the file"]),
])
def test_a_data_path_that_is_no_data_file(monkeypatch, capsys, tmp_path, out, files, args, needles):
    loop = tmp_path / "a.parquet"
    loop.symlink_to(tmp_path / "b.parquet")
    (tmp_path / "b.parquet").symlink_to(loop)
    (tmp_path / "notes.txt").write_text("x")
    swap = {"FOLDER": str(files["good"].parent), "LOOP": str(loop), "MISSING": str(tmp_path / "no.parquet"),
            "TEXT": str(tmp_path / "notes.txt"), "NONUTF8": os.fsdecode(os.fsencode(tmp_path) + b"/bad\xff.parquet")}
    args = [a.split("=")[0] + "=" + swap[a.split("=")[1]] for a in args]
    refused_before_work(monkeypatch, capsys, out, *FIT, *args, needles=needles)


@pytest.mark.parametrize(("file", "args", "needles"), [
    ("good", ["model.sigma2=[1,2,3]"], ["model.sigma2 must be a scalar or have shape (2,), got shape (3,)"]),
    ("obs3", ["model.sigma2=[1,2]"], ["model.sigma2 must be a scalar or have shape (3,), got shape (2,)"]),
    ("good", ["model.u_min=[1,2]"], ["model.u_min must be a scalar or have shape (1,), got shape (2,)"]),
    ("good", ["model.u_min=3", "model.u_max=1"], ["model.u_min must be < u_max", "u_min[0]=3.0 >= u_max[0]=1.0"]),
    ("wide", ["model.u_min=20"], ["u_min[0]=20.0 >= u_max[0]=10.0"]),  # against the file's bound
    ("good", ["model.u_min=nan", "model.u_max=1"], ["model.u_min must be finite, got nan"]),
    ("good", ["model.policy_improvement=bogus"], ["model.policy_improvement: Invalid value 'bogus'"]),
    ("good", ["+model.extra.damping=0.5"], ["model.extra is not a switch of LWLSPI"]),
    ("good", ["eval.holdout_fraction=2"], ["eval.holdout_fraction must be in [0, 1)"]),
])
def test_model_settings_are_checked_against_the_data_before_any_stage(monkeypatch, capsys, out, files, file,
                                                                      args, needles):
    refused_before_work(monkeypatch, capsys, out, *FIT, f"data.path={files[file]}", *args, needles=needles)


def test_a_null_bound_is_the_data_s_or_the_system_s_not_plus_minus_one(files):
    """u_min=5 under a file bounded to [-10, 10] (and u_min=3 on the pendulum, |u| <= 5) are valid;
    before the fix they were refused against a stand-in u_max of 1."""
    config.check(config.compose([*FIT, f"data.path={files['wide']}", "model.u_min=5"]))
    config.check(config.compose(["model.u_min=3"]))
    with pytest.raises(config.ConfigError, match=r"u_min\[0\]=6.0 >= u_max\[0\]=5.0"):
        config.check(config.compose(["model.u_min=6"]))


def test_an_mcap_s_dimensions_are_checked_right_after_its_import(monkeypatch, capsys, out):
    """An .mcap's widths are known after the load stage: a wrong length stops the run there,
    before fit, as a model.* line with a run folder."""
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *FIT, f"data.path={SAMPLE_MCAP}", "model.u_min=[1,2]")
    one_line(code, err, "model.u_min must be a scalar or have shape (1,), got shape (2,)", "error.json")
    failed_run(out)
    assert not (out / ".cache" / "fit").exists()


def test_a_data_error_during_the_stages_keeps_a_failed_run_folder(monkeypatch, capsys, out):
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *FIT, f"data.path={SAMPLE_MCAP}",
                       "+data.mcap.observation_topic=/nope")
    line = one_line(code, err, "no topic '/nope'", "fix: map a topic that exists", "pipeline.log, error.json")
    doc, row = failed_run(out)
    assert doc["type"] == "McapImportError" and row["error"].startswith("McapImportError: ")
    assert str(run_folder(out)) in line
    assert "no topic '/nope'" in (run_folder(out) / "pipeline.log").read_text()


# =============================================================================================
# Config: every key checked before any work
# =============================================================================================


@pytest.mark.parametrize(("args", "needles"), [
    (["eval.save_rollouts=no"], ["eval.save_rollouts must be true or false, got 'no'"]),
    (["eval.save_rollouts=off"], ["eval.save_rollouts must be true or false, got 'off'"]),
    (["eval.save_rollouts=abc"], ["eval.save_rollouts must be true or false, got 'abc'"]),
    (["eval.holdout_fraction=2"], ["eval.holdout_fraction has no effect on task=pendulum", "remove it"]),
    (["trials=1e9"], ["trials must be an integer >= 1 (at most 10000), got 1000000000.0"]),
    (["data.n_samples=1000000000"], ["data.n_samples asks for 1,000,000,000 samples per trial"]),
    (["data.n_samples=100000001"], ["data.n_samples asks for 100,000,001 samples per trial, above the limit of 100,000,000"]),
    (["data.n_samples=null", "data.n_episodes=100000", "data.n_steps=100000"], ["data.n_episodes x data.n_steps"]),
    (["eval.duration=1e9"], ["eval.duration must be in (0, 3600]"]),
    (["seed=-1"], ["seed must be an integer >= 0", "got -1"]),
    (["seed=9223372036854775808"], ["seed must be an integer >= 0 (below 2^63)", "got 9223372036854775808"]),
    (["noise.on=null"], ["noise.on must be a non-empty list of y and j", "got None"]),  # was a TypeError traceback
    (["+data.n_episode=5"], ["data.n_episode is not a key of data; the keys are", "n_episodes"]),  # were run
    (["+eval.per_iteraton=true"], ["eval.per_iteraton is not a key of eval"]),                      # on the
    (["+task.model.gama=0.5"], ["task.model.gama is not a key of task.model"]),                     # defaults
    (["+data.mcap.observation_topic=/y"], ["data.mcap has no effect on task=pendulum"]),
    (["+task.params.dt=1e-9"], ["asks for 10 x 1,000,000,001 rollout samples, above the limit of 10,000,000 (memory)"]),
    (["noise.level=nan"], ["noise.level must be >= 0", "got nan"]),
    (["noise.level=inf"], ["noise.level must be >= 0", "got inf"]),
    (["noise.level=1e300"], ["noise.level must be >= 0", "at most 10000", "got 1e+300"]),  # was: an
    # overflow inside the noise stage blamed on the data ("rescale the signal")
    (["tasks=[pendulum,pendulum]"], ["tasks: labels must be unique"]),
    (["tasks=[{task:pendulum,label:a},{task:door_pull,label:a}]"], ["tasks: labels must be unique, got ['a', 'a']"]),
    (["launcher=nope"], ["Could not find 'launcher/nope'"]),
    (["+experiment=nope"], ["experiment must be one of"]),
    (["model.sigma2=[1,"], ["the override 'model.sigma2=[1,' cannot be parsed", "quote lists"]),
])
def test_bad_config_is_one_line_before_any_work(monkeypatch, capsys, out, args, needles):
    refused_before_work(monkeypatch, capsys, out, *TINY, *args, needles=needles)


BROKEN_EXPERIMENTS = {
    "not_yaml": ("model: [unclosed\n", ["not_yaml.yaml, line ", "not valid YAML", "fix the file"]),
    "unknown_key": ("model:\n  bogus: 1\n", ["model.bogus: Key 'bogus' not in 'LWLSPIConfig'",
                                            "In 'experiment/unknown_key'"]),
    "wrong_type": ("model:\n  max_iter: many\n", ["model.max_iter: Value 'many'", "could not be converted"]),
    "unknown_task": ("tasks:\n  - {task: nope}\n", ["tasks[].task must be one of"]),
    "bare_override": ("tasks:\n  - {task: pendulum, overrides: [model.gamma]}\n",
                      ["tasks[0].overrides: expected 'key=value', got 'model.gamma'"]),
    "dangling": ("model:\n  gamma: ${nowhere.x}\n", ["model.gamma could not be resolved",
                                                      "Interpolation key 'nowhere.x' not found"]),
}


@pytest.fixture(scope="module")
def broken_conf(tmp_path_factory) -> Path:
    """A copy of conf/ with experiment files of one's own that do not compose."""
    import shutil

    conf = tmp_path_factory.mktemp("conf") / "conf"
    shutil.copytree(config.CONF_DIR, conf)
    for name, (body, _) in BROKEN_EXPERIMENTS.items():
        (conf / "experiment" / f"{name}.yaml").write_text(f"# @package _global_\nexperiment: {name}\n{body}")
    return conf


@pytest.mark.parametrize("name", sorted(BROKEN_EXPERIMENTS))
def test_an_experiment_file_that_does_not_compose_is_one_line(monkeypatch, capsys, out, broken_conf, name):
    """A YAML error in one's own experiment file was a 60-line yaml traceback."""
    monkeypatch.setattr(config, "CONF_DIR", broken_conf)
    refused_before_work(monkeypatch, capsys, out, f"+experiment={name}", needles=BROKEN_EXPERIMENTS[name][1])


@pytest.mark.parametrize("args", [["model.gamma=2"], ["model.sigma2=[1,"], ["-m", "noise.level=0,-1"]])
def test_dry_run_with_a_bad_override_is_one_line_not_a_silent_success(monkeypatch, capsys, out, args):
    """`--dry-run` with a malformed override printed nothing and exited 0."""
    code, _, err = cli(monkeypatch, capsys, "--dry-run", f"paths.out={out}", *TINY, *args)
    one_line(code, err)
    assert not out.exists()


def test_multirun_flag_after_the_overrides_is_understood(monkeypatch, capsys, out):
    """`python -m pipeline paths.out=X -m a=1,2` was an 8-line argparse usage error."""
    refused_before_work(monkeypatch, capsys, out, *TINY, "-m", "noise.level=0,-1", needles=("noise.level must be",))
    code, stdout, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY, "-m", "noise.level=0")
    assert code == 0 and "sweep aggregate:" in stdout and "usage:" not in err, err
    assert R.read_runs(out)["sweep_id"].null_count() == 0



@pytest.mark.parametrize(("args", "needles"), [
    (["model.gamma=0.5,0.6"], ["model.gamma=0.5,0.6 is a sweep: add -m"]),  # was Hydra's 6 lines, exit 1
    (["+experiment=table1,fig3"], ["+experiment=table1,fig3 is a sweep: add -m"]),
    (["hydra.foo=1"], ["hydra.foo: Key 'foo' not in 'HydraConf'"]),
    (["hydra/launcher=nosuch"], ["Could not find 'hydra/launcher/nosuch'"]),
    (["-m", "hydra.job.name=a,b"], ["hydra.job.name=a,b: Hydra's own settings cannot be swept"]),
    (["-m", "noise.level=interval(0,1)"], ["not interval()"]),
    (["--bogus"], ["unrecognized arguments: --bogus"]),
    (["--dry-run", "--cfg", "job"], ["--dry-run cannot be combined with --cfg"]),
    (["--resolve"], ["--resolve goes with --cfg or --help"]),
    # every job of a sweep is checked first: job 0 ran to its end before job 1 failed in fit
    (["-m", "model.gamma_period=0.05,1e15"], ["model.gamma_period must be short enough", "1e+15"]),
    # with Hydra's --config-name the precheck was skipped: a run folder was made first
    (["--config-name", "config", "model.gamma=2"], ["model.gamma must be in [0, 1), got 2.0"]),
    (["-m", "--config-name", "config", "model.gamma=0.5,2"], ["model.gamma must be in [0, 1), got 2.0"]),
    (["model.gamma=2", "-cn", "config"], ["model.gamma must be in [0, 1), got 2.0"]),
    # Hydra's own errors on odd overrides were tracebacks (exit 1)
    (["=5"], ["the command line does not compose: Config group override must be a string or a list"]),
    (["-m", '+hydra.sweeper.params.seed="1,2"'], ["the command line does not compose"]),
    (["task=nosuch "], ["task must be one of", "got 'nosuch'"]),
])
def test_command_lines_hydra_would_refuse_or_run_badly_are_one_line_before_any_work(monkeypatch, capsys, out,
                                                                                     args, needles):
    refused_before_work(monkeypatch, capsys, out, *TINY, *args, needles=needles)


@pytest.mark.parametrize("args", [
    ["task= door_push"], ['task="door_push"'], ["+experiment=[sens_pendulum_clip]"],  # values as Hydra reads them
    ["hydra.mode=RunMode.MULTIRUN", "seed=1,2"],  # Hydra's enum spelling of the mode
    ["-m", "seed=1,2", "launcher=joblib", "hydra.launcher.n_jobs=${oc.env:LWLSPI_TEST_NJ}"],  # resolved by Hydra
])
def test_command_lines_hydra_runs_pass_the_precheck(monkeypatch, capsys, out, args):
    """The precheck read the raw text: quotes, spaces, option lists, RunMode.MULTIRUN and
    interpolations that Hydra takes were refused."""
    monkeypatch.setenv("LWLSPI_TEST_NJ", "2")
    code, stdout, err = cli(monkeypatch, capsys, "--dry-run", f"paths.out={out}", *TINY, *args)
    assert code == 0 and "nothing was run" in stdout, err
    assert not out.exists()


def test_a_quoted_run_dir_under_paths_out_is_taken_as_hydra_reads_it(monkeypatch, capsys, out):
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY, f'hydra.run.dir="{out}/a b"')
    assert code == 0, err
    assert (out / "a b" / "summary.json").is_file()


def test_an_experiment_that_sets_multirun_is_checked_as_a_sweep(monkeypatch, capsys, tmp_path, out):
    """hydra.mode: MULTIRUN in one's own experiment: its sweep's jobs are checked before any runs
    (job 0 ran to its end, then job 1 failed, and no aggregate was written)."""
    mine = tmp_path / "mine"
    (mine / "experiment").mkdir(parents=True)
    (mine / "experiment" / "mm.yaml").write_text("# @package _global_\nexperiment: mm\nhydra:\n  mode: MULTIRUN\n"
                                                 "  sweeper:\n    params:\n      model.gamma: 0.5,1.2\n")
    refused_before_work(monkeypatch, capsys, out, *TINY, "-cd", str(mine), "+experiment=mm",
                        needles=("model.gamma must be in [0, 1), got 1.2",))
    code, stdout, err = cli(monkeypatch, capsys, "--dry-run", "-cd", str(mine), f"paths.out={out}", *TINY,
                            "+experiment=mm", "model.gamma=0.5,0.6")
    assert code == 0 and "(2 job(s)" in stdout, err


def test_a_primary_config_of_config_dir_is_found(monkeypatch, capsys, tmp_path, out):
    """-cd DIR -cn NAME with NAME.yaml in DIR (on top of conf/config.yaml): Hydra runs it; the
    precheck said "Cannot find primary config"."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "mine.yaml").write_text("defaults:\n  - config\n  - _self_\ntrials: 1\n")
    code, stdout, err = cli(monkeypatch, capsys, "--dry-run", "-cd", str(mine), "-cn", "mine", f"paths.out={out}",
                            "data.n_samples=400", "eval.duration=1.0")
    assert code == 0 and "(1 job(s)" in stdout, err


def test_hydra_s_own_commands_are_left_to_hydra(monkeypatch, capsys, out):
    """--cfg prints the config and runs nothing (and checks nothing: it is Hydra's)."""
    code, stdout, err = cli(monkeypatch, capsys, "--cfg", "job", f"paths.out={out}", "trials=3")
    assert code == 0 and "trials: 3" in stdout and not err, err
    assert not out.exists()


def test_the_precheck_reads_the_configs_of_config_dir(monkeypatch, capsys, tmp_path, out):
    """-cd adds a folder of one's own experiments, searched after conf/: the precheck composes with it."""
    mine = tmp_path / "mine" / "experiment"
    mine.mkdir(parents=True)
    (mine / "mine.yaml").write_text("# @package _global_\nexperiment: mine\ntrials: 1\n")
    refused_before_work(monkeypatch, capsys, out, "+experiment=mine", needles=("experiment must be one of",))
    code, stdout, err = cli(monkeypatch, capsys, "--dry-run", "-cd", str(tmp_path / "mine"), f"paths.out={out}",
                            "+experiment=mine", "data.n_samples=400", "eval.duration=1.0")
    assert code == 0 and "(1 job(s); nothing was run)" in stdout and "trials                 0       1" in stdout, err
    refused_before_work(monkeypatch, capsys, out, "-cd", str(tmp_path / "mine"), "+experiment=mine", "+trails=2",
                        needles=("trails is not a key of the config",))


@pytest.mark.parametrize("args", [["data.mcap=1"], ["data.mcap=abc"]])
def test_a_scalar_data_mcap_is_one_line(monkeypatch, capsys, out, files, args):
    """AttributeError: 'int' object has no attribute 'keys', a traceback."""
    for path in (files["good"], SAMPLE_MCAP):
        refused_before_work(monkeypatch, capsys, out, *FIT, f"data.path={path}", *args,
                            needles=("data.mcap must be a mapping of MCAP import arguments",))


def test_a_gamma_period_too_long_for_an_mcap_s_sample_period_is_a_user_error(monkeypatch, capsys, out, files):
    """The file's sample period is known before any stage (a .parquet; an .mcap with a grid), or
    right after the import: then the run stops there, as for a wrong width, not with 'this is a
    bug in lwlspi' from the fit stage."""
    refused_before_work(monkeypatch, capsys, out, *FIT, f"data.path={files['good']}", "model.gamma_period=1e20",
                        needles=("model.gamma_period must be short enough", "(0.05 s / 1e+20 s)"))
    refused_before_work(monkeypatch, capsys, out, *FIT, f"data.path={SAMPLE_MCAP}", "model.gamma_period=1e20",
                        "+data.mcap.sample_period=0.025", needles=("(0.025 s / 1e+20 s)",))
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *FIT, f"data.path={SAMPLE_MCAP}",
                       "model.gamma_period=1e20")
    one_line(code, err, "model.gamma_period must be short enough", "error.json")
    failed_run(out)
    assert not (out / ".cache" / "fit").exists()


# =============================================================================================
# During the stages: disk full, read-only disk, bugs, HYDRA_FULL_ERROR
# =============================================================================================


def _fail_save(monkeypatch, code: int):
    def save(self, path, *args, **kwargs):
        raise OSError(code, os.strerror(code), str(path))
    monkeypatch.setattr(lwlspi.LWLSPI, "save", save)


@pytest.mark.parametrize(("code", "needle"), [(errno.ENOSPC, "the disk is full"),
                                              (errno.EROFS, "the file system is read-only")])
def test_a_full_or_read_only_disk_during_a_stage(monkeypatch, capsys, out, code, needle):
    _fail_save(monkeypatch, code)
    rc, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY)
    name = errno.errorcode[code]
    one_line(rc, err, f"{name} (", "policy.npz", needle, "error.json")
    doc, row = failed_run(out)
    assert doc["message"].endswith(f"({name})") and f"({name})" in row["error"]
    # the cache kept the stages before fit, and nothing half-written
    assert (out / ".cache" / "noise").is_dir() and not any((out / ".cache" / "fit" / ".tmp").iterdir())


@pytest.mark.parametrize("error", [
    "polars.exceptions.ComputeError('parquet: File out of specification: underlying IO error: No space left on device (os error 28)')",
    "OSError('1620 requested and 1008 written')"])  # numpy's np.save to a full disk: no errno
def test_a_full_disk_reported_in_a_library_s_own_words_is_enospc(monkeypatch, capsys, out, error):
    """polars and numpy report a full disk without an OSError errno; it was "a bug in lwlspi"
    with a traceback. It is the ENOSPC line, exit 2."""
    import polars

    def save(self, path):
        raise eval(error, {"polars": polars})
    monkeypatch.setattr(lwlspi.LWLSPI, "save", save)
    rc, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY)
    one_line(rc, err, "ENOSPC", "the disk is full: free space")
    assert "bug" not in err[0]


def test_a_disk_that_turns_read_only_while_recording_is_still_one_line(monkeypatch, capsys, out):
    """Every write of the run records fails (EROFS): the error line says the failure could not
    be recorded either, and is still one line."""
    def atomic_write(path, write):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
    monkeypatch.setattr(pio, "atomic_write", atomic_write)
    monkeypatch.setattr(records, "write_text", lambda p, t: atomic_write(p, None))
    monkeypatch.setattr(records, "write_json", lambda p, *a, **k: atomic_write(p, None))
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY)
    one_line(code, err, "EROFS (", "config.yaml", "read-only", "the failure could not be recorded (EROFS)")


def test_a_bug_keeps_its_traceback_exits_1_and_says_where_to_report(monkeypatch, capsys, out):
    def fit(self, *args, **kwargs):
        raise RuntimeError("an internal inconsistency")
    monkeypatch.setattr(lwlspi.LWLSPI, "fit", fit)
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY)
    assert code == 1
    assert "Traceback" in err and "RuntimeError: an internal inconsistency" in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"error: {REPORT}") and "error.json" in last
    doc, row = failed_run(out)
    assert doc["type"] == "RuntimeError"
    assert "Traceback" in (run_folder(out) / "pipeline.log").read_text()


def test_a_failed_sweep_job_lets_the_others_run_and_the_sweep_exits_2(monkeypatch, capsys, out):
    """The first job that failed stopped the sweep (and joblib cancelled the rest)."""
    real, calls = lwlspi.LWLSPI.save, []

    def save(self, path, *args, **kwargs):
        calls.append(path)
        if len(calls) == 1:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(self, path, *args, **kwargs)
    monkeypatch.setattr(lwlspi.LWLSPI, "save", save)
    code, _, err = cli(monkeypatch, capsys, "-m", f"paths.out={out}", *TINY, "noise.level=0,0.1")
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 2 and "Traceback" not in err, err
    assert lines[0].startswith("error: ENOSPC (") and "/multirun/" in lines[0]
    assert lines[1].startswith("error: 1 job(s) of the sweep failed") and lines[1].endswith("the other jobs finished")
    runs = R.read_runs(out).sort("run_id")
    assert runs["status"].to_list() == ["failed", "ok"] and runs["param.noise.level"].to_list() == [0.0, 0.1]
    assert len(list((out / "multirun").rglob("aggregate.parquet"))) == 1  # of the finished job


def test_a_sweep_whose_only_job_fails_beside_an_earlier_sweeps_job_says_no_job_finished(monkeypatch, capsys, out):
    """Job folders an earlier, larger sweep left in the same hydra.sweep.dir were counted as this
    sweep's: its one failed job was "1 job(s) failed ...; the other jobs finished"."""
    sweep = out / "sweep"
    base = ["-m", f"paths.out={out}", f"hydra.sweep.dir={sweep}", *TINY]
    assert cli(monkeypatch, capsys, *base, "noise.level=0,0.1")[0] == 0

    def save(self, path, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
    monkeypatch.setattr(lwlspi.LWLSPI, "save", save)
    code, _, err = cli(monkeypatch, capsys, *base, "noise.level=0.05")
    assert code == 2, err
    assert err.strip().splitlines()[-1].endswith("no job finished"), err


def test_a_bug_in_one_sweep_job_lets_the_others_run_and_the_sweep_exits_1(monkeypatch, capsys, out):
    """A bug in one job stopped the whole sweep: the other jobs never ran."""
    real, calls = lwlspi.LWLSPI.fit, []

    def fit(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("an internal inconsistency")
        return real(self, *args, **kwargs)
    monkeypatch.setattr(lwlspi.LWLSPI, "fit", fit)
    code, _, err = cli(monkeypatch, capsys, "-m", f"paths.out={out}", *TINY, "noise.level=0,0.1")
    assert code == 1 and "RuntimeError: an internal inconsistency" in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: 1 job(s) of the sweep failed") and last.endswith("1 of them hit a bug (tracebacks above)")
    runs = R.read_runs(out).sort("run_id")
    assert runs["status"].to_list() == ["failed", "ok"] and runs["param.noise.level"].to_list() == [0.0, 0.1]
    (error,) = (out / "multirun").rglob("error.json")
    assert json.loads(error.read_text())["bug"] is True


def test_hydra_full_error_shows_the_traceback(monkeypatch, capsys, out):
    _fail_save(monkeypatch, errno.ENOSPC)
    monkeypatch.setenv("LWLSPI_TEST_FULL_ERROR", "1")
    with pytest.raises(OSError, match="No space left on device"):
        cli(monkeypatch, capsys, f"paths.out={out}", *TINY)
    failed_run(out)  # recorded all the same


# =============================================================================================
# The cache: damaged entries and folders heal
# =============================================================================================


def _write(names: dict[str, bytes]):
    def compute(tmp: Path) -> list[str]:
        for name, data in names.items():
            (tmp / name).write_bytes(data)
        return list(names)
    return compute


def test_a_manifest_listing_no_files_is_not_trusted(tmp_path):
    """`files: {}` plus a deleted file passed verify(), and the run then read a missing file."""
    cache = Cache(tmp_path)
    entry = cache.get_or_compute("fit", "k" * 64, _write({"policy.npz": b"p", "fit.json": b"{}"}))
    manifest = json.loads((entry.path / "manifest.json").read_text())
    (entry.path / "manifest.json").write_text(json.dumps({**manifest, "files": {}}))
    (entry.path / "policy.npz").unlink()
    assert not verify(entry.path, "k" * 64) and Cache(tmp_path).lookup("fit", "k" * 64) is None
    again = Cache(tmp_path).get_or_compute("fit", "k" * 64, _write({"policy.npz": b"p", "fit.json": b"{}"}))
    assert again.computed and again.file("policy.npz").read_bytes() == b"p"


@pytest.mark.parametrize("damage", ["manifest not JSON", "manifest a list", "file truncated", "entry a file"])
def test_a_corrupt_cache_entry_is_recomputed(tmp_path, damage):
    key = "c" * 64
    entry = Cache(tmp_path).get_or_compute("noise", key, _write({"dataset.parquet": b"0123456789"}))
    if damage == "manifest not JSON":
        (entry.path / "manifest.json").write_text("{not json")
    elif damage == "manifest a list":
        (entry.path / "manifest.json").write_text("[]")
    elif damage == "file truncated":
        (entry.path / "dataset.parquet").write_bytes(b"01234")
    else:
        import shutil

        shutil.rmtree(entry.path)
        entry.path.write_text("not an entry")
    cache = Cache(tmp_path)
    assert cache.lookup("noise", key) is None
    again = cache.get_or_compute("noise", key, _write({"dataset.parquet": b"0123456789"}))
    assert again.computed and again.file("dataset.parquet").read_bytes() == b"0123456789"
    assert not any((tmp_path / "noise" / ".tmp").iterdir())  # nothing left aside


@pytest.mark.parametrize("folder", [".locks", ".tmp", "", "lock"])
def test_a_cache_folder_replaced_by_a_file_heals(tmp_path, caplog, folder):
    """.locks replaced by a file gave a FileExistsError traceback on every later run (and a lock
    file replaced by a folder an IsADirectoryError)."""
    stage = tmp_path / "fit"
    stage.mkdir()
    if folder == "lock":
        (stage / ".locks" / f"{'d' * 64}.lock").mkdir(parents=True)
    else:
        target = stage / folder if folder else stage
        if target.is_dir():
            target.rmdir()
        target.write_text("junk")
    entry = Cache(tmp_path).get_or_compute("fit", "d" * 64, _write({"fit.json": b"{}"}))
    assert entry.computed and (stage / ".locks").is_dir() and (stage / ".tmp").is_dir()
    assert (stage / ".locks" / f"{'d' * 64}.lock").is_file()
    assert ("was a folder, not a lock file" if folder == "lock" else f"{target} was a file, not a folder") in caplog.text


def test_a_damaged_cache_heals_through_the_cli(monkeypatch, capsys, out):
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY)
    assert code == 0, err
    locks = out / ".cache" / "fit" / ".locks"
    import shutil

    shutil.rmtree(locks)
    locks.write_text("")
    for folder in (out / ".cache" / "fit").iterdir():
        if not folder.name.startswith("."):
            shutil.rmtree(folder)
    code, stdout, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY)
    assert code == 0 and "Traceback" not in err, err
    assert "was a file, not a folder" in stdout and locks.is_dir()


# =============================================================================================
# Divergence
# =============================================================================================


def test_a_diverging_fit_is_reported_and_its_policy_is_finite(monkeypatch, capsys, out, files):
    code, stdout, err = cli(monkeypatch, capsys, f"paths.out={out}", "task=from_dataset",
                            f"data.path={files['expanding']}", "model.sigma2=100", "model.w_min=0.5",
                            "model.gamma=0.95", "model.max_iter=2000", "model.evaluation=blended",
                            "eval.holdout_fraction=0")
    assert code == 0, err
    assert "converged: no" in stdout and "warning: DivergenceWarning: LWLSPI diverged at iteration" in stdout
    summary = json.loads((run_folder(out) / "summary.json").read_text())["tasks"][0]
    assert summary["converged"] == 0 and summary["n_iter"] < 2000
    assert any(w.startswith("DivergenceWarning: ") and "keeps iterate" in w for w in summary["warnings"])
    (fit_json,) = (out / ".cache" / "fit").glob("*/fit.json")
    info = json.loads(fit_json.read_text())
    assert info["converged"] is False and any("DivergenceWarning" in w for w in info["warnings"])
    assert all(np.isfinite(h["td_rms"]) for h in info["history"])  # the last finite iterate is kept
    assert all(np.isfinite(h["relative_change"]) for h in info["history"][1:])  # 1: inf, from theta = 0
    model = lwlspi.LWLSPI.load(summary["policy_path"])
    u = model.policy(np.linspace(-5, 5, 101)[:, None])
    assert np.all(np.isfinite(u)) and not model.converged_
    (row,) = R.read_runs(out).iter_rows(named=True)
    assert row["status"] == "ok" and row["converged"] == 0


def test_on_divergence_raise_stops_the_run_with_one_line(monkeypatch, capsys, out, files):
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", "task=from_dataset",
                       f"data.path={files['expanding']}", "model.sigma2=100", "model.w_min=0.5",
                       "model.gamma=0.95", "model.max_iter=2000", "model.evaluation=blended",
                       "eval.holdout_fraction=0", "model.on_divergence=raise")
    one_line(code, err, "diverged at iteration", "td_rms", "error.json")
    doc, _ = failed_run(out)
    assert doc["type"] == "DivergenceError"


# =============================================================================================
# Permissions, kills, one run folder twice
# =============================================================================================


def test_files_are_created_like_ordinary_files_not_0600(monkeypatch, capsys, out):
    old = os.umask(0o002)
    try:
        code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY)
    finally:
        os.umask(old)
    assert code == 0, err
    folder = run_folder(out)
    written = [folder / "summary.json", folder / "metrics.parquet", folder / "provenance.json",
               folder / "config.yaml", out / "runs" / "runs.parquet",
               out / "reports" / "latest" / "pendulum" / "summary.json",
               out / "reports" / "latest" / "pendulum" / "metrics.parquet",
               *(out / "datasets").rglob("*.parquet"), *(folder / "policies").rglob("*.npz")]
    assert len(written) >= 9
    modes = {str(p.relative_to(out)): oct(p.stat().st_mode & 0o777) for p in written}
    assert set(modes.values()) == {"0o664"}, modes
    assert oct(folder.stat().st_mode & 0o777) == "0o775"


@pytest.mark.parametrize(("sig", "said"), [(signal.SIGINT, "interrupted"), (signal.SIGTERM, "terminated (SIGTERM)")])
def test_ctrl_c_or_sigterm_mid_run_is_interrupted_and_the_cache_intact(out, sig, said):
    """SIGINT (Ctrl-C) or SIGTERM (a scheduler's time limit) while the fit stage writes: one
    line, exit 128 + the signal, error.json and a row with status interrupted, no half entry;
    the same command then computes only what was missing. Before: SIGINT gave a 40-line
    traceback, SIGTERM no record at all."""
    env = pipeline_env(LWLSPI_CACHE_PAUSE_STAGE="fit")
    cmd = [sys.executable, "-m", "pipeline", f"paths.out={out}", *TINY]
    proc = subprocess.Popen(cmd, cwd=PROJECT_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (out / ".cache" / ".paused-fit").exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.1)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{said} (run folder ") and "Traceback" not in err
    folder = run_folder(out)
    assert json.loads((folder / "error.json").read_text())["status"] == "interrupted"
    assert R.read_runs(out)["status"].to_list() == ["interrupted"]
    fit = out / ".cache" / "fit"
    assert [p.name for p in fit.iterdir() if not p.name.startswith(".")] == []
    assert not any((fit / ".tmp").iterdir())
    assert all(verify(e) for s in ("generate", "noise") for e in (out / ".cache" / s).iterdir()
               if not e.name.startswith("."))
    (out / ".cache" / ".paused-fit").unlink()
    if sig == signal.SIGTERM:
        return
    again = subprocess.run(cmd, cwd=PROJECT_ROOT, env=pipeline_env(), capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    assert "3 stage(s) computed, 2 from the cache" in again.stdout


def test_one_run_folder_written_twice_keeps_one_outcome(monkeypatch, capsys, out):
    """A failed run, then a good one in the same folder (hydra.run.dir): error.json goes, one row, ok."""
    same = f"hydra.run.dir={out}/outputs/same"
    with monkeypatch.context() as m:
        _fail_save(m, errno.ENOSPC)
        code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY, same)
    assert code == 2
    failed_run(out)
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY, same)
    assert code == 0, err
    folder = out / "outputs" / "same"
    assert not (folder / "error.json").exists() and (folder / "summary.json").is_file()
    assert R.read_runs(out)["status"].to_list() == ["ok"]
    assert R.rebuild(out)[0]["status"].to_list() == ["ok"]
    assert pl.read_parquet(folder / "metrics.parquet").height == 1
    # and failing again in that folder leaves no stale metrics beside error.json
    with monkeypatch.context() as m:
        _fail_save(m, errno.ENOSPC)
        cli(monkeypatch, capsys, f"paths.out={out}", *TINY, same, "seed=1")
    failed_run(out)
    assert Paths.under(out).run_table.is_file()


@pytest.mark.parametrize("state, code, said", [
    ("INTERRUPTED", 130, "interrupted: the cache keeps every finished stage"),
    ("TIMEOUT", 2, "a job of the sweep ended without a result (Job 7 (task: 0) with path"),
])
def test_a_submitit_job_without_a_result_is_one_line(monkeypatch, capsys, state, code, said):
    """submitit raises UncompletedJobError after Ctrl-C reached the jobs (INTERRUPTED) or when a
    job hit a limit (TIMEOUT): the stopped line with 130, or one error line with 2, never its
    traceback."""
    UncompletedJobError = type("UncompletedJobError", (RuntimeError,), {})

    def launch():
        raise UncompletedJobError(f"Job 7 (task: 0) with path /x/7_0_log.out\nhas not produced any "
                                  f"output (state: {state})")

    monkeypatch.setattr(entry, "_cli", launch)
    got, _, err = cli(monkeypatch, capsys)
    assert got == code and said in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_a_run_cut_off_while_it_is_recorded_leaves_the_latest_report_whole(monkeypatch, capsys, out):
    """Ctrl-C after reports/latest/<task>/summary.json was replaced, before the run's row: the
    latest report named the interrupted run (whose summary.json was removed) beside the earlier
    run's metrics. Now the pair is swapped in whole and put back when the run fails."""
    import pipeline.runs as runs

    assert cli(monkeypatch, capsys, f"paths.out={out}", *TINY)[0] == 0
    latest = out / "reports" / "latest" / "pendulum"
    before = {f.name: f.read_bytes() for f in latest.iterdir()}
    assert set(before) == {"summary.json", "metrics.parquet"}

    def cut(paths, rows):
        assert json.loads((latest / "summary.json").read_text())["run_id"] == rows[0]["run_id"]  # swapped in
        raise KeyboardInterrupt
    monkeypatch.setattr(runs, "append_runs", cut)
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY, "seed=5")
    assert code == 130, err
    assert {f.name: f.read_bytes() for f in latest.iterdir()} == before
    assert not [p for p in latest.parent.iterdir() if p.name.startswith(".")]


def test_two_runs_recording_at_once_take_turns_at_the_latest_report(monkeypatch, tmp_path):
    """Two runs finishing at once on one paths.out: one removed the other's half-written pair as
    "a writer killed mid-swap", or renamed its pair over the other's, and failed (seen in CI as
    exit 1 of one of two concurrent runs). Now the swap and the row are taken in turns under a
    lock: both succeed, and the latest pair is whole, of the run that recorded last."""
    import threading

    import pipeline.runs as runs
    from pipeline.paths import Paths

    paths = Paths.under(tmp_path)
    report = paths.report_dir("pendulum")
    order, errors = [], []

    def slow(paths, rows):
        time.sleep(0.3)  # the other writer comes in here
        order.append(rows[0]["run_id"])
    monkeypatch.setattr(runs, "append_runs", slow)

    def record(i):
        try:
            trials = pl.DataFrame({"trial": [0], "run": [i]})
            records._latest_and_row(paths, report, {"run_id": f"r{i}"}, trials, [{"run_id": f"r{i}"}])
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)
    threads = [threading.Thread(target=record, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(order) == 2
    last = int(order[-1][1:])
    assert json.loads((report / "summary.json").read_text())["run_id"] == f"r{last}"
    assert pl.read_parquet(report / "metrics.parquet")["run"].to_list() == [last]
    assert not [p for p in report.parent.iterdir() if p.name.startswith(".")]


def test_a_run_log_that_cannot_be_written_prints_no_logging_traceback(monkeypatch, capsys, out):
    """pipeline.log on a full disk: logging printed its own "--- Logging error ---" traceback
    for every line it could not write; the run's outcome is what the console says."""
    import logging

    def full(self):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(logging.FileHandler, "flush", full)
    monkeypatch.setattr(logging, "raiseExceptions", True)  # Python's default; the CLI turns it off
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY)
    assert code == 0 and "Logging error" not in err, err


def test_what_the_reader_assumed_of_a_plain_file_is_in_the_run_s_log(out, files, tmp_path):
    """A plain Parquet file's DatasetWarning (the sample period behind the discount, the bounds)
    went to the console only; it is in the run's pipeline.log too, and still said once."""
    table = pq.read_table(files["good"])
    plain = tmp_path / "plain.parquet"
    pq.write_table(table.replace_schema_metadata(None), plain)
    proc = subprocess.run([sys.executable, "-m", "pipeline", f"paths.out={out}", *FIT, f"data.path={plain}"],
                          cwd=PROJECT_ROOT, capture_output=True, text=True, env=pipeline_env(), timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.count("DatasetWarning: ") == 1 and "assumed sample_period" in proc.stderr, proc.stderr
    (log,) = out.glob("outputs/*/*/pipeline.log")
    assert log.read_text().count("DatasetWarning: ") == 1 and "assumed sample_period" in log.read_text()


def test_a_slurm_job_s_time_limit_is_one_line_with_the_fix(monkeypatch, capsys, out):
    """Inside a Slurm job, submitit raises UncompletedJobError ("timed-out") at the time limit:
    it was recorded and reported as "a bug in lwlspi"; it is the time limit, with the fix."""
    from submitit.core.utils import FailedJobError

    from pipeline import slurm

    UncompletedJobError = type("UncompletedJobError", (RuntimeError,), {})

    def save(self, path):
        raise UncompletedJobError("Job not requeued because: timed-out too many times.")
    monkeypatch.setattr(lwlspi.LWLSPI, "save", save)
    rc, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *TINY)
    one_line(rc, err, "the Slurm job reached its time limit: raise hydra.launcher.timeout_min")
    doc, _ = failed_run(out)
    assert doc["bug"] is False
    # the launching side: the job's exception comes back as a FailedJobError with its traceback
    text = ("Job (task=0) failed during processing with trace:\n----------------------\nTraceback (most "
            "recent call last):\n  File \"x.py\", line 1, in f\nsubmitit.core.utils.UncompletedJobError: Job not "
            "requeued because: timed-out too many times.\n")
    line, code = slurm.explain(FailedJobError(text), "/s/.submitit/%j")
    assert code == 2 and "reached its time limit; the jobs' logs: /s/.submitit" in line
    assert "raise hydra.launcher.timeout_min" in line
