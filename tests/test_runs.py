"""The run table (pipeline.runs): one schema whatever wrote the rows, rows rebuilt from the run
folders, a damaged table healed, failed and interrupted runs, a full disk, the query and
plot commands, `show`, file modes, and the MLflow export read back with MLflow's own client."""

import errno
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from conftest import PROJECT_ROOT, pipeline_env, run_pipeline
from helpers import run_and_sweep

from pipeline import config, records, run_experiment
from pipeline import runs as R
from pipeline.paths import Paths

TINY = ["trials=2", "data.n_samples=400", "eval.duration=1.0", "model.max_iter=2"]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """A paths.out with one single run and a two-job sweep of the real pipeline (basic launcher)."""
    return run_and_sweep(tmp_path_factory.mktemp("runs") / "out", TINY, "noise.level=0,0.1")


@pytest.fixture
def out(recorded, tmp_path) -> Path:
    """A private copy of `recorded` to damage."""
    copy = tmp_path / "out"
    shutil.copytree(recorded, copy, symlinks=True)
    _relocate(copy, recorded)
    return copy


def _relocate(copy: Path, original: Path) -> None:
    """Point the copied records (run_dir fields) at the copy."""
    for name in ("summary.json", "provenance.json"):
        for f in copy.rglob(name):
            stat = f.stat()
            f.write_text(f.read_text().replace(str(original), str(copy)))
            os.utime(f, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # the run's end time stays
    table = Paths.under(copy).run_table
    frame = pl.read_parquet(table)
    frame = frame.with_columns(pl.col(c).str.replace_all(str(original), str(copy), literal=True)
                               for c in ("run_dir", "overrides"))
    frame.write_parquet(table)


def _sweep(out: Path) -> str:
    (folder,) = out.glob("multirun/*/*")
    return folder.relative_to(out).as_posix()


def _cli(out: Path, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.runs", *args, "--out", str(out)], cwd=PROJECT_ROOT,
                          capture_output=True, text=True, env=pipeline_env(), timeout=120)


def _without_time(frame: pl.DataFrame) -> pl.DataFrame:
    return frame.drop("duration_s").sort("run_id", "label")


# =============================================================================================
# Rows and types
# =============================================================================================


def test_rows_of_a_run_and_a_sweep(recorded):
    runs = R.read_runs(recorded)
    assert runs.schema == {**R.SCHEMA, **{c: runs.schema[c] for c in runs.columns if c.startswith(R.PARAM)}}
    assert list(runs.columns[:len(R.SCHEMA)]) == list(R.SCHEMA)
    single, *jobs = runs.sort("run_id", descending=True).iter_rows(named=True)  # outputs/ after multirun/
    assert single["run_id"].startswith("outputs/") and single["sweep_id"] is None
    sweep = _sweep(recorded)
    assert [j["sweep_id"] for j in jobs] == [sweep, sweep]
    assert sorted(j["param.noise.level"] for j in jobs) == [0.0, 0.1]
    assert set(runs["status"]) == {"ok"} and runs["error"].null_count() == len(runs)
    assert runs.schema["param.noise.level"] == pl.Float64 and runs.schema["param.trials"] == pl.Int64
    assert runs.schema["param.eval.duration"] == pl.Float64 and runs["param.trials"].to_list() == [2, 2, 2]
    assert "param.paths.out" not in runs.columns and "param.hydra.mode" not in runs.columns
    assert all(0 < d < 120 for d in runs["duration_s"]) and runs["git_revision"].null_count() == 0
    assert runs["trials"].to_list() == [2, 2, 2] and runs["cost_mean"].null_count() == 0


def test_the_same_config_gives_the_same_metrics_bytes_and_config_hash(recorded):
    """The single run (noise.level left at its default 0.0) and the sweep's noise.level=0 job
    are one config: metrics.parquet is the same bytes (its policy and evaluation columns are
    relative to the run folder, not absolute paths with a time stamp) and config_hash is equal
    (0 and 0.0 hash alike). Before: the paths differed and so did the hashes."""
    runs = R.read_runs(recorded)
    single = runs.filter(pl.col("sweep_id").is_null()).row(0, named=True)
    zero = runs.filter(pl.col("param.noise.level") == 0.0).row(0, named=True)
    tenth = runs.filter(pl.col("param.noise.level") == 0.1).row(0, named=True)
    a, b = (recorded / r["run_id"] / "metrics.parquet" for r in (single, zero))
    assert a.read_bytes() == b.read_bytes()
    metrics = pl.read_parquet(a)
    assert metrics["policy"].to_list() == ["policies/pendulum/trial0.npz", "policies/pendulum/trial1.npz"]
    assert metrics["evaluation"].to_list() == ["rollouts/pendulum/trial0", "rollouts/pendulum/trial1"]
    assert all((recorded / single["run_id"] / p).exists() for p in metrics["policy"].to_list()
               + metrics["evaluation"].to_list())
    assert (recorded / "reports" / "latest" / "pendulum" / "metrics.parquet").read_bytes() == a.read_bytes()
    assert single["config_hash"] == zero["config_hash"] != tenth["config_hash"]


def test_provenance_records_the_command_line_as_typed(recorded, out):
    """argv held `+hydra.callbacks.lwlspi_sweep._target_=...`, which `python -m pipeline` adds
    (and the flags moved first), so replaying it failed; it is what the user typed, in the
    sweep's jobs too, and replays."""
    def argv(pattern):
        (prov,) = [json.loads(p.read_text()) for p in recorded.glob(pattern)]
        return prov["argv"][1:]

    assert argv("outputs/*/*/provenance.json") == [f"paths.out={recorded}", *TINY]
    sweep = [argv(f"{_sweep(recorded)}/{i}/provenance.json") for i in (0, 1)]
    assert sweep[0] == sweep[1] == ["-m", f"paths.out={recorded}", *TINY, "noise.level=0,0.1"]
    again = [a.replace(str(recorded), str(out)) for a in argv("outputs/*/*/provenance.json")]
    proc = subprocess.run([sys.executable, "-m", "pipeline", *again], cwd=PROJECT_ROOT, capture_output=True,
                          text=True, env=pipeline_env(), timeout=240)
    assert proc.returncode == 0, proc.stderr


def test_config_hash_compares_numbers_by_value():
    """eval.duration=1 and 1.0, noise.level=0 and the default 0.0: one hash (the stages' cache
    keys are the same); another value, another hash. Booleans are not numbers, and ints a
    float cannot hold stay apart."""
    def h(*overrides):
        return records.config_hash(config.compose(["trials=2", *overrides]))
    assert h("eval.duration=1") == h("eval.duration=1.0") and h("eval.duration=10") == h()  # default 10.0
    assert h("noise.level=0") == h("noise.level=0.0") == h()
    assert h("noise.level=0.1") != h() and h("eval.duration=1.5") != h("eval.duration=1")
    assert records.same_numbers({"a": True, "b": [1, 2.5], "c": {"d": 0}}) == {"a": True, "b": [1.0, 2.5],
                                                                                 "c": {"d": 0.0}}
    big = 2**60 + 1
    assert records.same_numbers(big) == big and records.same_numbers(big) != records.same_numbers(big - 1)


def test_config_hash_holds_the_kernels(monkeypatch):
    """Pinned and unpinned kernels (LWLSPI_PIN_KERNELS=0) give other results for one config, so
    they give other hashes, as the stage keys do (equal hashes hid different results)."""
    from pipeline import cache

    cfg = config.compose(["trials=2"])
    here = records.config_hash(cfg)
    assert records.config_hash(cfg) == here
    monkeypatch.setattr(cache, "_KERNELS", [cache.kernels() + " (other kernels)"])
    assert records.config_hash(cfg) != here


def test_a_rebuild_from_the_run_folders_gives_the_same_table(out):
    table = Paths.under(out).run_table
    before = pl.read_parquet(table)
    scanned = R.scan(out)
    assert _without_time(scanned).equals(_without_time(before))
    assert np.allclose(scanned.sort("run_id")["duration_s"], before.sort("run_id")["duration_s"], atol=0.5)
    proc = _cli(out, "rebuild")
    assert proc.returncode == 0, proc.stderr
    assert "3 row(s) from 3 run folder(s) (3 ok)" in proc.stdout
    (bak,) = table.parent.glob("runs.parquet.bak-*")
    assert pl.read_parquet(bak).equals(before)
    assert _without_time(pl.read_parquet(table)).equals(_without_time(before))


def test_types_do_not_depend_on_the_values_python_types(tmp_path):
    paths = Paths.under(tmp_path)
    summary = {"run_id": "outputs/a", "overrides": ["trials=3", "noise.level=0", "model.tol=1e-6",
                                                   "eval.per_iteration=true", "model.sigma2=[1,2]", "name=x y",
                                                   "+experiment=table1", "~model.u_min", "paths.out=/p"],
               "tasks": [{"label": "a", "task": "pendulum", "trials": 3, "cost_mean": 1.0, "converged": 2}]}
    numpy_summary = json.loads(json.dumps(summary))
    numpy_summary["tasks"][0].update(trials=np.int32(3), cost_mean=np.float32(1.0), converged=np.int64(2),
                                     cost_sd=float("nan"))
    a = R.to_frame(R.table_rows(summary, None, tmp_path / "outputs" / "a", tmp_path))
    b = R.to_frame(R.table_rows(numpy_summary, None, tmp_path / "outputs" / "a", tmp_path))
    assert a.schema == b.schema and a.equals(b)
    row = a.row(0, named=True)
    assert row["param.noise.level"] == 0.0 and a.schema["param.noise.level"] == pl.Float64
    assert row["param.model.tol"] == 1e-6 and a.schema["param.trials"] == pl.Int64
    assert row["param.eval.per_iteration"] is True and row["param.model.sigma2"] == "[1, 2]"
    assert row["param.name"] == "x y" and row["param.experiment"] == "table1"
    assert "param.model.u_min" not in a.columns and "param.paths.out" not in a.columns
    # an older table (trials Int32, no status): cast to the schema, its rows ok
    old = a.drop("status", "error", "sweep_id", "duration_s").with_columns(pl.col("trials").cast(pl.Int32),
                                                                          pl.lit("outputs/old").alias("run_id"))
    paths.runs.mkdir(parents=True)
    old.write_parquet(paths.run_table)
    R.append_runs(paths, R.table_rows(summary, None, tmp_path / "outputs" / "a", tmp_path))
    both = R.read_runs(tmp_path)
    assert both["status"].to_list() == ["ok", "ok"] and both.schema["trials"] == pl.Int64
    # a param numeric in one run and text in another: text
    R.append_runs(paths, R.table_rows({**summary, "run_id": "outputs/b", "overrides": ["noise.level=high"]},
                                      None, tmp_path / "outputs" / "b", tmp_path))
    assert R.read_runs(tmp_path)["param.noise.level"].to_list() == ["0.0", "0.0", "high"]


def test_the_same_run_again_replaces_its_rows(tmp_path):
    paths = Paths.under(tmp_path)
    summary = {"run_id": "outputs/a", "overrides": [], "tasks": [{"label": "a", "task": "pendulum", "trials": 1}]}
    R.append_runs(paths, R.table_rows(summary, None, tmp_path / "outputs" / "a", tmp_path))
    summary["tasks"][0]["trials"] = 2
    R.append_runs(paths, R.table_rows(summary, None, tmp_path / "outputs" / "a", tmp_path))
    assert R.read_runs(tmp_path)["trials"].to_list() == [2]


@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_every_launcher_gives_the_same_types(recorded, tmp_path, launcher):
    other = tmp_path / launcher
    run_pipeline(other, *TINY, "noise.level=0,0.1", f"launcher={launcher}", multirun=True)
    basic = R.read_runs(recorded).filter(pl.col("sweep_id").is_not_null())
    runs = R.read_runs(other)
    assert runs.drop("param.launcher").schema == basic.schema
    assert runs.schema["param.launcher"] == pl.Utf8 and set(runs["param.launcher"]) == {launcher}
    assert runs["sweep_id"].n_unique() == 1 and runs["sweep_id"][0].startswith("multirun/")
    assert (runs.sort("param.noise.level")["cost_mean"].to_list()
            == basic.sort("param.noise.level")["cost_mean"].to_list())
    assert _without_time(R.scan(other)).equals(_without_time(runs))  # and the rebuild agrees


# =============================================================================================
# Damage, failures, full disks
# =============================================================================================


def _new_run(out: Path, name: str, *extra) -> Path:
    overrides = [f"paths.out={out}", *TINY, *extra]
    run_dir = out / "outputs" / "later" / name
    run_experiment(config.compose(overrides), run_dir=run_dir, overrides=overrides)
    return run_dir


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage", "not a run table"])
def test_a_damaged_table_is_moved_aside_and_rebuilt_by_the_next_run(out, damage, capsys):
    table = Paths.under(out).run_table
    good = table.read_bytes()
    before = pl.read_parquet(table)
    if damage == "empty":
        table.write_bytes(b"")
    elif damage == "truncated":
        table.write_bytes(good[: len(good) // 2])
    elif damage == "garbage":
        table.write_bytes(b"not parquet at all\n" * 50)
    else:
        pl.DataFrame({"x": [1, 2]}).write_parquet(table)
    damaged = table.read_bytes()
    run_dir = _new_run(out, "after-damage")
    err = capsys.readouterr().err.strip().splitlines()
    warnings = [ln for ln in err if "run table" in ln]
    assert len(warnings) == 1 and warnings[0].startswith("warning: the run table") and "damaged" in warnings[0]
    (aside,) = table.parent.glob("runs.parquet.corrupt-*")
    assert aside.read_bytes() == damaged
    runs = R.read_runs(out)
    assert len(runs) == 4 and runs["run_id"].n_unique() == 4
    assert set(runs["run_id"]) == set(before["run_id"]) | {run_dir.relative_to(out).as_posix()}
    old = runs.filter(pl.col("run_id").is_in(before["run_id"].implode()))
    assert _without_time(old).equals(_without_time(before))


def test_reading_a_damaged_table_heals_it(out):
    table = Paths.under(out).run_table
    table.write_bytes(b"")
    proc = _cli(out, "--format", "csv", "--columns", "run_id,status")
    assert proc.returncode == 0
    assert len(pl.read_csv(proc.stdout.encode())) == 3
    assert proc.stderr.count("\n") == 1 and "kept aside as runs.parquet.corrupt-" in proc.stderr
    assert len(pl.read_parquet(table)) == 3


def test_a_failed_run_gets_a_row_and_an_error_json(out):
    paths = Paths.under(out)
    run_dir = out / "outputs" / "later" / "failed"
    run_dir.mkdir(parents=True)
    overrides = [f"paths.out={out}", "trials=2", "noise.level=0.3"]
    cfg = config.compose(overrides)
    err = OSError(errno.ENOSPC, "No space left on device")
    target = records.record_failure(run_dir, paths, overrides, err)
    doc = json.loads(target.read_text())
    assert target == run_dir / "error.json" and doc["status"] == "failed" and doc["type"] == "OSError"
    assert doc["message"] == "[Errno 28] No space left on device (ENOSPC)" and doc["overrides"] == overrides
    runs = R.read_runs(out)
    (row,) = runs.filter(pl.col("status") == "failed").iter_rows(named=True)
    assert row["error"] == "OSError: [Errno 28] No space left on device (ENOSPC)"
    assert row["run_id"] == "outputs/later/failed" and row["param.noise.level"] == 0.3 and row["cost_mean"] is None
    # with the config: the task and its hash; a multi-line message keeps its first line
    second = out / "outputs" / "later" / "failed2"
    records.record_failure(second, paths, cfg, ValueError("bad value\nsecond line"))
    (row2,) = R.read_runs(out).filter(pl.col("run_id") == "outputs/later/failed2").iter_rows(named=True)
    assert row2["error"] == "ValueError: bad value" and row2["label"] == "pendulum" and row2["config_hash"]
    assert "status: failed - ValueError: bad value" in R.show(second)
    with pytest.raises(ValueError, match="status must be one of failed, interrupted"):
        records.record_failure(second, paths, cfg, "x", status="ok")
    # the rebuild finds them again
    rebuilt, _ = R.rebuild(out)
    failed = rebuilt.filter(pl.col("status") == "failed").sort("run_id")
    assert failed["error"].to_list() == ["OSError: [Errno 28] No space left on device (ENOSPC)",
                                         "ValueError: bad value"]


def test_a_run_folder_without_summary_or_error_is_interrupted(out):
    (job,) = [p for p in out.glob("multirun/*/*/1")]
    (job / "summary.json").unlink()
    rebuilt, _ = R.rebuild(out)
    (row,) = rebuilt.filter(pl.col("status") == "interrupted").iter_rows(named=True)
    assert row["run_id"].endswith("/1") and row["param.noise.level"] == 0.1 and row["cost_mean"] is None
    assert row["label"] == row["task"] == "pendulum" and row["sweep_id"] == _sweep(out)
    # a job killed before its provenance: only Hydra's .hydra/ and the log
    (job / "provenance.json").unlink()
    rebuilt, _ = R.rebuild(out)
    assert rebuilt.filter(pl.col("status") == "interrupted")["run_id"].to_list() == [row["run_id"]]


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_a_full_or_read_only_disk_leaves_the_old_table(out, monkeypatch, code):
    paths = Paths.under(out)
    table = paths.run_table
    good = table.read_bytes()

    def full(self, *args, **kwargs):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(pl.DataFrame, "write_parquet", full)
    summary = {"run_id": "outputs/x", "overrides": [], "tasks": [{"label": "x", "task": "pendulum"}]}
    with pytest.raises(R.RunTableError, match=errno.errorcode[code]) as caught:
        R.append_runs(paths, R.table_rows(summary, None, out / "outputs" / "x", out))
    assert caught.value.errno == code and "rebuild" in str(caught.value)
    assert table.read_bytes() == good
    assert sorted(p.name for p in table.parent.iterdir()) == [".latest.lock", ".runs.lock", "runs.parquet"]


@pytest.mark.parametrize("failure", ["OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))",
                                     "pl.exceptions.ComputeError('parquet: underlying IO error: No space left on device (os error 28)')"])
def test_a_rebuild_on_a_full_disk_leaves_the_table_and_a_copy(out, monkeypatch, failure):
    """rebuild moved the table aside before writing the new one: on a full disk it left no
    runs.parquet, and polars' words for the error were a traceback. Now the old table stays,
    a copy of it is kept beside it, and the error is the RunTableError naming ENOSPC."""
    from pipeline import io as pio

    paths = Paths.under(out)
    good = paths.run_table.read_bytes()

    def full(path, data):
        raise eval(failure)
    monkeypatch.setattr(pio, "write_bytes", full)
    with pytest.raises(R.RunTableError, match="ENOSPC") as caught:
        R.rebuild(out)
    assert caught.value.errno == errno.ENOSPC and "the old table is unchanged" in str(caught.value)
    assert paths.run_table.read_bytes() == good
    (kept,) = paths.runs.glob("runs.parquet.bak-*")
    assert kept.read_bytes() == good


def test_a_writer_killed_mid_write_leaves_the_old_table_and_a_temp_file_the_next_write_removes(out):
    paths = Paths.under(out)
    good = paths.run_table.read_bytes()
    code = ("import os, sys, polars as pl; from pipeline import runs as R; from pipeline.paths import Paths\n"
            "os.fsync = lambda fd: os.kill(os.getpid(), 9)\n"  # killed after the write, before the rename
            "R.append_runs(Paths.under(sys.argv[1]), [{'run_id': 'outputs/killed', 'label': 'x'}])")
    proc = subprocess.run([sys.executable, "-c", code, str(out)], cwd=PROJECT_ROOT, env=pipeline_env(), timeout=60)
    assert proc.returncode == -9
    (tmp,) = paths.runs.glob(".runs.parquet.*.tmp")
    assert paths.run_table.read_bytes() == good and tmp.read_bytes()[:4] == b"PAR1"
    assert len(R.read_runs(out)) == 3
    _new_run(out, "after-kill")
    assert list(paths.runs.glob(".runs.parquet.*.tmp")) == [] and len(R.read_runs(out)) == 4


def test_appends_from_several_processes_lose_no_row(tmp_path):
    code = ("import sys; from pipeline import runs as R; from pipeline.paths import Paths; out = sys.argv[1]; "
            "[R.append_runs(Paths.under(out), [{'run_id': f'outputs/{sys.argv[2]}-{i}', 'label': 'x'}]) "
            "for i in range(5)]")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path), str(k)], cwd=PROJECT_ROOT,
                              env=pipeline_env()) for k in range(4)]
    assert [p.wait(timeout=120) for p in procs] == [0] * 4
    assert R.read_runs(tmp_path)["run_id"].n_unique() == 20


