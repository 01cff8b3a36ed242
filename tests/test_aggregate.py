"""pipeline.aggregate reads a sweep's own job folders only, types the swept keys as the run
table does, leaves failed jobs out, and refuses any folder that is not a sweep."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest
from conftest import PROJECT_ROOT, pipeline_env
from helpers import run_and_sweep

from pipeline.aggregate import AggregateError, aggregate, sweep_jobs

TINY = ["trials=1", "data.n_samples=400", "eval.duration=1.0", "model.max_iter=2"]


@pytest.fixture(scope="module")
def swept(tmp_path_factory) -> Path:
    """paths.out with one single run and a three-job sweep (noise.level=0,0.05,0.1)."""
    return run_and_sweep(tmp_path_factory.mktemp("agg") / "out", TINY, "noise.level=0,0.05,0.1")


@pytest.fixture
def sweep(swept, tmp_path) -> Path:
    """A private copy of the sweep folder."""
    (folder,) = swept.glob("multirun/*/*")
    copy = tmp_path / "sweep"
    shutil.copytree(folder, copy)
    return copy


def _cli(folder) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.aggregate", str(folder)], cwd=PROJECT_ROOT,
                          capture_output=True, text=True, env=pipeline_env(), timeout=120)


def test_a_sweep_is_its_job_folders(sweep):
    assert [j.name for j in sweep_jobs(sweep)] == ["0", "1", "2"]
    per_trial, per_job = aggregate(sweep)
    assert per_job["job"].to_list() == ["0", "1", "2"] and per_trial["job"].to_list() == ["0", "1", "2"]
    assert per_job["noise.level"].to_list() == [0.0, 0.05, 0.1]
    assert per_job.schema["noise.level"] == pl.Float64 and per_trial.schema["noise.level"] == pl.Float64
    assert per_job.schema["trials"] == pl.Int64 and per_job.schema["model.max_iter"] == pl.Int64
    for job in ("0", "1", "2"):
        summary = json.loads((sweep / job / "summary.json").read_text())
        (entry,) = summary["tasks"]
        row = per_job.filter(pl.col("job") == job).row(0, named=True)
        assert row["cost_mean"] == entry["cost_mean"] and row["label"] == entry["label"]
        trial = pl.read_parquet(sweep / job / "metrics.parquet")
        assert per_trial.filter(pl.col("job") == job).select(trial.columns).equals(trial)
    assert pl.read_parquet(sweep / "aggregate.parquet").equals(per_trial)
    assert pl.read_parquet(sweep / "aggregate_summary.parquet").equals(per_job)


def test_only_job_folders_are_read_and_failed_jobs_are_left_out(sweep, caplog):
    stray = sweep / "copied-by-hand"  # a run folder that is not one of the sweep's jobs
    shutil.copytree(sweep / "0", stray)
    shutil.rmtree(stray / ".hydra")
    (sweep / "1" / "summary.json").unlink()  # a job that failed
    (sweep / "1" / "error.json").write_text('{"status": "failed"}\n')
    _, per_job = aggregate(sweep)
    assert per_job["job"].to_list() == ["0", "2"]
    assert "1 job(s)" in caplog.text and "failed or did not finish" in caplog.text


def test_jobs_that_never_started_are_named_from_the_sweep_s_plan(sweep, caplog):
    """A killed launcher leaves no folder for the jobs it had not started: they were left out
    without a word. multirun.yaml holds the sweep, so they are named."""
    from pipeline.aggregate import planned_jobs

    assert planned_jobs(sweep) == ["0", "1", "2"]
    aggregate(sweep)
    assert "never started" not in caplog.text
    shutil.rmtree(sweep / "2")
    _, per_job = aggregate(sweep)
    assert per_job["job"].to_list() == ["0", "1"]
    assert "1 of the 3 job(s)" in caplog.text and "never started (no job folder), left out: 2" in caplog.text


@pytest.mark.parametrize("damage", ["summary", "metrics"])
def test_a_job_with_a_damaged_file_is_left_out_with_a_warning(sweep, caplog, damage):
    if damage == "summary":
        (sweep / "1" / "summary.json").write_text("{bad")
    else:
        (sweep / "1" / "metrics.parquet").write_bytes(b"")
    _, per_job = aggregate(sweep)
    assert per_job["job"].to_list() == ["0", "2"]
    assert "1 job(s)" in caplog.text and "unreadable" in caplog.text and "run those jobs again" in caplog.text


@pytest.mark.parametrize("which", ["paths.out", "multirun", "a job", "outputs", "missing"])
def test_a_folder_that_is_not_a_sweep_is_refused(swept, which):
    (folder,) = swept.glob("multirun/*/*")
    target = {"paths.out": swept, "multirun": swept / "multirun", "a job": folder / "0",
              "outputs": swept / "outputs", "missing": swept / "nope"}[which]
    before = sorted(p for p in swept.rglob("aggregate*.parquet"))
    with pytest.raises(AggregateError, match="not a (sweep )?folder"):
        aggregate(target)
    proc = _cli(target)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: ")
    assert "multirun.yaml" in proc.stderr or "not a folder" in proc.stderr
    assert sorted(p for p in swept.rglob("aggregate*.parquet")) == before  # nothing written


def test_a_sweep_without_a_finished_job_is_an_error(sweep):
    for job in ("0", "1", "2"):
        (sweep / job / "summary.json").unlink()
    with pytest.raises(AggregateError, match="no finished job"):
        aggregate(sweep)
    assert _cli(sweep).returncode == 2


def test_the_command_line_prints_the_swept_key(sweep):
    proc = _cli(sweep)
    assert proc.returncode == 0, proc.stderr
    assert "noise.level" in proc.stdout and proc.stdout.splitlines()[-1] == str(sweep / "aggregate.parquet")


def test_a_job_folder_without_its_hydra_record_is_named_in_a_warning(sweep, caplog):
    """A job whose .hydra/ was deleted (and a run folder copied in by hand) is left out with a
    warning that names it, as a damaged job is. Before: dropped without a word."""
    shutil.rmtree(sweep / "2" / ".hydra")
    stray = sweep / "extra" / "copied"
    shutil.copytree(sweep / "0", stray)
    shutil.rmtree(stray / ".hydra")
    _, per_job = aggregate(sweep)
    assert per_job["job"].to_list() == ["0", "1"]
    (line,) = [r.getMessage() for r in caplog.records if "no .hydra/" in r.getMessage()]
    assert "2 folder(s)" in line and line.endswith("left out: 2, extra/copied; fix: run those jobs again "
                                                   "(or put their .hydra/ back)")
    proc = _cli(sweep)
    assert proc.returncode == 0 and "no .hydra/" in proc.stderr and "left out: 2, extra/copied" in proc.stderr


def test_the_printed_sweep_table_shows_swept_values_as_typed(capsys):
    """fig4_noise's 1e-06 and 1e-05 printed as 0.000 with three decimals; a task on a user's
    file has no cost: its columns are left out and the held-out TD error shown."""
    import polars as pl

    from pipeline.aggregate import _print

    _print(pl.DataFrame({"job": [0, 1, 2], "label": ["x"] * 3, "noise.level": [1e-6, 1e-5, 0.1],
                         "trials": [1, 1, 1], "cost_mean": [None, None, None],
                         "td_rmse_heldout": [0.1, 0.2, 0.3]}, schema_overrides={"cost_mean": pl.Float64}))
    out = capsys.readouterr().out
    assert "1e-06" in out and "1e-05" in out and "0.000" not in out
    assert "cost_mean" not in out and "td_rmse_heldout" in out


def _replan(sweep: Path, old: str, new: str) -> None:
    """multirun.yaml as a later sweep into the same hydra.sweep.dir rewrote it."""
    text = (sweep / "multirun.yaml").read_text()
    assert f"- {old}\n" in text
    (sweep / "multirun.yaml").write_text(text.replace(f"- {old}\n", f"- {new}\n"))


def test_an_earlier_sweep_s_jobs_in_a_reused_sweep_folder_are_left_out(sweep, caplog):
    """The same hydra.sweep.dir re-used with a smaller grid: job 2 of the earlier sweep was
    aggregated (and printed) as this sweep's, without a word."""
    from pipeline.aggregate import stale_jobs, sweep_plan

    assert stale_jobs(sweep, sweep_plan(sweep)) == []
    _replan(sweep, "noise.level=0,0.05,0.1", "noise.level=0,0.05")
    assert stale_jobs(sweep, sweep_plan(sweep)) == [sweep / "2"]
    _, per_job = aggregate(sweep)
    assert per_job["job"].to_list() == ["0", "1"] and per_job["noise.level"].to_list() == [0.0, 0.05]
    (line,) = [r.getMessage() for r in caplog.records if "no jobs of this sweep" in r.getMessage()]
    assert "1 job folder(s)" in line and "plans 2" in line and "left out: 2;" in line and "hydra.sweep.dir" in line
    proc = _cli(sweep)
    assert proc.returncode == 0 and "left out: 2;" in proc.stderr and proc.stdout.count("│ 2 ") == 0


