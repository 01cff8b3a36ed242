"""Aggregate a sweep from the files its jobs wrote (Hydra callbacks see no job results
across processes, so the jobs' run folders are the only record).

    python -m pipeline.aggregate multirun/2025-01-01/12-00-00_000000

A sweep folder is one Hydra made for a multirun: ``multirun.yaml`` at its top and one
folder per job with Hydra's ``.hydra/`` (``0/``, ``1/``, ...). Any other folder is refused
(exit status 2). Reads each job's ``metrics.parquet`` and ``summary.json`` (nothing else below
the folder), adds the job's overrides as columns (``noise.level``, ..., typed as in the run
table: `pipeline.runs.param_frame`), and writes

    <folder>/aggregate.parquet          one row per (job, task label, trial)
    <folder>/aggregate_summary.parquet  one row per (job, task label): the summary entry

Jobs that failed or did not finish are left out and counted; damaged jobs (an unreadable
summary.json or metrics.parquet), folders with run records but no ``.hydra/`` and job folders
of an earlier sweep into the same folder (`stale_jobs`) are left out with a warning naming them. The ``policy`` and ``evaluation`` columns are relative to each
job's folder. It runs by itself at the end of every multirun (`AggregateCallback`,
conf/config.yaml).
"""

# (python -m pipeline.* imports the package pipeline first: one BLAS thread, before numpy)

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import polars as pl
from hydra.experimental.callback import Callback

from pipeline import io
from pipeline import paths as P
from pipeline.runs import param_frame, parse_overrides, run_params

log = logging.getLogger("pipeline")

SWEEP_MARKER = "multirun.yaml"  # Hydra writes it at the top of a sweep folder before the jobs start


class AggregateError(ValueError):
    """The folder is not a sweep, or none of its jobs finished."""


def _job_order(job: str):
    return [(0, int(p), "") if p.isdigit() else (1, 0, p) for p in job.split("/")]