def test_files_are_written_with_the_umask(tmp_path):
    paths = Paths.under(tmp_path)
    summary = {"run_id": "outputs/x", "overrides": [], "tasks": [{"label": "x", "task": "pendulum"}]}
    for mask in (0o022, 0o002):
        old = os.umask(mask)
        try:
            R.append_runs(paths, R.table_rows(summary, None, tmp_path / "outputs" / "x", tmp_path))
            target = records.record_failure(tmp_path / "outputs" / f"f{mask}", paths, [], "boom")
        finally:
            os.umask(old)
        assert paths.run_table.stat().st_mode & 0o777 == 0o666 & ~mask
        assert target.stat().st_mode & 0o777 == 0o666 & ~mask


def _plant_earlier_outputs(run_dir: Path, source: Path) -> None:
    """What an earlier run of another task left in `run_dir` (a from_dataset policy, another
    label's rollouts, per-iteration rows), next to files that are not the pipeline's."""
    (run_dir / "policies").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(next(source.rglob("trial0.npz")), run_dir / "policies" / "from_dataset.npz")
    (run_dir / "rollouts" / "door_pull" / "trial0").mkdir(parents=True, exist_ok=True)
    (run_dir / "rollouts" / "door_pull" / "trial0" / "starts.parquet").write_bytes(b"old")
    (run_dir / "per_iteration.parquet").write_bytes(b"old")
    (run_dir / "error.json").write_text('{"status": "failed"}')
    (run_dir / ".hydra").mkdir(exist_ok=True)
    (run_dir / ".hydra" / "overrides.yaml").write_text("[]\n")
    (run_dir / "pipeline.log").write_text("earlier log\n")
    (run_dir / "notes.txt").write_text("mine\n")