def test_a_job_folder_with_other_values_than_the_plan_s_is_left_out(sweep, caplog):
    """A job folder of an earlier sweep whose number this sweep plans but did not start (its
    overrides are not the plan's): left out as stale, and its job named as never started."""
    _replan(sweep, "noise.level=0,0.05,0.1", "noise.level=0,0.07,0.1")
    _, per_job = aggregate(sweep)
    assert per_job["job"].to_list() == ["0", "2"]
    assert "left out: 1;" in caplog.text and "never started (no job folder), left out: 1" in caplog.text


def test_the_printed_sweep_table_shows_undotted_swept_keys(sweep):
    """seed=0,1 or +experiment=A,B: the closing table (and the command line) left out every
    swept key without a dot, so its rows looked like repeats."""
    from pipeline.aggregate import _aggregate

    for job, seed in (("0", 0), ("1", 1), ("2", 1)):
        doc = json.loads((sweep / job / "summary.json").read_text())
        doc["overrides"] += [f"seed={seed}", f"+experiment=e{job}", "+tag=same"]
        (sweep / job / "summary.json").write_text(json.dumps(doc))
    _, _, swept = _aggregate(sweep)
    assert swept == ["noise.level", "seed", "experiment"]  # not the keys that are the same in every job
    header = next(line for line in _cli(sweep).stdout.splitlines() if "job" in line)
    assert [c.strip() for c in header.strip("│ ").split("┆")][:5] == ["job", "label", "noise.level", "seed", "experiment"]
    assert "tag" not in header
