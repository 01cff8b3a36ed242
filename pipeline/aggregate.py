"""Aggregate a sweep from the files its jobs wrote (Hydra callbacks see no job results
across processes, so the jobs' run folders are the only record).

    python -m pipeline.aggregate multirun/2025-01-01/12-00-00_000000

reads every ``<job>/metrics.parquet`` and ``<job>/summary.json`` under the folder, adds the
job's overrides as columns (``noise.level``, ...), and writes

    <folder>/aggregate.parquet          one row per (job, task label, trial)
    <folder>/aggregate_summary.parquet  one row per (job, task label): the summary entry

It runs by itself at the end of every multirun (`AggregateCallback`, conf/config.yaml).
"""

# (python -m pipeline.* imports the package pipeline first: one BLAS thread, before numpy)

import argparse
import json
import logging
import sys
from pathlib import Path

import polars as pl
import yaml
from hydra.experimental.callback import Callback

from pipeline import paths as P

log = logging.getLogger("pipeline")


def _override_columns(overrides: list[str]) -> dict:
    """{key: value} of a job's overrides, values parsed as YAML scalars (0.1 -> float)."""
    out = {}
    for text in overrides:
        key, _, value = text.lstrip("+~").partition("=")
        if key and not key.startswith("hydra"):
            try:
                parsed = yaml.safe_load(value)
            except yaml.YAMLError:
                parsed = value
            out[key] = parsed if isinstance(parsed, (int, float, str, bool)) else value
    return out


def aggregate(folder: str | Path) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(per-trial rows, per-job summary rows) of the jobs under `folder`, also written there."""
    folder = Path(folder)
    trials, summaries = [], []
    for summary_path in sorted(folder.rglob(P.RUN_SUMMARY)):
        job = summary_path.parent
        if job == folder or not (job / P.RUN_METRICS).exists():
            continue
        summary = json.loads(summary_path.read_text())
        job_id = job.relative_to(folder).as_posix()
        cols = _override_columns(summary.get("overrides", []))
        extra = [pl.lit(job_id).alias("job")] + [pl.lit(v).alias(k) for k, v in cols.items()]
        trials.append(pl.read_parquet(job / P.RUN_METRICS).with_columns(extra))
        for entry in summary["tasks"]:
            row = {"job": job_id, **cols}
            row.update({k: v for k, v in entry.items() if not isinstance(v, (dict, list))})
            summaries.append(row)
    if not trials:
        raise FileNotFoundError(f"no job folders with {P.RUN_SUMMARY} and {P.RUN_METRICS} under {folder}")
    per_trial = pl.concat(trials, how="diagonal_relaxed")
    per_job = pl.DataFrame(summaries, infer_schema_length=None)
    for frame, name in ((per_trial, P.AGGREGATE), (per_job, P.AGGREGATE_SUMMARY)):
        tmp = folder / f".{name}.tmp"
        frame.write_parquet(tmp)
        tmp.replace(folder / name)
    return per_trial, per_job


class AggregateCallback(Callback):
    """At the end of a multirun, aggregate the sweep folder (in the launching process)."""

    def on_multirun_end(self, config, **kwargs) -> None:
        folder = Path(config.hydra.sweep.dir)
        try:
            _, per_job = aggregate(folder)
        except FileNotFoundError as e:
            log.warning(f"aggregate: {e}")
            return
        show = [c for c in ("job", "label", "trials", "cost_mean", "cost_sd", "t_up_mean", "t_up_sd",
                            "success_rate") if c in per_job.columns]
        varying = [c for c in per_job.columns if "." in c and not c.startswith("paths.")
                   and per_job[c].n_unique() > 1]  # the swept keys
        with pl.Config(tbl_rows=100, tbl_cols=20, float_precision=3, tbl_hide_dataframe_shape=True,
                       tbl_width_chars=160, tbl_hide_column_data_types=True):
            print(per_job.select(list(dict.fromkeys(show[:2] + varying + show[2:]))))
        print(f"sweep aggregate: {folder / P.AGGREGATE}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.aggregate", description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", help="a multirun folder (hydra.sweep.dir)")
    args = parser.parse_args(argv)
    try:
        per_trial, per_job = aggregate(args.folder)
    except FileNotFoundError as e:
        print(e, file=sys.stderr)
        return 1
    with pl.Config(tbl_rows=100, tbl_cols=20, float_precision=3, tbl_hide_dataframe_shape=True):
        print(per_job)
    print(Path(args.folder) / P.AGGREGATE)
    return 0


if __name__ == "__main__":
    sys.exit(main())