def test_a_run_folder_written_twice_keeps_only_the_later_outcome(out):
    """A run into a folder an earlier run used (the same hydra.run.dir) removes the earlier
    run's outputs first (policies/, rollouts/, metrics, summary, error.json), and a failure
    recorded there removes them too, provenance and config included: only the later outcome
    is left. Hydra's .hydra/, pipeline.log and files that are not the pipeline's stay. Before:
    a pendulum run listed the earlier policies/from_dataset.npz, a failure kept policies/."""
    run_dir = out / "outputs" / "later" / "same"
    _plant_earlier_outputs(run_dir, out / "outputs")
    _new_run(out, "same")
    assert not (run_dir / "policies" / "from_dataset.npz").exists() and not (run_dir / "error.json").exists()
    assert not (run_dir / "rollouts" / "door_pull").exists() and not (run_dir / "per_iteration.parquet").exists()
    assert sorted(p.name for p in (run_dir / "policies").iterdir()) == ["pendulum"]
    assert list(R.policy_files(run_dir)) == ["pendulum"]
    assert (run_dir / "notes.txt").read_text() == "mine\n" and (run_dir / "pipeline.log").is_file()
    assert (run_dir / ".hydra" / "overrides.yaml").is_file()
    # a failure into it: no policies, rollouts, metrics, summary, nor the earlier provenance and config
    records.record_failure(run_dir, Paths.under(out), ["seed=1"], OSError(errno.ENOSPC, "No space left on device"))
    left = sorted(p.name for p in run_dir.iterdir())
    assert left == [".hydra", "error.json", "notes.txt", "pipeline.log"], left
    (row,) = R.read_runs(out).filter(pl.col("run_id") == "outputs/later/same").iter_rows(named=True)
    assert row["status"] == "failed" and row["overrides"] == "seed=1"
    assert R.policy_files(run_dir) == {} and "status: failed" in R.show(run_dir)


