"""Sweeps with the joblib and submitit_local launchers, aggregated from the jobs' files; the
run table after a sweep."""

from pathlib import Path

import polars as pl
import pytest
from conftest import PIPELINE_TINY, run_pipeline
from helpers import cache_entries as _entries

from pipeline.aggregate import aggregate
from pipeline.runs import compare, read_runs
from pipeline.runs import main as runs_main

SWEEP = [*PIPELINE_TINY, "trials=1", "noise.level=0,0.1"]


def _sweep_dir(stdout: str) -> Path:
    line = [ln for ln in stdout.splitlines() if ln.startswith("sweep aggregate: ")][-1]
    return Path(line.removeprefix("sweep aggregate: ")).parent


@pytest.mark.parametrize("launcher", ["joblib", "submitit_local"])
def test_multirun_of_two_jobs_is_aggregated(pipeline_out, launcher):
    proc = run_pipeline(pipeline_out, *SWEEP, f"launcher={launcher}", multirun=True)
    folder = _sweep_dir(proc.stdout)
    per_trial = pl.read_parquet(folder / "aggregate.parquet")
    per_job = pl.read_parquet(folder / "aggregate_summary.parquet")
    assert sorted(per_job["noise.level"].to_list()) == [0.0, 0.1]
    assert len(per_trial) == 2 and set(per_trial["job"]) == {"0", "1"}
    again, _ = aggregate(folder)  # the command-line path gives the same table
    assert again.equals(per_trial)
    runs = read_runs(pipeline_out)
    assert len(runs) == 2 and runs["run_id"].n_unique() == 2
    assert all("launcher=" + launcher in o for o in runs["overrides"].to_list())


def test_launchers_give_the_same_bytes_and_the_run_table_compares(pipeline_out, tmp_path, capsys):
    run_pipeline(pipeline_out, *SWEEP, multirun=True)  # basic launcher
    other = tmp_path / "other"
    run_pipeline(other, *SWEEP, "launcher=joblib", multirun=True)
    def results(out):
        frame = pl.read_parquet(sorted(out.glob("multirun/*/*/aggregate.parquet"))[-1])
        return frame.drop("job", "evaluation", "policy", "paths.out", "launcher", strict=False).sort("noise.level")
    assert results(pipeline_out).equals(results(other))
    assert _entries(pipeline_out) == _entries(other)  # datasets, policies, metrics: same bytes
    runs = read_runs(pipeline_out)
    assert len(runs) == 2
    metrics, diff = compare(runs, runs["run_id"].to_list())
    assert "noise.level" in diff["key"].to_list() and "cost_mean" in metrics["field"].to_list()
    assert runs_main(["compare", *runs["run_id"].to_list(), "--out", str(pipeline_out)]) == 0
    assert runs_main(["--out", str(pipeline_out), "--where", "cost_mean > -1000"]) == 0
    assert "noise.level" in capsys.readouterr().out


@pytest.mark.parametrize(("overrides", "message"), [
    (["seed=range(0,0)"], "the sweep has no jobs"),
    (["launcher=joblib", "hydra.launcher.n_jobs=0", "seed=0,1"], "hydra.launcher.n_jobs must be a whole number"),
    (["launcher=joblib", "hydra.launcher.n_jobs=abc", "seed=0,1"], "hydra.launcher.n_jobs must be a whole number"),
])
def test_a_sweep_that_cannot_run_stops_before_any_folder(pipeline_out, overrides, message):
    proc = run_pipeline(pipeline_out, *PIPELINE_TINY, *overrides, multirun=True, check=False)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr
    assert not any(pipeline_out.iterdir())  # no multirun folder, nothing else


@pytest.mark.parametrize(("overrides", "n_jobs"), [
    (["+experiment=fig4_noise"], 6),                       # the experiment file's own sweep
    (["+experiment=fig4_noise", "noise.level=0,0.1"], 2),  # the command line wins for its key
    (["+experiment=fig4_data"], 5),
])
def test_a_sweep_from_an_experiment_file_is_checked_and_dry_run_as_hydra_runs_it(pipeline_out, overrides, n_jobs):
    """hydra.sweeper.params of an experiment are jobs of the multirun: --dry-run (and so the
    precheck, which composes and checks every job) counts them all, not one."""
    proc = run_pipeline(pipeline_out, *overrides, "--dry-run", multirun=True)
    assert f"({n_jobs} job(s); nothing was run)" in proc.stdout
    assert not any(pipeline_out.iterdir())


def _dry_run(out, *overrides) -> tuple[str, dict[str, tuple[int, int]]]:
    """`-m ... --dry-run`: its header and, per stage, (cached, to run)."""
    lines = run_pipeline(out, *overrides, "--dry-run", multirun=True).stdout.splitlines()
    return lines[0], {name: (int(a), int(b)) for name, a, b in (line.split() for line in lines[1:])}


def test_dry_run_counts_a_stage_shared_by_jobs_once(pipeline_out):
    """The jobs of a noise.level sweep share their generated data: the sweep computes 16 stages
    (2 generate, 2 x 2 noise, fit, evaluate, 2 trials tables), not the 18 the per-job sum said."""
    header, rows = _dry_run(pipeline_out, *PIPELINE_TINY, "noise.level=0.1,0.2")
    assert "(2 job(s); nothing was run)" in header
    assert rows["generate"] == (0, 2) and rows["noise"] == (0, 4) and rows["total"] == (0, 16)
    run_pipeline(pipeline_out, *PIPELINE_TINY, "noise.level=0.1,0.2", multirun=True)
    assert _dry_run(pipeline_out, *PIPELINE_TINY, "noise.level=0.1,0.2")[1]["total"] == (16, 0)
    _, rows = _dry_run(pipeline_out, "+experiment=fig4_noise")  # 6 jobs of 20 trials on the same data
    assert rows["generate"] == (0, 20) and rows["noise"] == (0, 120)


@pytest.mark.parametrize(("overrides", "n_jobs"), [
    (["task=glob(door_pu*)"], 4),                     # door_pull, door_pull_closer, door_push, door_push_obstacle
    (["task=choice(pendulum,door_push)"], 2),
    (["+experiment=glob(sens_pendulum_s*)"], 2),      # sens_pendulum_solve, sens_pendulum_starts
    (["seed=range(0,3)", "noise.level=0,0.1"], 6),
])
def test_choice_range_and_glob_sweeps_are_checked_as_hydra_expands_them(pipeline_out, overrides, n_jobs):
    """task and experiment values were split on ',' by hand: glob()/choice() were 'not a task'."""
    header, _ = _dry_run(pipeline_out, *PIPELINE_TINY, *overrides)
    assert f"({n_jobs} job(s); nothing was run)" in header
    assert not any(pipeline_out.iterdir())


def test_a_glob_that_matches_no_task_is_refused(pipeline_out):
    proc = run_pipeline(pipeline_out, *PIPELINE_TINY, "task=glob(nope*)", "--dry-run", multirun=True, check=False)
    assert proc.returncode == 2 and "the sweep has no jobs" in proc.stderr and "Traceback" not in proc.stderr