def sweep_jobs(folder: str | Path) -> list[Path]:
    """The job folders of a sweep folder (those with Hydra's ``.hydra/``), in job order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise AggregateError(f"{folder} is not a folder: give a sweep folder (hydra.sweep.dir), "
                             "e.g. multirun/<date>/<time>")
    if not (folder / SWEEP_MARKER).is_file():
        raise AggregateError(f"{folder} is not a sweep folder (no {SWEEP_MARKER} at its top): give the "
                             "folder of one multirun (hydra.sweep.dir), e.g. multirun/<date>/<time>")
    jobs = {hydra.parent for hydra in folder.rglob(".hydra") if hydra.is_dir() and hydra.parent != folder}
    return sorted(jobs, key=lambda j: _job_order(j.relative_to(folder).as_posix()))


_RUN_RECORDS = (P.RUN_SUMMARY, P.RUN_METRICS, P.RUN_PROVENANCE, P.RUN_ERROR)


def folders_without_hydra(folder: str | Path, jobs: list[Path] | None = None) -> list[Path]:
    """Folders below a sweep folder that hold run records (summary.json, metrics.parquet,
    provenance.json, error.json) but no Hydra ``.hydra/`` (a job whose .hydra/ was deleted, a
    run folder copied in by hand), outside the job folders `jobs`: not read, only named."""
    folder = Path(folder)
    known = set(sweep_jobs(folder) if jobs is None else jobs)
    found = set()
    for name in _RUN_RECORDS:
        for hit in folder.rglob(name):
            parent = hit.parent
            if parent == folder or parent in known or any(p in known for p in parent.parents):
                continue
            if any(part.startswith(".") for part in parent.relative_to(folder).parts):  # .submitit/, ...
                continue
            found.add(parent)
    return sorted(found, key=lambda j: _job_order(j.relative_to(folder).as_posix()))


def sweep_plan(folder: str | Path) -> dict[str, list[str]] | None:
    """{job folder: its overrides} of the jobs a sweep was to make, from its multirun.yaml (the
    basic sweeper's product of the command line's and the config's sweeps, the command line
    winning; jobs named by their number, Hydra's default subdir), or None where that cannot be
    told (another sweeper or subdir, a file that does not parse)."""
    from omegaconf import OmegaConf

    from pipeline.__main__ import jobs
    from pipeline.config import override_keys

    try:
        cfg = OmegaConf.to_container(OmegaConf.load(Path(folder) / SWEEP_MARKER).hydra, resolve=False)
        if "BasicSweeper" not in str(cfg["sweeper"]["_target_"]) or cfg["sweep"]["subdir"] != "${hydra.job.num}":
            return None
        given = [str(o) for o in cfg["overrides"]["task"]]
        params = cfg["sweeper"].get("params") or {}
        keys = override_keys(given)
        own = [f"{k}={v}" for k, v in params.items() if str(k) not in keys]
        return {str(i): job for i, job in enumerate(jobs(own + given))}
    except Exception:  # noqa: BLE001 - any failure here only means the check is not made
        return None


def planned_jobs(folder: str | Path) -> list[str] | None:
    """The job folders a sweep was to make (`sweep_plan`), or None where that cannot be told."""
    plan = sweep_plan(folder)
    return None if plan is None else list(plan)


def stale_jobs(folder: str | Path, plan: dict[str, list[str]] | None,
               jobs: list[Path] | None = None) -> list[Path]:
    """The job folders of a sweep folder (`jobs`, default `sweep_jobs`) that are no jobs of its
    plan (`sweep_plan` of the folder): left by an earlier sweep into the same hydra.sweep.dir with
    a larger grid (a folder the plan does not name), or with other values for a job this sweep did
    not start (its .hydra/overrides.yaml are not the plan's for it). [] where the plan cannot be
    told (None)."""
    import yaml

    if plan is None:
        return []
    folder = Path(folder)
    stale = []
    for job in sweep_jobs(folder) if jobs is None else jobs:
        name = job.relative_to(folder).as_posix()
        if name not in plan:
            stale.append(job)
            continue
        try:
            theirs = yaml.safe_load((job / ".hydra" / "overrides.yaml").read_text())
        except (OSError, yaml.YAMLError):  # not told: the job stays
            continue
        if isinstance(theirs, list) and parse_overrides(theirs) != parse_overrides(plan[name]):
            stale.append(job)
    return stale


def stale_warning(folder: Path, stale: list[Path], what: str, plan: dict[str, list[str]]) -> str:
    """The one line that names a sweep folder's stale job folders (`stale_jobs` against `plan`)."""
    names = ", ".join(j.relative_to(folder).as_posix() for j in stale)
    return (f"{what}: {len(stale)} job folder(s) of {folder} are no jobs of this sweep (its multirun.yaml "
            f"plans {len(plan)}): left by an earlier sweep into the same hydra.sweep.dir, left "
            f"out: {names}; fix: give each sweep its own hydra.sweep.dir (or delete those folders)")


def aggregate(folder: str | Path) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(per-trial rows, per-job summary rows) of a sweep's finished jobs, also written there.
    A job's ``policy`` and ``evaluation`` columns stay relative to its own folder
    (``<folder>/<job>/policies/...``)."""
    per_trial, per_job, _ = _aggregate(folder)
    return per_trial, per_job


def _swept(params: list[dict]) -> list[str]:
    """The keys of the jobs' overrides whose values differ between the jobs, in order."""
    keys = dict.fromkeys(k for p in params for k in p if k != "job")
    return [k for k in keys if len({json.dumps(p.get(k), sort_keys=True, default=str) for p in params}) > 1]


def _aggregate(folder: str | Path) -> tuple[pl.DataFrame, pl.DataFrame, list[str]]:
    """`aggregate`, and the swept keys (`_swept`)."""
    folder = Path(folder)
    jobs = sweep_jobs(folder)
    orphans = folders_without_hydra(folder, jobs)
    if orphans:
        names = ", ".join(o.relative_to(folder).as_posix() for o in orphans)
        log.warning(f"aggregate: {len(orphans)} folder(s) of {folder} hold run records but no .hydra/ "
                    f"(Hydra's record of a job), left out: {names}; fix: run those jobs again (or put "
                    f"their .hydra/ back)")
    plan = sweep_plan(folder)  # (read once: the stale jobs and the jobs that never started)
    stale = stale_jobs(folder, plan, jobs)
    if stale:
        log.warning(stale_warning(folder, stale, "aggregate", plan))
        jobs = [j for j in jobs if j not in stale]
    trials, summaries, params, unfinished, damaged = [], [], [], [], []
    for job in jobs:
        job_id = job.relative_to(folder).as_posix()
        if not ((job / P.RUN_SUMMARY).is_file() and (job / P.RUN_METRICS).is_file()):
            unfinished.append(job_id)
            continue
        try:
            summary = json.loads((job / P.RUN_SUMMARY).read_text())
            metrics = pl.read_parquet(job / P.RUN_METRICS)
            entries = list(summary["tasks"])
        except (OSError, ValueError, KeyError, TypeError, pl.exceptions.PolarsError) as e:
            # a damaged file (truncated, edited, half-copied): left out, with a warning
            damaged.append(f"{job_id} ({type(e).__name__})")
            continue
        params.append({"job": job_id, **run_params(summary.get("overrides", []), job)})
        trials.append(metrics.with_columns(pl.lit(job_id).alias("job")))
        for entry in entries:
            row = {"job": job_id}
            row.update({k: v for k, v in entry.items() if not isinstance(v, (dict, list))})
            summaries.append(row)
    if not trials:
        raise AggregateError(f"no finished job in the sweep folder {folder} ({len(jobs)} job folder(s), "
                             f"none with {P.RUN_SUMMARY} and {P.RUN_METRICS})")
    if unfinished:
        log.warning(f"aggregate: {len(unfinished)} job(s) of {folder} failed or did not finish, left out: "
                    f"{', '.join(unfinished)}")
    planned = None if plan is None else list(plan)
    present = {job.relative_to(folder).as_posix() for job in jobs}
    missing = [j for j in planned or [] if j not in present]
    if missing:
        log.warning(f"aggregate: {len(missing)} of the {len(planned)} job(s) of {folder} never started (no "
                    f"job folder), left out: {', '.join(missing)}; fix: run the sweep's command again "
                    f"(the finished jobs' stages are cached)")
    if damaged:
        log.warning(f"aggregate: {len(damaged)} job(s) of {folder} have an unreadable {P.RUN_SUMMARY} or "
                    f"{P.RUN_METRICS}, left out: {', '.join(damaged)}; fix: run those jobs again")
    by_job = param_frame(params)
    per_trial = pl.concat(trials, how="diagonal_relaxed")
    per_job = pl.DataFrame(summaries, infer_schema_length=None)
    # an override that is also a column of the results (task=..., trials=...): the results' value stays
    per_trial = per_trial.join(by_job.drop([c for c in per_trial.columns if c != "job"], strict=False),
                               on="job", how="left", maintain_order="left")
    keys = by_job.drop([c for c in per_job.columns if c != "job"], strict=False)
    per_job = keys.join(per_job, on="job", how="right", maintain_order="right")
    per_job = per_job.select("job", *[c for c in per_job.columns if c != "job"])
    io.write_parquet(folder / P.AGGREGATE, per_trial)
    io.write_parquet(folder / P.AGGREGATE_SUMMARY, per_job)
    return per_trial, per_job, _swept(params)


class AggregateCallback(Callback):
    """At the end of a multirun, aggregate the sweep folder (in the launching process)."""

    def on_multirun_end(self, config, **kwargs) -> None:
        folder = Path(config.hydra.sweep.dir)
        try:
            _, per_job, swept = _aggregate(folder)
        except AggregateError as e:
            log.warning(f"aggregate: {e}")
            return
        _print(per_job, swept)
        print(f"sweep aggregate: {folder / P.AGGREGATE}")


def _print(per_job: pl.DataFrame, swept=()) -> None:
    """The headline columns of a sweep: job, label, the swept keys (the dotted columns that
    vary, and the keys of `swept`: seed, experiment, task, ...), the metrics."""
    show = [c for c in ("job", "label", "trials", "cost_mean", "cost_sd", "t_up_mean", "t_up_sd",
                        "success_rate", "td_rmse_heldout") if c in per_job.columns
            and per_job[c].null_count() < len(per_job)]  # (a task on a user's file has no cost)
    varying = [c for c in per_job.columns if ("." in c or c in swept) and not c.startswith("paths.")
               and per_job[c].n_unique() > 1]  # the swept keys, as typed (1e-06, not 0.000)
    table = per_job.with_columns(pl.col(c).map_elements(lambda v: f"{v:g}", return_dtype=pl.Utf8)
                                 for c in varying if per_job[c].dtype.is_float())
    with pl.Config(tbl_rows=100, tbl_cols=20, float_precision=3, tbl_hide_dataframe_shape=True,
                   tbl_width_chars=160, tbl_hide_column_data_types=True):
        print(table.select(list(dict.fromkeys(show[:2] + varying + show[2:]))))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.aggregate", description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", help="a multirun folder (hydra.sweep.dir)")
    args = parser.parse_args(argv)
    try:
        per_trial, per_job, swept = _aggregate(args.folder)
    except AggregateError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    _print(per_job, swept)
    print(Path(args.folder) / P.AGGREGATE)
    return 0


if __name__ == "__main__":
    sys.exit(main())