def test_a_failure_while_the_records_are_written_keeps_this_runs_provenance(out, monkeypatch):
    """A run that fails after writing its provenance.json and config.yaml (a full disk at
    summary.json) keeps those two, its own, and loses its policies and metrics."""
    run_dir = out / "outputs" / "later" / "half"
    _plant_earlier_outputs(run_dir, out / "outputs")
    real = records.write_json

    def full_at_summary(path, *args, **kwargs):
        if Path(path).name == "summary.json":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, *args, **kwargs)

    monkeypatch.setattr(records, "write_json", full_at_summary)
    overrides = [f"paths.out={out}", *TINY]
    cfg = config.compose(overrides)
    with pytest.raises(OSError, match="No space"):
        run_experiment(cfg, run_dir=run_dir, overrides=overrides)
    written = json.loads((run_dir / "provenance.json").read_text())["time"]
    monkeypatch.setattr(records, "write_json", real)
    records.record_failure(run_dir, Paths.under(out), cfg, OSError(errno.ENOSPC, "No space left on device"))
    left = sorted(p.name for p in run_dir.iterdir())
    assert left == [".hydra", "config.yaml", "error.json", "notes.txt", "pipeline.log", "provenance.json"], left
    assert json.loads((run_dir / "provenance.json").read_text())["time"] == written


