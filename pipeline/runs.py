"""The run table: every run indexed in ``<paths.out>/runs/runs.parquet``, and its command line.

One row per task of a run: run_id (the run folder relative to paths.out), time, label, task,
experiment, overrides, config_hash, git revision, headline metrics, run_dir. Rows are
appended under an fcntl lock and the file is replaced atomically, so concurrent jobs of a
sweep never lose a row.

    python -m pipeline.runs                           # the last runs
    python -m pipeline.runs --task pendulum --where "cost_mean < -1" --last 5
    python -m pipeline.runs compare RUN_ID RUN_ID     # metrics and config side by side
    python -m pipeline.runs --out /tmp/x              # the table under another paths.out
"""

# (python -m pipeline.* imports the package pipeline first: one BLAS thread, before numpy)

import argparse
import json
import sys
from pathlib import Path

import polars as pl
import yaml

from pipeline import paths as P
from pipeline.cache import file_lock

_SHOW = ["run_id", "time", "label", "trials", "cost_mean", "cost_sd", "t_up_mean", "t_up_sd",
         "success_rate", "open_time_mean", "converged", "overrides"]


def append_runs(paths: P.Paths, rows: list[dict]) -> None:
    """Append rows to the run table, atomically and under a lock."""
    if not rows:
        return
    table = paths.run_table
    table.parent.mkdir(parents=True, exist_ok=True)
    new = pl.DataFrame(rows, infer_schema_length=None)
    with file_lock(paths.run_table_lock):
        frame = pl.concat([pl.read_parquet(table), new], how="diagonal_relaxed") if table.exists() else new
        tmp = table.with_name(f".{table.name}.tmp")
        frame.write_parquet(tmp)
        tmp.replace(table)


def read_runs(out: str | Path | None = None) -> pl.DataFrame:
    """The run table under paths.out (default: the project root); empty if none yet."""
    paths = P.Paths.under(out or P.PROJECT_ROOT)
    if not paths.run_table.exists():
        return pl.DataFrame()
    return pl.read_parquet(paths.run_table)


def select(frame: pl.DataFrame, task: str | None = None, where: str | None = None,
           last: int | None = None) -> pl.DataFrame:
    """Filter by task (or label) and a SQL condition on the columns, e.g. "cost_mean < -1"."""
    if frame.is_empty():
        return frame
    if task:
        frame = frame.filter((pl.col("task") == task) | (pl.col("label") == task))
    if where:
        frame = frame.filter(pl.sql_expr(where))
    if last:
        frame = frame.tail(last)
    return frame


def _flatten(doc, prefix="") -> dict:
    out = {}
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.update(_flatten(v, f"{prefix}{k}."))
    else:
        out[prefix[:-1]] = json.dumps(doc) if isinstance(doc, list) else doc
    return out


def compare(frame: pl.DataFrame, run_ids: list[str]) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(metrics, config differences) of some runs, one column per run (and task label)."""
    rows = frame.filter(pl.col("run_id").is_in(run_ids))
    missing = set(run_ids) - set(rows["run_id"].to_list()) if not rows.is_empty() else set(run_ids)
    if missing:
        raise SystemExit(f"unknown run id(s): {', '.join(sorted(missing))} (see python -m pipeline.runs)")
    metric_cols = [c for c in _SHOW if c not in ("run_id", "label") and c in rows.columns]
    metrics = {"field": metric_cols}
    configs = {}
    for r in rows.iter_rows(named=True):
        name = f"{r['run_id']} [{r['label']}]"
        metrics[name] = [None if r[c] is None else f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c])
                         for c in metric_cols]
        cfg_path = Path(r["run_dir"]) / P.RUN_CONFIG
        configs[name] = _flatten(yaml.safe_load(cfg_path.read_text())) if cfg_path.exists() else {}
    keys = sorted(set().union(*[set(c) for c in configs.values()])) if configs else []
    differing = [k for k in keys if not k.startswith("paths.")
                 and len({json.dumps(c.get(k), default=str) for c in configs.values()}) > 1]
    diff = {"key": differing}
    for name, c in configs.items():
        diff[name] = [None if c.get(k) is None else str(c.get(k)) for k in differing]
    return pl.DataFrame(metrics), pl.DataFrame(diff)


def _print(frame: pl.DataFrame) -> None:
    with pl.Config(tbl_rows=200, tbl_cols=30, fmt_str_lengths=60, tbl_width_chars=250,
                   float_precision=3, tbl_hide_dataframe_shape=True, tbl_hide_column_data_types=True):
        print(frame)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.runs", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", nargs="?", default="list", choices=["list", "compare"])
    parser.add_argument("run_ids", nargs="*", help="compare: the run ids to put side by side")
    parser.add_argument("--out", default=None, help="paths.out of the runs (default: the project root)")
    parser.add_argument("--task", default=None, help="only this task (or task label)")
    parser.add_argument("--where", default=None, help='a SQL condition, e.g. "cost_mean < -1 AND trials = 20"')
    parser.add_argument("--last", type=int, default=20, help="show the last N rows (0 = all)")
    parser.add_argument("--all-columns", action="store_true", help="show every column")
    args = parser.parse_args(argv)
    frame = read_runs(args.out)
    if frame.is_empty():
        print(f"no runs recorded under {P.Paths.under(args.out or P.PROJECT_ROOT).run_table}")
        return 0
    if args.command == "compare":
        if len(args.run_ids) < 2:
            parser.error("compare needs at least two run ids")
        metrics, diff = compare(frame, args.run_ids)
        _print(metrics)
        print("config keys that differ:" if not diff.is_empty() else "configs are identical (apart from paths)")
        if not diff.is_empty():
            _print(diff)
        return 0
    try:
        frame = select(frame, args.task, args.where, args.last or None)
    except Exception as e:  # noqa: BLE001 - a user's bad --where expression
        print(f"--where: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    if not args.all_columns:
        frame = frame.select([c for c in _SHOW if c in frame.columns and frame[c].null_count() < len(frame)])
    _print(frame)
    return 0


if __name__ == "__main__":
    sys.exit(main())