def test_a_read_only_paths_out_is_one_line_not_a_traceback(out, monkeypatch, capsys):
    """`rebuild` (and any writer) on a read-only paths.out cannot even open runs/.runs.lock:
    RunTableError naming EROFS and the fix, exit status 2. Before: an OSError traceback, exit 1."""
    table = Paths.under(out).run_table
    good = table.read_bytes()

    def read_only(path):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    monkeypatch.setattr(R, "file_lock", read_only)
    assert R.main(["rebuild", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: could not lock the run table") and "(EROFS)" in err
    assert "remount" in err and "rebuild --out" in err and "Traceback" not in err
    summary = {"run_id": "outputs/x", "overrides": [], "tasks": [{"label": "x", "task": "pendulum"}]}
    with pytest.raises(R.RunTableError, match="EROFS") as caught:
        R.append_runs(Paths.under(out), R.table_rows(summary, None, out / "outputs" / "x", out))
    assert caught.value.errno == errno.EROFS
    assert table.read_bytes() == good and not list(table.parent.glob("runs.parquet.*"))


# =============================================================================================
# The command line: sort, best, columns, formats, plot, show
# =============================================================================================


def test_sort_best_columns_and_formats(recorded):
    proc = _cli(recorded, "--sort", "cost_mean", "--format", "csv")
    assert proc.returncode == 0, proc.stderr
    frame = pl.read_csv(proc.stdout.encode())
    assert frame["cost_mean"].to_list() == sorted(R.read_runs(recorded)["cost_mean"].to_list())
    assert "status" in frame.columns and "param.noise.level" in frame.columns
    desc = pl.read_csv(_cli(recorded, "--sort", "cost_mean", "--desc", "--format", "csv").stdout.encode())
    assert desc["cost_mean"].to_list() == frame["cost_mean"].to_list()[::-1]

    runs = R.read_runs(recorded)
    jobs = runs.filter(pl.col("sweep_id") == _sweep(recorded))
    for flag, pick in (([], min), (["--max"], max)):
        proc = _cli(recorded, "--best", "cost_mean", *flag, "--format", "json", "--columns", "run_id,sweep_id,cost_mean")
        rows = json.loads(proc.stdout)
        assert [sorted(r) for r in rows] == [["cost_mean", "run_id", "sweep_id"]] * 2
        (best_job,) = [r for r in rows if r["sweep_id"] == _sweep(recorded)]
        assert best_job["cost_mean"] == pick(jobs["cost_mean"].to_list())
        (single,) = [r for r in rows if r["sweep_id"] is None]
        assert single["run_id"].startswith("outputs/")

    one_sweep = pl.read_csv(_cli(recorded, "--sweep", _sweep(recorded), "--format", "csv").stdout.encode())
    assert sorted(one_sweep["run_id"]) == sorted(jobs["run_id"])
    md = _cli(recorded, "--columns", "run_id,noise.level,cost_*", "--format", "md").stdout.splitlines()
    assert md[0] == "| run_id | param.noise.level | cost_mean | cost_sd |" and md[1] == "|---|---|---|---|"
    assert len(md) == 2 + len(runs) and all(line.startswith("| ") and line.endswith(" |") for line in md[2:])
    table = _cli(recorded, "--columns", "run_id,cost_mean").stdout
    assert "cost_mean" in table and "run_id" in table

    for bad in (["--sort", "cost_mena"], ["--columns", "run_id,nope"], ["--best", "nope"], ["--columns", "zz*"]):
        proc = _cli(recorded, *bad)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: ")
        assert "Traceback" not in proc.stderr


def test_best_per_sweep_and_label():
    frame = R.to_frame([
        {"run_id": "a", "sweep_id": "s1", "label": "x", "cost_mean": 3.0},
        {"run_id": "b", "sweep_id": "s1", "label": "x", "cost_mean": 1.0},
        {"run_id": "b", "sweep_id": "s1", "label": "y", "cost_mean": 5.0},
        {"run_id": "c", "sweep_id": "s2", "label": "x", "cost_mean": 2.0},
        {"run_id": "d", "sweep_id": "s2", "label": "x", "cost_mean": float("nan")},
        {"run_id": "e", "sweep_id": "s2", "label": "x", "cost_mean": 0.5, "status": "failed"},
        {"run_id": "f", "sweep_id": None, "label": "x", "cost_mean": 9.0},
    ])
    low = R.best(frame, "cost_mean")
    assert low.select("run_id", "label").rows() == [("b", "x"), ("b", "y"), ("c", "x"), ("f", "x")]
    high = R.best(frame, "cost_mean", maximise=True)
    assert high.select("run_id", "label").rows() == [("a", "x"), ("b", "y"), ("c", "x"), ("f", "x")]


def test_plot_of_a_sweep(recorded, tmp_path):
    sweep = _sweep(recorded)
    proc = _cli(recorded, "plot", sweep, "--x", "noise.level", "--y", "cost_mean", "--file", str(tmp_path / "fig"))
    assert proc.returncode == 0, proc.stderr
    png, pdf = (Path(line) for line in proc.stdout.split())
    assert png == tmp_path / "fig.png" and pdf == tmp_path / "fig.pdf"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and pdf.read_bytes()[:5] == b"%PDF-"
    assert pdf.read_bytes().rstrip().endswith(b"%%EOF")
    import matplotlib.image

    image = matplotlib.image.imread(png)
    assert image.ndim == 3 and image.shape[0] > 100 and image[..., :3].std() > 0  # not blank
    # the default place: in the sweep folder, named after the axes; the sweep as a folder path
    written = R.plot_sweep(R.read_runs(recorded), str(recorded / sweep), "noise.level", "t_up_mean", recorded)
    assert [p.name for p in written] == ["t_up_mean_vs_noise_level.png", "t_up_mean_vs_noise_level.pdf"]
    assert all(p.parent == recorded / sweep and p.stat().st_size > 1000 for p in written)
    # the error bars are the runs' s.d.: two trials differ
    assert R.read_runs(recorded)["cost_sd"].min() > 0
    bad = _cli(recorded, "plot", "multirun/nope", "--x", "noise.level")
    assert bad.returncode == 2 and "no sweep 'multirun/nope'" in bad.stderr
    flat = _cli(recorded, "plot", sweep, "--x", "trials")  # a key the sweep did not vary
    assert flat.returncode == 2 and "--x trials: it has one value in sweep" in flat.stderr
    assert "the swept keys are noise.level" in flat.stderr


def test_plot_of_a_sweep_over_names_and_two_keys(tmp_path):
    rows = [{"run_id": f"m/s/{i}", "sweep_id": "m/s", "label": "x", "param.model.policy_improvement": pi,
             "param.noise.level": level, "cost_mean": i * 0.1, "cost_sd": 0.01}
            for i, (pi, level) in enumerate([(a, b) for a in ("box", "clip") for b in (0.0, 0.1)])]
    frame = R.to_frame(rows)
    png, pdf = R.plot_sweep(frame, "m/s", "model.policy_improvement", "cost_mean", tmp_path, tmp_path / "f.png")
    assert png == tmp_path / "f.png" and pdf == tmp_path / "f.pdf"
    assert png.read_bytes()[:4] == b"\x89PNG" and pdf.read_bytes()[:5] == b"%PDF-"
    import matplotlib.pyplot as plt

    assert plt.get_fignums() == []  # the figure is closed


@pytest.mark.parametrize(("target", "y", "needle"), [
    ("afile/x", "cost_mean", "cannot make the folder"),       # its folder would be inside a file
    ("folder", "cost_mean", "is a folder; give -o a file name"),  # folder.png is a folder
    ("f", "status", "--y status: status holds String values, not numbers"),
    ("f", "run_id", "--y run_id: run_id holds String values, not numbers")])
def test_plot_refuses_a_file_it_cannot_write_and_a_text_metric(tmp_path, capsys, monkeypatch, target, y, needle):
    """-o into a folder that cannot be made, onto a folder, and --y on a text column: one line
    and exit 2 before anything is drawn or written (tracebacks, or a text column drawn as a metric)."""
    rows = [{"run_id": f"m/s/{i}", "sweep_id": "m/s", "label": "x", "status": "ok", "param.noise.level": lv,
             "cost_mean": i * 0.1, "cost_sd": 0.01} for i, lv in enumerate((0.0, 0.1))]
    (tmp_path / "afile").write_text("")
    (tmp_path / "folder.png").mkdir()
    monkeypatch.setattr(R, "read_runs", lambda out: R.to_frame(rows))
    before = sorted(tmp_path.rglob("*"))
    args = ["--out", str(tmp_path), "plot", "m/s", "--x", "noise.level", "--y", y, "-o", str(tmp_path / target)]
    assert R.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and needle in err and "\n" not in err
    assert sorted(tmp_path.rglob("*")) == before


def test_show_prints_a_snippet_that_loads_the_policy(recorded):
    runs = R.read_runs(recorded)
    run_id = runs.filter(pl.col("sweep_id").is_null())["run_id"][0]
    proc = _cli(recorded, "show", run_id)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert "policy files:" in lines and "use it:" in lines
    snippet = "\n".join(ln.strip() for ln in lines[lines.index("use it:") + 1:])
    assert snippet.startswith("from lwlspi import LWLSPI\nm = LWLSPI.load(") and "m.policy(y)" in snippet
    metrics = pl.read_parquet(recorded / run_id / "metrics.parquet")
    assert metrics["policy"][0] == "policies/pendulum/trial0.npz"  # relative to the run folder
    path = str(recorded / run_id / metrics["policy"][0])
    assert f"pendulum: {path}" in proc.stdout and Path(path).is_file()
    y = np.array([[0.1, -0.2], [3.0, 0.5]])
    scope = {"y": y}
    exec(snippet.split("   #")[0], scope)  # noqa: S102 - the printed snippet must run as printed
    from lwlspi import LWLSPI

    assert np.array_equal(scope["u"], LWLSPI.load(path).policy(y))
    assert _cli(recorded, "show", "outputs/nope").returncode == 2


# =============================================================================================
# MLflow
# =============================================================================================


def test_export_to_mlflow_reads_back_with_mlflows_client(out, monkeypatch, tmp_path):
    from mlflow.tracking import MlflowClient

    records.record_failure(out / "outputs" / "later" / "failed", Paths.under(out), ["noise.level=0.5"], "disk on fire")
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    runs = R.read_runs(out)
    counts = R.export_mlflow(runs, out, log=lambda line: None)
    assert counts["exported"] == 4 and counts["skipped"] == 0
    assert list(elsewhere.iterdir()) == [] and (out / "mlruns" / "mlflow.db").is_file()  # nothing in the cwd
    client = MlflowClient(tracking_uri=R.mlflow_uri(out))
    sweep = client.get_experiment_by_name(_sweep(out))
    found = client.search_runs([sweep.experiment_id], order_by=["params.`noise.level` ASC"])
    assert [r.data.params["noise.level"] for r in found] == ["0.0", "0.1"]
    jobs = runs.filter(pl.col("sweep_id").is_not_null()).sort("param.noise.level")
    for run, row in zip(found, jobs.iter_rows(named=True), strict=True):
        assert run.data.metrics["cost_mean"] == row["cost_mean"] and run.data.metrics["trials"] == 2
        assert run.data.tags["run_id"] == row["run_id"] and run.info.status == "FINISHED"
        names = {a.path for a in client.list_artifacts(run.info.run_id)}
        assert {"summary.json", "metrics.parquet", "policies"} <= names
        policies = client.list_artifacts(run.info.run_id, "policies")
        assert [Path(p.path).name for p in policies] == ["trial0.npz", "trial1.npz"]
        local = Path(client.download_artifacts(run.info.run_id, "summary.json", str(tmp_path)))
        assert json.loads(local.read_text()) == json.loads((Path(row["run_dir"]) / "summary.json").read_text())
    single = client.get_experiment_by_name("runs")
    failed = client.search_runs([single.experiment_id], filter_string="attributes.status = 'FAILED'")
    assert len(failed) == 1 and failed[0].data.tags["error"] == "disk on fire"
    assert failed[0].data.params["noise.level"] == "0.5"
    # again, from the command line: nothing twice
    proc = _cli(out, "export-mlflow")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1].startswith("mlflow: 0 run(s) exported, 4 already there")
    assert R.export_mlflow(runs, out, sweep=_sweep(out), log=lambda line: None)["skipped"] == 2


def test_export_to_mlflow_replaces_a_row_whose_content_changed(out):
    """A run folder interrupted, exported, then finished in the same hydra.run.dir keeps its
    row key (run_id#label): the export skipped it by the key and kept the stale KILLED run. A
    changed row is exported again and the earlier MLflow run deleted; an unchanged one (a new
    param column of another run included) is skipped."""
    from mlflow.tracking import MlflowClient

    runs = R.read_runs(out)
    first = R.export_mlflow(runs, out, log=lambda line: None)
    assert first["exported"] == len(runs) and first["replaced"] == 0
    target = runs["run_id"][0]
    changed = runs.with_columns(pl.when(pl.col("run_id") == target).then(pl.col("cost_mean") - 1.0)
                                .otherwise(pl.col("cost_mean")).alias("cost_mean"),
                                pl.lit(None, dtype=pl.Float64).alias("param.other.key"))
    again = R.export_mlflow(changed, out, log=lambda line: None)
    assert (again["exported"], again["replaced"], again["skipped"]) == (1, 1, len(runs) - 1)
    client = MlflowClient(tracking_uri=R.mlflow_uri(out))
    label = runs.filter(pl.col("run_id") == target)["label"][0]
    found = client.search_runs([e.experiment_id for e in client.search_experiments()],
                               filter_string=f"tags.`lwlspi.row` = '{target}#{label}'")
    (run,) = found  # the stale one is deleted
    assert run.data.metrics["cost_mean"] == changed.filter(pl.col("run_id") == target)["cost_mean"][0]
    assert R.export_mlflow(changed, out, log=lambda line: None)["skipped"] == len(runs)


def test_a_moved_paths_out_finds_its_files_and_exports_them(out, tmp_path, capsys):
    """`mv paths.out elsewhere`: show lists and loads RUN/policies/... from the run folder where
    it is now, before and after `rebuild`, also for records that hold absolute paths into the
    old place (as written before the paths became relative); export-mlflow logs the moved runs
    with their files and leaves out, with a warning, a run whose folder was deleted. Before:
    "no policy file found", runs exported FINISHED without artifacts, a deleted one too."""
    from mlflow.tracking import MlflowClient

    runs = R.read_runs(out)
    single = runs.filter(pl.col("sweep_id").is_null())["run_id"][0]
    job0, job1 = sorted(runs.filter(pl.col("sweep_id").is_not_null())["run_id"].to_list())
    metrics_file = out / single / "metrics.parquet"
    old = pl.read_parquet(metrics_file)
    old.with_columns(pl.concat_str([pl.lit(f"{out / single}/"), pl.col(c)]).alias(c)
                     for c in ("policy", "evaluation")).write_parquet(metrics_file)
    moved = tmp_path / "moved"
    out.rename(moved)
    shutil.rmtree(moved / job1)

    def shows(run_id):
        proc = _cli(moved, "show", run_id)
        assert proc.returncode == 0, proc.stderr
        for i in (0, 1):
            assert f"pendulum: {moved / run_id / 'policies' / 'pendulum' / f'trial{i}.npz'}" in proc.stdout
        assert "loaded trial0.npz" in proc.stdout and str(out) not in proc.stdout

    for run_id in (single, job0):
        shows(run_id)
    gone = _cli(moved, "show", job1)
    assert gone.returncode == 2 and gone.stderr.count("\n") == 1 and "folder is gone" in gone.stderr
    counts = R.export_mlflow(R.read_runs(moved), moved, log=lambda line: None)
    assert counts["exported"] == 2 and counts["missing"] == 1
    err = capsys.readouterr().err
    assert f"warning: mlflow: {job1} [pendulum] left out: its run folder is gone" in err
    client = MlflowClient(tracking_uri=R.mlflow_uri(moved))
    found = client.search_runs([e.experiment_id for e in client.search_experiments()])
    assert sorted(r.data.tags["run_id"] for r in found) == sorted([single, job0])
    for run in found:
        assert run.info.status == "FINISHED"
        assert {a.path for a in client.list_artifacts(run.info.run_id)} >= {"summary.json", "metrics.parquet",
                                                                           "policies"}
        assert [Path(a.path).name for a in client.list_artifacts(run.info.run_id, "policies")] == [
            "trial0.npz", "trial1.npz"]
    assert _cli(moved, "rebuild").returncode == 0
    for run_id in (single, job0):
        shows(run_id)
    assert sorted(R.read_runs(moved)["run_dir"].to_list()) == sorted([str(moved / single), str(moved / job0)])


def test_a_closed_pipe_ends_the_listing_quietly(recorded):
    """`python -m pipeline.runs | head`: the reader closes the pipe early; no BrokenPipeError
    traceback, exit status 0."""
    for args in (["--format", "csv"], ["--all-columns"], ["show", _sweep(recorded) + "/0"]):
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.runs", *args, "--out", str(recorded)],
                                cwd=PROJECT_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=pipeline_env())
        proc.stdout.close()  # closed before the first write
        err = proc.stderr.read().decode()
        assert proc.wait(timeout=120) == 0, err
        assert "Traceback" not in err and "BrokenPipe" not in err, err


# =============================================================================================
# The documented example
# =============================================================================================

_EXAMPLE = re.compile(r"<!-- example: ([\w-]+) -->\s*\n```bash\n(.*?)\n```", re.S)


def test_the_documented_best_of_sweep_example_runs(tmp_path):
    blocks = [code for name, code in _EXAMPLE.findall((PROJECT_ROOT / "docs" / "pipeline.md").read_text())
              if name == "best-of-sweep"]
    assert len(blocks) == 1
    env = {**pipeline_env(), "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", blocks[0]], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"{done.stdout}\n{done.stderr}"
    runs = R.read_runs(tmp_path)
    best_row = runs.sort("cost_mean").row(0, named=True)
    assert best_row["run_id"] in done.stdout and (tmp_path / "cost_vs_noise.png").stat().st_size > 1000



def test_list_says_when_nothing_matches_and_refuses_what_it_cannot_mean(recorded, tmp_path, capsys):
    assert R.main(["--out", str(recorded), "--task", "nosuch"]) == 0
    captured = capsys.readouterr()
    assert captured.out == "" and "no run matches --task 'nosuch' (3 recorded)" in captured.err
    afile = tmp_path / "afile"
    afile.write_text("x")
    for argv, needle in ((["--last", "-5"], "--last must be >= 0"), (["list", "extra"], "list takes no run ids"),
                         (["--out", str(afile)], "is a file")):
        with pytest.raises(SystemExit) as info:
            R.main(argv if argv[0] == "--out" else ["--out", str(recorded), *argv])
        assert info.value.code == 2 and needle in capsys.readouterr().err


def test_where_takes_dotted_parameter_names_as_sort_does(recorded, capsys):
    """--where quotes a dotted name for SQL and finds it with or without its param. prefix;
    quoted text is left alone, and a dotted name that is no column is refused by name."""
    frame = R.read_runs(recorded)
    level = R.column(frame, "noise.level")
    want = frame.filter(pl.col(level) > 0.05)["run_id"].to_list()
    assert len(want) == 1  # the sweep's noise.level=0.1 job
    for where in ("noise.level > 0.05", "param.noise.level > 0.05", '"param.noise.level" > 0.05'):
        assert R.select(frame, where=where)["run_id"].to_list() == want, where
    assert R.select(frame, where="noise.level > 0.05 AND label <> 'a.b'")["run_id"].to_list() == want
    assert R.main(["--out", str(recorded), "--where", "nosuch.key > 1"]) == 2
    assert "no column 'nosuch.key' in the run table" in capsys.readouterr().err


def test_compare_takes_ids_or_folders_in_the_order_given(recorded, capsys):
    frame = R.read_runs(recorded)
    a, b = frame["run_id"].to_list()[:2]
    metrics, _ = R.compare(frame, [b, str(recorded / a)], recorded)
    assert [c.split(" [")[0] for c in metrics.columns[1:]] == [b, a]
    metrics, _ = R.compare(frame, [a, b], recorded)
    assert [c.split(" [")[0] for c in metrics.columns[1:]] == [a, b]
    assert R.main(["--out", str(recorded), "compare", a, "no/such/run"]) == 2
    assert "unknown run id(s): no/such/run" in capsys.readouterr().err


def test_compare_shows_each_task_label_s_own_config(tmp_path):
    """A run of several tasks: each label's column holds the config it ran with (its task file
    and its entry's overrides), not the run's config.yaml, which is resolved for the default
    task (pendulum: every label showed task.name=pendulum and sigma2 0.125)."""
    out = tmp_path / "out"
    run_pipeline(out, *TINY[1:], "trials=1", "task=door_swing")
    run_pipeline(out, *TINY[1:], "trials=1",
                 "tasks=[{task: door_pull}, {task: door_swing, label: swing, overrides: ['model.w_min=0.2']}]")
    frame = R.read_runs(out)
    single, multi = frame["run_id"].unique(maintain_order=True).to_list()
    _, diff = R.compare(frame, [single, multi], out)
    rows = {r[0]: r[1:] for r in diff.iter_rows()}
    assert rows["task.name"] == ("door_swing", "door_pull", "door_swing")
    door_swing_w_min = str(config.load_task("door_swing").model.w_min)
    assert rows["model.w_min"][0] == door_swing_w_min and rows["model.w_min"][2] == "0.2"
    assert "model.sigma2" not in rows  # the doors' sigma2 in every column


def _compare_folders(out: Path, configs: dict) -> pl.DataFrame:
    """Run folders under `out` with the given files ({name: {file: doc}}) and their table rows."""
    import yaml

    for name, files in configs.items():
        for rel, doc in files.items():
            (out / name / rel).parent.mkdir(parents=True, exist_ok=True)
            (out / name / rel).write_text(yaml.safe_dump(doc))
    return pl.DataFrame({"run_id": list(configs), "label": ["pendulum"] * len(configs),
                         "run_dir": [str(out / n) for n in configs], "status": ["ok"] * len(configs)})


def test_compare_lists_only_values_that_differ_by_value(tmp_path):
    """eval.duration 2 and 2.0, noise.level 0.0 and 0 (config_hash equal) were listed as differing;
    numbers compare by value, as the hash does, and lists by their items."""
    frame = _compare_folders(tmp_path, {
        "a": {"config.yaml": {"eval": {"duration": 2}, "noise": {"level": 0.0}, "model": {"gamma": 0.9,
                              "sigma2": [1, 2]}}},
        "b": {"config.yaml": {"eval": {"duration": 2.0}, "noise": {"level": 0}, "model": {"gamma": 0.95,
                              "sigma2": [1.0, 2.0]}}}})
    _, diff = R.compare(frame, ["a", "b"], tmp_path)
    assert diff.rows() == [("model.gamma", "0.9", "0.95")]


def test_compare_shows_the_config_of_a_run_that_failed_before_writing_it(tmp_path):
    """A sweep job that failed in its config check has no config.yaml, only Hydra's .hydra/: its
    column showed null for every key; it is read from .hydra/config.yaml (interpolations resolved)."""
    hydra = {"task": {"data": {"n_steps": None}}, "data": {"n_steps": "${task.data.n_steps}"},
             "model": {"gamma": 0.9, "sigma2": [0.1, 0.1, 0.1]}}
    frame = _compare_folders(tmp_path, {
        "ok": {"config.yaml": {"task": {"data": {"n_steps": None}}, "data": {"n_steps": None},
                               "model": {"gamma": 0.9, "sigma2": 0.5}}},
        "failed": {".hydra/config.yaml": hydra, ".hydra/overrides.yaml": ["model.sigma2=[0.1,0.1,0.1]"]}})
    _, diff = R.compare(frame, ["ok", "failed"], tmp_path)
    assert diff.rows() == [("model.sigma2", "0.5", "[0.1, 0.1, 0.1]")]


def test_an_empty_table_names_the_runs_it_was_asked_for(tmp_path, capsys):
    """compare, plot and --sweep name runs or a sweep: on an empty table they are unknown (exit 2,
    as on a table without them); a plain listing says there are none (exit 0)."""
    out = tmp_path / "empty"
    out.mkdir()
    for argv in (["compare", "nope1", "nope2"], ["plot", "multirun/x", "--x", "noise.level"],
                 ["--sweep", "multirun/x"]):
        assert R.main(["--out", str(out), *argv]) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("error: unknown run(s) or sweep") and "no runs recorded" in err and err.count("\n") == 1
    assert R.main(["--out", str(out)]) == 0
    assert "no runs recorded" in capsys.readouterr().out


def test_rebuild_refuses_an_out_that_does_not_exist(tmp_path, capsys):
    missing = tmp_path / "typo"
    with pytest.raises(SystemExit) as info:
        R.main(["rebuild", "--out", str(missing)])
    assert info.value.code == 2 and "does not exist" in capsys.readouterr().err
    assert not missing.exists()  # nothing created for a typo


def test_a_folder_where_the_lock_file_goes_is_set_aside(out):
    """runs/.runs.lock replaced by a folder made every run fail at its very end (EISDIR): it is
    moved aside with a warning, as the cache's locks are healed, and the table is written."""
    lock = Paths.under(out).run_table_lock
    lock.unlink(missing_ok=True)
    (lock / "inside").mkdir(parents=True)
    with pytest.warns(R.RunTableWarning, match="was a folder, not the run table's lock file"):
        frame, _ = R.rebuild(out)
    assert lock.is_file() and len(frame) == len(R.read_runs(out)) > 0
    assert [p.name.split("-")[0] for p in lock.parent.glob(".runs.lock.damaged-*")] == [".runs.lock.damaged"]


def test_where_on_a_text_parameter_says_it_compares_as_text():
    """A list-valued sigma2 in one run makes param.model.sigma2 a text column: "> 0.1" then
    compares strings. Said, not silent."""
    frame = pl.DataFrame({"run_id": ["a", "b"], "param.model.sigma2": ["0.05", "[0.1, 0.2]"]})
    with pytest.warns(R.RunTableWarning, match="param.model.sigma2 holds text in this table"):
        R.select(frame, where="model.sigma2 > '0.1'")


def test_where_takes_undotted_parameter_names_as_sort_does():
    """--sort seed found param.seed, --where "seed = 3" did not (the docs: param. optional);
    a column of its own name wins, and SQL's words stay words."""
    frame = pl.DataFrame({"run_id": ["a", "b", "c"], "param.seed": [3, 4, 3], "trials": [2, 2, 5],
                          "param.trials": [9, 9, 9]})
    assert R.sort(frame, "seed")["run_id"].to_list() == ["a", "c", "b"]
    assert R.select(frame, where="seed = 3")["run_id"].to_list() == ["a", "c"]
    assert R.select(frame, where="seed = 3 AND trials = 2")["run_id"].to_list() == ["a"]  # the column trials
    assert R.select(frame, where="seed IN (4) OR seed IS NULL")["run_id"].to_list() == ["b"]


def test_the_typed_command_line_does_not_outlive_its_cli_call(monkeypatch):
    """The typed argv goes to the launcher's jobs in the environment; after the call it is gone,
    so a later run from Python in the same process records its own sys.argv."""
    from pipeline import __main__ as entry
    from pipeline.records import ARGV_ENV, command_line

    monkeypatch.delenv(ARGV_ENV, raising=False)
    monkeypatch.setattr(sys, "argv", ["pipeline", "--help"])
    with pytest.raises(SystemExit):
        entry.cli()
    assert ARGV_ENV not in os.environ
    monkeypatch.setattr(sys, "argv", ["my_script.py"])
    assert command_line() == ["my_script.py"]


def test_a_rebuild_finds_run_folders_anywhere_under_paths_out(tmp_path):
    """hydra.run.dir=<out>/myruns/a and hydra.sweep.dir=<out>/sweeps/s1 are accepted by the
    precheck and recorded; the rebuild (and the heal of a damaged table) looked only under
    outputs/ and multirun/ and lost them: "0 row(s) from 0 run folder(s)"."""
    out = tmp_path / "out"
    run_pipeline(out, *TINY, f"hydra.run.dir={out}/myruns/a")
    run_pipeline(out, *TINY, "seed=0,1", f"hydra.sweep.dir={out}/sweeps/s1", multirun=True)
    before = R.read_runs(out)
    expected = {"myruns/a": None, "sweeps/s1/0": "sweeps/s1", "sweeps/s1/1": "sweeps/s1"}
    assert dict(zip(before["run_id"], before["sweep_id"], strict=True)) == expected
    # the pipeline's files elsewhere are no run folders: an MLflow artifact, a copy without .hydra/,
    # a folder under reports/
    for decoy in ("mlruns/artifacts/1/summary.json", "notes/copy/summary.json", "reports/x/summary.json"):
        (out / decoy).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(out / "myruns" / "a" / "summary.json", out / decoy)
    (out / "reports" / "x" / ".hydra").mkdir()
    proc = _cli(out, "rebuild")
    assert proc.returncode == 0 and "3 row(s) from 3 run folder(s) (3 ok)" in proc.stdout, proc.stdout
    assert _without_time(R.read_runs(out)).equals(_without_time(before))
    Paths.under(out).run_table.write_bytes(b"")  # the automatic heal finds them too
    assert _without_time(R.read_runs(out)).equals(_without_time(before))


def test_runs_of_a_sweep_leave_out_an_earlier_sweep_s_jobs_in_the_same_folder(out):
    """`runs --sweep` listed job 1 of an earlier, larger sweep into the same hydra.sweep.dir
    beside this sweep's job 0; now left out with a warning naming it."""
    sweep = _sweep(out)
    text = (out / sweep / "multirun.yaml").read_text()
    (out / sweep / "multirun.yaml").write_text(text.replace("- noise.level=0,0.1\n", "- noise.level=0\n"))
    proc = _cli(out, "--sweep", sweep, "--columns", "run_id", "--format", "csv")
    assert proc.returncode == 0 and proc.stdout.split() == ["run_id", f"{sweep}/0"]
    assert proc.stderr.count("\n") == 1 and "no jobs of this sweep" in proc.stderr and "left out: 1;" in proc.stderr
    assert len(R.read_runs(out)) == 3  # the table keeps the earlier run's row


def test_an_interpolation_override_is_stored_as_the_run_resolved_it(tmp_path):
    """`-m model.gamma=0.8,0.9 'model.sigma2=${model.gamma}'`: the jobs ran with sigma2 0.8 and
    0.9, but their param column and the aggregate held the text ${model.gamma} (a single run
    0.8), and the overrides column Hydra's escaping $\\{model.gamma\\}."""
    out = tmp_path / "out"
    run_pipeline(out, *TINY, "model.gamma=0.8", "model.sigma2=${model.gamma}")
    run_pipeline(out, *TINY, "model.gamma=0.8,0.9", "model.sigma2=${model.gamma}", "name=s${seed}", multirun=True)
    runs = R.read_runs(out).sort("run_id")
    jobs, single = runs.filter(pl.col("sweep_id").is_not_null()), runs.filter(pl.col("sweep_id").is_null())
    assert runs.schema["param.model.sigma2"] == pl.Float64
    assert jobs["param.model.sigma2"].to_list() == [0.8, 0.9] and single["param.model.sigma2"].to_list() == [0.8]
    assert jobs["param.name"].to_list() == ["s0", "s0"] and jobs["label"].to_list() == ["s0", "s0"]
    for text in jobs["overrides"]:
        assert "model.sigma2=${model.gamma}" in text and "name=s${seed}" in text and "\\" not in text
    assert _without_time(R.scan(out)).equals(_without_time(runs))  # a rebuild agrees
    (folder,) = out.glob("multirun/*/*")
    per_job = pl.read_parquet(folder / "aggregate_summary.parquet")
    assert per_job["model.sigma2"].to_list() == [0.8, 0.9] and per_job["name"].to_list() == ["s0", "s0"]


@pytest.mark.parametrize("command", ["plot", "best"])
def test_a_metric_no_run_holds_is_one_line_not_an_empty_figure(tmp_path, capsys, monkeypatch, command):
    """plot --y open_time_mean (null in every run: a pendulum metric) wrote an empty figure and
    --best printed an empty table, both exit 0."""
    rows = [{"run_id": f"m/s/{i}", "sweep_id": "m/s", "label": "x", "status": "ok", "param.noise.level": lv,
             "cost_mean": i * 0.1, "open_time_mean": float("nan") if i else None} for i, lv in enumerate((0.0, 0.1))]
    rows.append({"run_id": "m/s/2", "sweep_id": "m/s", "label": "x", "status": "failed", "open_time_mean": 1.0})
    monkeypatch.setattr(R, "read_runs", lambda out: R.to_frame(rows))
    args = {"plot": ["plot", "m/s", "--x", "noise.level", "--y", "open_time_mean", "-o", str(tmp_path / "f")],
            "best": ["--best", "open_time_mean"]}[command]
    assert R.main(["--out", str(tmp_path), *args]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.startswith("error: ") and "\n" not in err and captured.out == ""
    assert "no run has a value of open_time_mean (2 finished run(s) read: m/s/0, m/s/1)" in err
    assert "e.g. cost_mean" in err
    assert list(tmp_path.iterdir()) == []  # no figure
    assert len(R.best(R.to_frame(rows)[:0], "open_time_mean")) == 0  # no rows: nothing to say
