"""The run table: every run indexed in ``<paths.out>/runs/runs.parquet``, and its command line.

One row per task of a run (see `SCHEMA`): run_id (the run folder relative to paths.out),
time, duration_s, status (ok, failed, interrupted) and error, sweep_id, label, task,
overrides, one ``param.<key>`` column per overridden key, git revision, headline metrics,
run_dir. Rows are appended under an fcntl lock and the file is replaced atomically (write,
fsync, rename, fsync the folder), so concurrent jobs of a sweep never lose a row and a crash
leaves the old table or the new one. A damaged table is moved aside and rebuilt from the run
folders, which are the record; the table is an index of them.

    python -m pipeline.runs                                # the last runs
    python -m pipeline.runs --task pendulum --where "cost_mean < -1" --last 5
    python -m pipeline.runs --sort cost_mean --columns run_id,param.noise.level,cost_mean
    python -m pipeline.runs --best cost_mean               # per sweep (and task label): the lowest
    python -m pipeline.runs --best t_up_mean --max         # ... or the highest
    python -m pipeline.runs --format md                    # table, csv, md or json
    python -m pipeline.runs compare RUN_ID RUN_ID          # metrics and config side by side
    python -m pipeline.runs plot SWEEP --x noise.level --y cost_mean   # PNG + PDF, s.d. bars
    python -m pipeline.runs show RUN_ID                    # summary, policy files, how to load them
    python -m pipeline.runs rebuild                        # the table again from the run folders
    python -m pipeline.runs export-mlflow [--sweep SWEEP]  # into <paths.out>/mlruns (optional extra)
    python -m pipeline.runs --out /tmp/x                   # the table under another paths.out
"""

# (python -m pipeline.* imports the package pipeline first: one BLAS thread, before numpy)

from __future__ import annotations

import argparse
import datetime as _dt
import errno as _errno
import fnmatch
import io as _stdio
import json
import math
import os
import re
import sys
import time
import warnings
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import polars as pl
import yaml

from pipeline import io
from pipeline import paths as P
from pipeline.cache import file_lock

# =============================================================================================
# The schema: one type per column, whatever wrote the row
# =============================================================================================

SCHEMA: dict[str, pl.DataType] = {
    "run_id": pl.Utf8,          # the run folder relative to paths.out
    "time": pl.Utf8,            # start, ISO 8601 with the UTC offset
    "duration_s": pl.Float64,   # start to the end of the run's records
    "status": pl.Utf8,          # ok, failed, interrupted
    "error": pl.Utf8,           # failed: "<type>: <first line of the message>"
    "sweep_id": pl.Utf8,        # the multirun folder relative to paths.out; null for single runs
    "label": pl.Utf8,
    "task": pl.Utf8,
    "experiment": pl.Utf8,
    "overrides": pl.Utf8,       # the command line's overrides, space-separated
    "config_hash": pl.Utf8,     # hash of the resolved config without paths and of the kernels (records.config_hash)
    "git_revision": pl.Utf8,
    "git_dirty": pl.Boolean,
    "trials": pl.Int64,
    "cost_mean": pl.Float64,
    "cost_sd": pl.Float64,
    "t_up_mean": pl.Float64,
    "t_up_sd": pl.Float64,
    "success_rate": pl.Float64,
    "open_time_mean": pl.Float64,
    "open_time_sd": pl.Float64,
    "converged": pl.Int64,      # how many trials' fits converged
    "n_models_mean": pl.Float64,
    "td_rmse_heldout": pl.Float64,
    "computed": pl.Int64,       # stages computed (not taken from the cache)
    "run_dir": pl.Utf8,
}
METRICS = ("trials", "cost_mean", "cost_sd", "t_up_mean", "t_up_sd", "success_rate", "open_time_mean",
           "open_time_sd", "converged", "n_models_mean", "td_rmse_heldout")
STATUSES = ("ok", "failed", "interrupted")
PARAM = "param."  # prefix of the per-parameter columns: param.noise.level, param.task, ...
# Overridden keys whose values are counts: Int64. Every other numeric key is Float64, booleans
# are Boolean, anything else (names, lists, interpolations) Utf8.
INT_PARAMS = frozenset({"trials", "seed", "data.n_episodes", "data.n_steps", "data.n_samples", "data.hold",
                        "data.episodes_factor", "model.max_iter", "eval.control_every"})
_NOT_PARAMS = ("hydra", "paths")  # overrides that say where, not what

_SHOW = ["run_id", "time", "status", "label", "trials", "cost_mean", "cost_sd", "t_up_mean", "t_up_sd",
         "success_rate", "open_time_mean", "converged"]


class RunTableWarning(UserWarning):
    """Something about the run table the user should know, that does not stop the command."""


class RunTableError(OSError):
    """The run table could not be written (errno kept: ENOSPC, EROFS, ...)."""


class UsageError(ValueError):
    """A bad argument of the command line (an unknown column, run or sweep): one line, exit 2."""


# =============================================================================================
# Rows from a run folder's records
# =============================================================================================


def parse_overrides(overrides) -> dict[str, Any]:
    """{key: value} of Hydra overrides, values typed by Hydra's own grammar (``0.1`` a float,
    ``1e-6`` a float, ``true`` a bool, ``[1,2]`` a list, anything else a string). Deletions
    (``~key``) and ``hydra.*`` keys are left out; ``+key`` / ``++key`` count as ``key``."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    out: dict[str, Any] = {}
    for text in overrides or []:
        text = str(text)
        try:
            o = parser.parse_override(text)
            if o.is_delete():
                continue
            key, value = o.key_or_group, o.value()
            if o.is_sweep_override():  # a sweep value where one run was expected: keep the text
                value = text.partition("=")[2]
        except Exception:  # noqa: BLE001 - not Hydra's grammar: keep the text
            key, _, value = text.lstrip("+~").partition("=")
        if key and key.split(".")[0] != "hydra":
            out[key] = value
    return out


def _interpolation(value) -> bool:
    return isinstance(value, str) and "${" in value


def run_params(overrides, run_dir: str | Path | None = None) -> dict[str, Any]:
    """`parse_overrides` of a run's overrides, each interpolation (``model.sigma2=${model.gamma}``,
    ``name=s${seed}``) replaced by the value the run ran with: from its resolved config.yaml, else
    from Hydra's .hydra/config.yaml where that resolves; kept as text where neither tells (no
    `run_dir`, a run that failed before writing its config)."""
    params = parse_overrides(overrides)
    if run_dir is None or not any(_interpolation(v) for v in params.values()):
        return params
    from omegaconf import DictConfig, ListConfig, OmegaConf

    configs = []
    for f in (Path(run_dir) / P.RUN_CONFIG, Path(run_dir) / ".hydra" / "config.yaml"):
        try:
            configs.append(OmegaConf.load(f)) if f.is_file() else None
        except Exception:  # noqa: BLE001 - an unreadable config tells nothing
            pass
    for key, value in params.items():
        for cfg in configs if _interpolation(value) else ():
            try:
                found = OmegaConf.select(cfg, key.split("@")[0])
            except Exception:  # noqa: BLE001 - an interpolation only Hydra resolves (${hydra:...})
                continue
            if isinstance(found, ListConfig):
                found = OmegaConf.to_container(found, resolve=True)
            if found is not None and not isinstance(found, DictConfig) and not _interpolation(found):
                params[key] = found
                break
    return params


def param_columns(overrides, run_dir: str | Path | None = None) -> dict[str, Any]:
    """The ``param.<key>`` values of a run's overrides (paths.* and hydra.* left out), an
    interpolation as the run resolved it (`run_params`)."""
    return {f"{PARAM}{k}": v for k, v in run_params(overrides, run_dir).items()
            if k.split(".")[0] not in _NOT_PARAMS}


def as_typed(override: str) -> str:
    """An override as typed: Hydra's basic sweeper hands each job an interpolation escaped by
    its grammar (``model.sigma2=$\\{model.gamma\\}`` for ``model.sigma2=${model.gamma}``); that
    escaping is undone. Any other override is returned as it is."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    key, eq, text = override.partition("=")
    if not eq or "\\" not in text:
        return override
    try:
        o = OverridesParser.create().parse_override(override)
        value = None if o.is_sweep_override() else o.value()
        escaped = o.get_value_element_as_str() if _interpolation(value) else None
    except Exception:  # noqa: BLE001 - not Hydra's grammar: as it is
        return override
    if escaped == text:  # exactly Hydra's escaping of the value
        return f"{key}={value}"
    return override


def sweep_id(run_dir: str | Path, out: str | Path) -> str | None:
    """The sweep folder of a job (the nearest folder above it with Hydra's ``multirun.yaml``),
    relative to `out` (absolute if outside); None for a single run."""
    run_dir, out = Path(run_dir).resolve(), Path(out).resolve()
    for folder in run_dir.parents:
        if (folder / "multirun.yaml").is_file():
            try:
                return folder.relative_to(out).as_posix()
            except ValueError:
                return folder.as_posix()
        if folder == out or folder == folder.parent:
            return None
    return None


def _run_id(run_dir: Path, out: Path) -> str:
    try:
        return run_dir.resolve().relative_to(out.resolve()).as_posix()
    except ValueError:
        return run_dir.resolve().as_posix()


def _parse_time(text) -> float | None:
    try:
        return _dt.datetime.fromisoformat(str(text)).timestamp()
    except (TypeError, ValueError):
        return None


def _iso(seconds: float) -> str:
    return _dt.datetime.fromtimestamp(seconds).astimezone().strftime("%Y-%m-%dT%H:%M:%S%z")


def _plain(value):
    """numpy scalars as Python values; NaN as None."""
    if hasattr(value, "item") and not isinstance(value, (list, dict)):
        value = value.item()
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def _hydra_started(run_dir: Path) -> float | None:
    """When Hydra set up the job (its .hydra/ files are written before the task starts)."""
    f = run_dir / ".hydra" / "hydra.yaml"
    return f.stat().st_mtime if f.is_file() else None


def table_rows(summary: dict | None, provenance: dict | None, run_dir: str | Path, out: str | Path, *,
               error: dict | None = None, finished: float | None = None) -> list[dict]:
    """The run-table rows of one run folder, from its records as written (dicts of
    ``summary.json``, ``provenance.json`` and ``error.json``; any may be None).

    A summary gives status ok and one row per task; else an error gives its status (failed)
    and one row; else the run is interrupted (one row). `finished`: the end time (seconds
    since the epoch; default now) for duration_s, if the records do not hold it.
    """
    run_dir, out = Path(run_dir).resolve(), Path(out).resolve()
    prov = provenance or {}
    doc = summary or error or {}
    overrides = doc.get("overrides", prov.get("overrides"))
    if overrides is None:
        hydra_overrides = run_dir / ".hydra" / "overrides.yaml"
        overrides = yaml.safe_load(hydra_overrides.read_text()) if hydra_overrides.is_file() else []
    overrides = [str(o) for o in overrides or []]
    started_text = prov.get("time") or (error or {}).get("started")
    started = _hydra_started(run_dir) or _parse_time(started_text)  # Hydra's: to the microsecond
    duration = doc.get("duration_s", prov.get("duration_s"))
    if duration is None and started is not None:
        duration = max(0.0, (finished if finished is not None else time.time()) - started)
    git = prov.get("git") or {}
    base = {
        "run_id": doc.get("run_id") or prov.get("run_id") or _run_id(run_dir, out),
        "time": started_text or (_iso(started) if started is not None else None),
        "duration_s": duration,
        "sweep_id": sweep_id(run_dir, out),
        "experiment": doc.get("experiment", prov.get("experiment")),
        "overrides": " ".join(as_typed(o) for o in overrides),
        "git_revision": git.get("revision"), "git_dirty": git.get("dirty"),
        "run_dir": str(run_dir),
        **param_columns(overrides, run_dir),
    }
    hashes = prov.get("config_hash") or {}
    tasks = prov.get("tasks") or {}
    if summary is not None:
        rows = []
        for entry in summary.get("tasks") or []:
            label = entry.get("label")
            rows.append({**base, "status": "ok", "error": None, "label": label, "task": entry.get("task"),
                         "config_hash": hashes.get(label), "computed": (tasks.get(label) or {}).get("computed"),
                         **{k: _plain(entry.get(k)) for k in METRICS}})
        return rows
    hydra_label, hydra_task = _hydra_task(run_dir)
    if error is not None:
        base["time"] = base["time"] or error.get("time")
        return [{**base, "status": error.get("status", "failed"), "error": error_line(error),
                 "label": error.get("label") or hydra_label, "task": error.get("task") or hydra_task,
                 "config_hash": error.get("config_hash") or (next(iter(hashes.values())) if len(hashes) == 1 else None)}]
    label = next(iter(tasks), None) or hydra_label
    return [{**base, "status": "interrupted", "error": None, "label": label, "task": hydra_task,
             "config_hash": hashes.get(label)}]


def error_line(error: dict) -> str:
    """"<type>: <message>" of an error.json document."""
    kind, message = error.get("type"), error.get("message") or ""
    return f"{kind}: {message}" if kind and message else kind or message


def _hydra_task(run_dir: Path) -> tuple[str | None, str | None]:
    """(label, task name) from the job's .hydra/config.yaml, for a run that left no summary."""
    f = run_dir / ".hydra" / "config.yaml"
    try:
        doc = yaml.safe_load(f.read_text()) if f.is_file() else None
    except (OSError, yaml.YAMLError):
        return None, None
    if not isinstance(doc, dict):
        return None, None
    task = doc.get("task")
    task = task.get("name") if isinstance(task, dict) and isinstance(task.get("name"), str) else None
    name = doc.get("name")
    return (name if isinstance(name, str) else task), task


def _read_json(path: Path):
    try:
        return json.loads(path.read_text()) if path.is_file() else None
    except (OSError, ValueError):
        return None


def rows_from_run_folder(run_dir: str | Path, out: str | Path) -> list[dict]:
    """The rows of a run folder from its files; [] if it holds no run records."""
    run_dir = Path(run_dir)
    summary, provenance, error = (_read_json(run_dir / name) for name in
                                  (P.RUN_SUMMARY, P.RUN_PROVENANCE, P.RUN_ERROR))
    if summary is None and provenance is None and error is None and not (run_dir / ".hydra").is_dir():
        return []
    end = run_dir / (P.RUN_SUMMARY if summary is not None else P.RUN_ERROR)
    finished = end.stat().st_mtime if end.is_file() else None
    if finished is None:  # interrupted: the last file it wrote
        stamps = [p.stat().st_mtime for p in run_dir.iterdir() if p.is_file()]
        finished = max(stamps) if stamps else None
    return table_rows(summary, provenance, run_dir, out, error=error, finished=finished)


_RECORDS = (P.RUN_SUMMARY, P.RUN_PROVENANCE, P.RUN_ERROR)


def run_folders(out: str | Path) -> list[Path]:
    """Every run folder under `out`. Under ``outputs/`` and ``multirun/`` (Hydra's defaults): a
    folder with a summary.json, provenance.json, error.json or Hydra's .hydra/ (a job that
    started). Anywhere else under `out` (a hydra.run.dir or hydra.sweep.dir given on the command
    line): a folder with Hydra's .hydra/ and one of those files. Not searched: hidden folders
    (.cache/, .git/, .venv/, .submitit/, ...), the cache, datasets/, reports/, runs/ and mlruns/ of
    `out`, and a run folder's policies/ and rollouts/."""
    out = Path(out)
    layout = P.Paths.under(out)
    skip = {layout.cache, layout.datasets, layout.reports, layout.runs, layout.out / MLFLOW_DIR}
    found = []
    for top, dirs, files in os.walk(layout.out):
        here = Path(top)
        rel = here.relative_to(layout.out).parts
        hydra, records = ".hydra" in dirs, any(name in files for name in _RECORDS)
        run = (hydra or records) if rel and rel[0] in ("outputs", "multirun") else (hydra and records)
        if run:
            found.append(out / Path(*rel) if rel else out)
        dirs[:] = [d for d in dirs if not d.startswith(".") and here / d not in skip
                   and not ((hydra or records) and d in (P.RUN_POLICY_DIR, P.RUN_ROLLOUT_DIR))]
    return sorted(found, key=lambda p: p.as_posix())


# =============================================================================================
# Typed frames
# =============================================================================================

_NUMERIC = (pl.Int64, pl.Float64)


def _param_dtype(key: str, values: list) -> pl.DataType:
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return pl.Boolean
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        integral = all(isinstance(v, int) or float(v).is_integer() for v in present)
        return pl.Int64 if key.removeprefix(PARAM) in INT_PARAMS and integral else pl.Float64
    return pl.Utf8


def _text(value) -> str | None:
    if value is None:
        return None
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    return str(value)


def _series(name: str, values: list, dtype: pl.DataType) -> pl.Series:
    if dtype == pl.Utf8:
        values = [_text(v) for v in values]
    elif dtype == pl.Boolean:
        values = [None if v is None else bool(v) for v in values]
    elif dtype == pl.Int64:
        values = [None if v is None else int(v) for v in values]
    elif dtype == pl.Float64:
        values = [None if v is None else float(v) for v in values]
    return pl.Series(name, values, dtype=dtype)


def to_frame(rows: list[dict]) -> pl.DataFrame:
    """Rows as a frame of the declared schema: `SCHEMA`'s columns in order, then the
    ``param.*`` columns sorted, each typed as `param_frame` does."""
    rows = [{"status": "ok", **{k: _plain(v) for k, v in r.items()}} for r in rows]  # no status: a finished run
    params = sorted({k for r in rows for k in r if k.startswith(PARAM)})
    columns = []
    for name in [*SCHEMA, *params]:
        values = [r.get(name) for r in rows]
        columns.append(_series(name, values, SCHEMA.get(name) or _param_dtype(name, values)))
    return pl.DataFrame(columns)


def param_frame(rows: list[dict]) -> pl.DataFrame:
    """Rows of parameter values (e.g. `parse_overrides` of each job, plus a job column) as a
    frame typed by the run table's rule: Int64 for the counts in `INT_PARAMS`, Float64 for any
    other number, Boolean if all are booleans, Utf8 otherwise (lists as JSON)."""
    rows = [{k: _plain(v) for k, v in r.items()} for r in rows]
    names = list(dict.fromkeys(k for r in rows for k in r))
    return pl.DataFrame([_series(n, [r.get(n) for r in rows], _param_dtype(n, [r.get(n) for r in rows]))
                         for n in names])


def conform(frame: pl.DataFrame) -> pl.DataFrame:
    """A table read from disk (perhaps written by an older version) cast to the schema:
    missing columns added as null (status: ok, the only status older tables had)."""
    cols = []
    for name, dtype in SCHEMA.items():
        if name not in frame.columns:
            cols.append(pl.lit("ok" if name == "status" else None, dtype=dtype).alias(name))
        elif frame[name].dtype != dtype:
            cols.append(pl.col(name).cast(dtype, strict=False))
    frame = frame.with_columns(cols) if cols else frame
    extra = [c for c in frame.columns if c not in SCHEMA]
    return frame.select([*SCHEMA, *sorted(c for c in extra if c.startswith(PARAM)),
                         *[c for c in extra if not c.startswith(PARAM)]])


def _unify(a: pl.DataType, b: pl.DataType) -> pl.DataType:
    if a == b or b == pl.Null:
        return a
    if a == pl.Null:
        return b
    if a in _NUMERIC and b in _NUMERIC:
        return pl.Float64
    return pl.Utf8


def _cast(frame: pl.DataFrame, name: str, dtype: pl.DataType) -> pl.DataFrame:
    if frame[name].dtype == dtype:
        return frame
    if dtype == pl.Utf8 and frame[name].dtype == pl.Boolean:
        return frame.with_columns(pl.col(name).replace_strict({True: "true", False: "false"},
                                                              return_dtype=pl.Utf8))
    return frame.with_columns(pl.col(name).cast(dtype))


def merge(old: pl.DataFrame, new: pl.DataFrame) -> pl.DataFrame:
    """`old` without the runs of `new` (a run folder has one outcome: its latest rows win),
    then `new`. A param column typed differently in the two becomes Float64 (both numeric)
    or Utf8."""
    if old.is_empty() and not old.columns:
        return conform(new)
    old, new = conform(old), conform(new)
    for name in set(old.columns) & set(new.columns):
        if name not in SCHEMA and old[name].dtype != new[name].dtype:
            dtype = _unify(old[name].dtype, new[name].dtype)
            old, new = _cast(old, name, dtype), _cast(new, name, dtype)
    old = old.filter(~pl.col("run_id").is_in(new["run_id"].unique().implode()))
    return conform(pl.concat([old, new], how="diagonal"))


# =============================================================================================
# Reading, writing, healing
# =============================================================================================


def default_out() -> Path:
    """paths.out when none is given: the pipeline's default (the project root)."""
    return P.default_out()


def _load(table: Path) -> pl.DataFrame | None:
    """The table, or None if it is damaged (empty, truncated, not Parquet, not a run table)."""
    try:
        frame = pl.read_parquet(table)
    except (pl.exceptions.PolarsError, pl.exceptions.PanicException, ValueError):
        return None
    return conform(frame) if "run_id" in frame.columns else None


def _stamp() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%S.%fZ")


def _move_aside(table: Path, kind: str) -> Path:
    target = table.with_name(f"{table.name}.{kind}-{_stamp()}")
    os.replace(table, target)
    io.fsync_dir(table.parent)
    return target


def _keep_aside(table: Path, kind: str) -> Path:
    """A copy of the table beside it (a hard link where the file system allows), made before the
    table is replaced: a write that fails then leaves the table itself as it was."""
    target = table.with_name(f"{table.name}.{kind}-{_stamp()}")
    io.hard_link(table, target)
    io.fsync_dir(table.parent)
    return target


def _write(paths: P.Paths, frame: pl.DataFrame) -> None:
    """Replace the table (the caller holds the lock). Temporary files of a writer that was
    killed mid-write are removed first: under the lock, no other writer has one open."""
    for stale in paths.runs.glob(f".{paths.run_table.name}.*.tmp"):
        stale.unlink(missing_ok=True)
    from pipeline.errors import environment_errno

    try:
        io.write_parquet(paths.run_table, frame)
    except Exception as e:  # an OSError, or polars' own words for one ("... (os error 28)")
        number = e.errno if isinstance(e, OSError) else environment_errno(e)
        if not isinstance(e, OSError) and number is None:
            raise
        code = _errno.errorcode.get(number, "") if number else ""
        why = (e.strerror if isinstance(e, OSError) else None) or (os.strerror(number) if number else e)
        raise RunTableError(number, f"could not write the run table {paths.run_table}: "
                            f"{why} ({code or type(e).__name__}); the old table is unchanged. "
                            "Free space or make the folder writable, then run `python -m pipeline.runs "
                            f"rebuild --out {paths.out}` to add the missing rows from the run folders") from e


def _table_error(e: OSError, paths: P.Paths, what: str) -> RunTableError:
    """A RunTableError (errno kept) for an OSError while `what` (e.g. "lock"), naming the errno
    and the fix."""
    code = _errno.errorcode.get(e.errno, "") if e.errno else ""
    where = e.filename or paths.runs
    fix = {"ENOSPC": "free space", "EDQUOT": "free space",
           "EROFS": f"remount {paths.out} read-write (or copy it elsewhere and give --out the copy)"
           }.get(code, f"make {paths.runs} writable")
    return RunTableError(e.errno, f"could not {what} the run table ({where}): {e.strerror or e} "
                         f"({code or type(e).__name__}); the old table is unchanged. Fix: {fix}, then run "
                         f"`python -m pipeline.runs rebuild --out {paths.out}`")


@contextmanager
def _table_lock(paths: P.Paths):
    """The run table's fcntl lock (runs/.runs.lock); a folder that cannot hold it (read-only,
    full, not permitted) is a RunTableError, not a traceback."""
    with ExitStack() as held:
        try:
            paths.runs.mkdir(parents=True, exist_ok=True)
            bad = paths.run_table_lock
            if bad.is_dir() and not bad.is_symlink():  # a folder where the lock file goes: set aside
                moved = _move_aside(bad, "damaged")
                warnings.warn(f"{bad} was a folder, not the run table's lock file: moved aside as "
                              f"{moved.name}", RunTableWarning, stacklevel=3)
            held.enter_context(file_lock(paths.run_table_lock))
        except OSError as e:  # (only taking the lock: the caller's own errors are its own)
            raise _table_error(e, paths, "lock") from e
        yield


def scan(out: str | Path) -> pl.DataFrame:
    """The table as the run folders under `out` give it (no file read or written)."""
    rows = [r for folder in run_folders(out) for r in rows_from_run_folder(folder, out)]
    return to_frame(rows).sort("time", "run_id", nulls_last=True, maintain_order=True)


def _rebuild_locked(paths: P.Paths, kind: str | None) -> tuple[pl.DataFrame, Path | None]:
    try:
        kept = _keep_aside(paths.run_table, kind) if kind and paths.run_table.exists() else None
    except OSError as e:
        raise _table_error(e, paths, "keep a copy of") from e
    frame = scan(paths.out)
    _write(paths, frame)
    return frame, kept


def _open_locked(paths: P.Paths) -> pl.DataFrame:
    """The table (the caller holds the lock); a damaged one is moved aside and rebuilt."""
    table = paths.run_table
    if not table.exists():
        return pl.DataFrame()
    frame = _load(table)
    if frame is None:
        frame, moved = _rebuild_locked(paths, "corrupt")
        print(f"warning: the run table {table} was damaged: kept aside as {moved.name} and rebuilt "
              f"from {frame['run_id'].n_unique()} run folder(s)", file=sys.stderr)
    return frame


def append_runs(paths: P.Paths, rows: list[dict]) -> None:
    """Add (or replace: same run_id) the rows of a run to the run table, atomically and under a lock."""
    if not rows:
        return
    new = to_frame(rows)
    with _table_lock(paths):
        old = _open_locked(paths)
        _write(paths, merge(old, new))


def rebuild(out: str | Path | None = None) -> tuple[pl.DataFrame, Path | None]:
    """Rebuild the table from the run folders; the old table (if any) is kept beside it as
    ``runs.parquet.bak-<UTC time>`` (``.corrupt-<UTC time>`` if damaged). Returns (table, old)."""
    paths = P.Paths.under(out or default_out())
    with _table_lock(paths):
        kind = None
        if paths.run_table.exists():
            kind = "bak" if _load(paths.run_table) is not None else "corrupt"
        return _rebuild_locked(paths, kind)


def read_runs(out: str | Path | None = None) -> pl.DataFrame:
    """The run table under paths.out (default: the project root); empty if none yet. A
    damaged table is moved aside and rebuilt (with a warning)."""
    paths = P.Paths.under(out or default_out())
    if not paths.run_table.exists():
        return pl.DataFrame()
    frame = _load(paths.run_table)
    if frame is not None:
        return frame
    with _table_lock(paths):
        return _open_locked(paths)


# =============================================================================================
# Queries
# =============================================================================================


def column(frame: pl.DataFrame, name: str) -> str:
    """A column by name, or ``param.<name>``; a one-line error listing the columns if neither."""
    if name in frame.columns:
        return name
    if PARAM + name in frame.columns:
        return PARAM + name
    raise UsageError(f"no column {name!r} in the run table; columns: {', '.join(frame.columns)}")


def select(frame: pl.DataFrame, task: str | None = None, where: str | None = None,
           last: int | None = None) -> pl.DataFrame:
    """Filter by task (or label) and a SQL condition on the columns, e.g. "cost_mean < -1"."""
    if frame.is_empty():
        return frame
    if task:
        frame = frame.filter((pl.col("task") == task) | (pl.col("label") == task))
    if where:
        frame = frame.filter(pl.sql_expr(quote_dotted(frame, where)))
    if last:
        frame = frame.tail(last)
    return frame


_SQL_PART = re.compile(r"""('(?:[^']|'')*'|"(?:[^"]|"")*")|(?<![\w.])([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)""")


def quote_dotted(frame: pl.DataFrame, where: str) -> str:
    """A --where condition with its dotted column names quoted, as SQL needs them: the
    condition ``model.gamma > 0.9`` reads ``"param.model.gamma" > 0.9`` (a name without its
    ``param.`` prefix is found as ``--sort`` finds it, dotted or not: ``seed = 3`` reads
    ``"param.seed" = 3``). Quoted text is left alone; a dotted name that is no column is
    refused by name (an undotted one may be a word of SQL: AND, NULL, ...)."""
    def quoted(m):
        if m.group(1) is not None:
            return m.group(1)
        name = m.group(2)
        if "." not in name and (name in frame.columns or PARAM + name not in frame.columns):
            return name  # a column as it is, or a word of SQL
        for c in (name, PARAM + name):
            if c in frame.columns:
                if frame[c].dtype == pl.Utf8 and c.startswith(PARAM):
                    warnings.warn(f"--where: {c} holds text in this table (a run gave it a list or a "
                                  "string), so it compares as text, not as a number", RunTableWarning,
                                  stacklevel=4)
                return '"' + c.replace('"', '""') + '"'
        raise UsageError(f"--where: no column {name!r} in the run table; columns: {', '.join(frame.columns)}")
    return _SQL_PART.sub(quoted, where)


def _valued(frame: pl.DataFrame, name: str) -> pl.DataFrame:
    """The finished runs' rows of `frame` that hold a value (not null, not NaN) of column `name`."""
    ok = (pl.col("status") == "ok") & pl.col(name).is_not_null()
    return frame.filter(ok & ~pl.col(name).is_nan() if frame[name].dtype == pl.Float64 else ok)


def no_value(frame: pl.DataFrame, name: str, what: str) -> UsageError:
    """The one-line error for a metric that no finished run of `frame` holds: the runs read and
    the metrics they do hold."""
    ok = frame.filter(pl.col("status") == "ok")
    ids = list(dict.fromkeys(ok["run_id"].to_list()))
    read = ", ".join(ids[:5]) + (f", ... ({len(ids)} in all)" if len(ids) > 5 else "")
    held = [c for c in METRICS if c in frame.columns and not _valued(frame, c).is_empty()]
    return UsageError(f"{what}: no run has a value of {name} ({len(ids)} finished run(s) read"
                      + (f": {read}" if ids else f" of {frame['run_id'].n_unique()}") + "); give a metric they hold"
                      + (f", e.g. {', '.join(held)}" if held else ""))


def best(frame: pl.DataFrame, metric: str, maximise: bool = False) -> pl.DataFrame:
    """Per sweep and task label, the finished run with the lowest `metric` (highest if
    `maximise`). Single runs (sweep_id null) count as one group per label. A UsageError if
    rows are given and no finished one holds a value of `metric`."""
    metric = column(frame, metric)
    ok = _valued(frame, metric)
    if ok.is_empty() and not frame.is_empty():
        raise no_value(frame, metric, f"--best {metric.removeprefix(PARAM)}")
    ranked = ok.with_row_index("_order").sort(metric, descending=maximise, maintain_order=True)
    return (ranked.group_by("sweep_id", "label", maintain_order=True).first()
            .sort("_order").drop("_order").select(frame.columns))


def sort(frame: pl.DataFrame, by: str, descending: bool = False) -> pl.DataFrame:
    return frame.sort(column(frame, by), descending=descending, nulls_last=True, maintain_order=True)


def pick_columns(frame: pl.DataFrame, spec: str) -> pl.DataFrame:
    """Columns by comma-separated names or globs (``run_id,param.*,cost_mean``)."""
    names = []
    for part in [p.strip() for p in spec.split(",") if p.strip()]:
        if any(ch in part for ch in "*?["):
            hits = fnmatch.filter(frame.columns, part)
            if not hits:
                raise UsageError(f"--columns {part!r} matches no column; columns: {', '.join(frame.columns)}")
            names += hits
        else:
            names.append(column(frame, part))
    return frame.select(list(dict.fromkeys(names)))


def _default_columns(frame: pl.DataFrame) -> list[str]:
    """The headline columns that hold something; of the param.* columns, those that differ
    between the rows shown (all of them for one row)."""
    params = [c for c in frame.columns if c.startswith(PARAM) and (len(frame) < 2 or frame[c].n_unique() > 1)]
    show = [*_SHOW, *params, "error"]
    return [c for c in show if c in frame.columns and frame[c].null_count() < len(frame)]


def _flatten(doc, prefix="") -> dict:
    out = {}
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.update(_flatten(v, f"{prefix}{k}."))
    else:
        out[prefix[:-1]] = json.dumps(doc) if isinstance(doc, list) else doc
    return out


def _label_config(folder: Path, label: str) -> dict:
    """The flattened config that one task label of a run ran with: for a run of several tasks
    (e.g. +experiment=table1) the entry of that label, expanded from the run's unresolved config
    and command line (.hydra/) as the run expanded it (the run's config.yaml is resolved for its
    default task); else the run's config.yaml; for a run that failed before it wrote config.yaml,
    Hydra's .hydra/config.yaml (resolved where it resolves). {} when the folder has none."""
    saved, hydra = folder / P.RUN_CONFIG, folder / ".hydra"
    doc = yaml.safe_load(saved.read_text()) if saved.is_file() else None
    doc = doc if isinstance(doc, dict) else None
    if not (hydra / "config.yaml").is_file() or (doc is not None and not doc.get("tasks")):
        return _flatten(doc) if doc is not None else {}
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from pipeline.config import ConfigError, run_tasks

    composed = None
    try:
        composed = OmegaConf.load(hydra / "config.yaml")
        overrides = yaml.safe_load((hydra / "overrides.yaml").read_text()) if (hydra / "overrides.yaml").is_file() else []
        if composed.get("tasks"):
            for name, one in run_tasks(composed, overrides or []):
                if name == label:
                    return _flatten(OmegaConf.to_container(one, resolve=True))
        elif doc is None:
            return _flatten(OmegaConf.to_container(composed, resolve=True))
    except (ConfigError, OmegaConfBaseException, OSError, yaml.YAMLError):
        pass
    if doc is not None:
        return _flatten(doc)  # (the run's files do not expand: its resolved config, as before)
    try:  # a failed run whose config does not resolve: Hydra's config as composed
        return _flatten(OmegaConf.to_container(composed, resolve=False)) if composed is not None else {}
    except OmegaConfBaseException:
        return {}


def _listed(value):
    """A flattened config value as a value: the JSON text of a list read back."""
    if isinstance(value, str) and value.startswith("["):
        try:
            return json.loads(value)
        except ValueError:
            return value
    return value


def compare(frame: pl.DataFrame, runs: list[str], out: Path | None = None) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(metrics, config differences) of some runs, one column per run (and task label), in
    the order given. A run is a run_id or its folder (as ``show`` takes it)."""
    from pipeline.records import same_numbers

    out = Path(out or default_out())
    ids = [_run_id_of(frame, r, out) for r in runs]
    missing = [r for r, i in zip(runs, ids, strict=True) if i is None]
    if missing:
        raise UsageError(f"unknown run id(s): {', '.join(missing)} (see python -m pipeline.runs)")
    rank = {i: n for n, i in enumerate(dict.fromkeys(ids))}
    rows = (frame.filter(pl.col("run_id").is_in(list(rank)))
            .with_columns(pl.col("run_id").replace_strict(rank, return_dtype=pl.Int64).alias("_order"))
            .sort("_order", maintain_order=True).drop("_order"))
    metric_cols = [c for c in ("time", "status", *METRICS, "error") if c in rows.columns]
    metrics = {"field": metric_cols}
    configs = {}
    for r in rows.iter_rows(named=True):
        name = f"{r['run_id']} [{r['label']}]"
        metrics[name] = [None if r[c] is None else f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c])
                         for c in metric_cols]
        configs[name] = _label_config(row_folder(r, out) or Path(r["run_dir"] or ""), r["label"])
    keys = sorted(set().union(*[set(c) for c in configs.values()])) if configs else []
    differing = [k for k in keys if not k.startswith("paths.")  # by value: 2 and 2.0 are equal
                 and len({json.dumps(same_numbers(_listed(c.get(k))), default=str) for c in configs.values()}) > 1]
    diff = {"key": differing}
    for name, c in configs.items():
        diff[name] = [None if c.get(k) is None else str(c.get(k)) for k in differing]
    return pl.DataFrame(metrics), pl.DataFrame(diff)


# =============================================================================================
# Output formats
# =============================================================================================


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def render(frame: pl.DataFrame, fmt: str = "table") -> str:
    """The frame as text: table (aligned, for a terminal), csv, md (GitHub Markdown) or json
    (a list of row objects; NaN as null)."""
    if fmt == "csv":
        return frame.write_csv()
    if fmt == "json":
        return json.dumps(io.json_safe(frame.to_dicts()), indent=1, default=str) + "\n"
    if fmt == "md":
        lines = ["| " + " | ".join(frame.columns) + " |", "|" + "---|" * len(frame.columns)]
        for row in frame.iter_rows():
            lines.append("| " + " | ".join(_cell(v).replace("|", "\\|") for v in row) + " |")
        return "\n".join(lines) + "\n"
    with pl.Config(tbl_rows=500, tbl_cols=40, fmt_str_lengths=60, tbl_width_chars=250, float_precision=3,
                   tbl_hide_dataframe_shape=True, tbl_hide_column_data_types=True):
        return str(frame) + "\n"


# =============================================================================================
# plot: a sweep's metric against its swept parameter
# =============================================================================================


def _sweep_rows(frame: pl.DataFrame, sweep: str, out: Path) -> tuple[str, pl.DataFrame]:
    """The rows of a sweep given by its sweep_id or its folder (absolute or from the cwd)."""
    ids = [s for s in frame["sweep_id"].unique().to_list() if s is not None] if "sweep_id" in frame.columns else []
    wanted = sweep.rstrip("/")
    if wanted not in ids:
        as_path = Path(wanted).expanduser().resolve()
        rel = _run_id(as_path, out)
        wanted = rel if rel in ids else wanted
    if wanted not in ids:
        raise UsageError(f"no sweep {sweep!r} in the run table; sweeps: {', '.join(sorted(ids)) or 'none'}")
    rows = frame.filter(pl.col("sweep_id") == wanted)
    from pipeline.aggregate import AggregateError, stale_jobs, stale_warning, sweep_plan

    folder = out / wanted
    plan = sweep_plan(folder)
    try:
        stale = stale_jobs(folder, plan)
    except AggregateError:  # the folder is gone or no sweep now: its rows as recorded
        stale = []
    if stale:  # an earlier sweep's jobs in the same hydra.sweep.dir: not this sweep's
        print(f"warning: {stale_warning(folder, stale, f'sweep {wanted}', plan)}", file=sys.stderr)
        ids = [_run_id(job, out) for job in stale]
        rows = rows.filter(~pl.col("run_id").is_in(ids))
    return wanted, rows


def plot_sweep(frame: pl.DataFrame, sweep: str, x: str, y: str, out: str | Path,
               target: str | Path | None = None) -> list[Path]:
    """Draw `y` against the swept parameter `x` for one sweep, with the matching ``_sd`` column
    as s.d. error bars (one line per task label and per value of any other swept parameter).
    Writes PNG and PDF (default: ``<sweep folder>/<y>_vs_<x>.png|.pdf``); returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out).resolve()
    sweep_key, everything = _sweep_rows(frame, sweep, out)
    rows = everything.filter(pl.col("status") == "ok")
    xc, yc = column(rows, x), column(rows, y)
    if not rows[yc].dtype.is_numeric():
        numbers = [c for c in (*METRICS, "duration_s") if c in rows.columns]
        raise UsageError(f"--y {y}: {yc} holds {rows[yc].dtype} values, not numbers, so there is no metric to "
                         f"draw; give a numeric column, e.g. {', '.join(numbers)}")
    if _valued(rows, yc).is_empty():  # an empty figure otherwise
        raise no_value(everything, yc, f"plot: sweep {sweep_key}")
    swept = [c.removeprefix(PARAM) for c in rows.columns if c.startswith(PARAM) and rows[c].n_unique() > 1]
    if len(rows) > 1 and rows[xc].n_unique() < 2:
        raise UsageError(f"--x {x}: it has one value in sweep {sweep_key}, so there is nothing to draw against "
                         f"it; the swept keys are {', '.join(swept) or 'none'}")
    sd = yc[:-len("_mean")] + "_sd" if yc.endswith("_mean") else f"{yc}_sd"
    sd = sd if sd in rows.columns and rows[sd].null_count() < len(rows) else None
    if rows[xc].dtype not in _NUMERIC:  # names (task=a,b): one category each, in sorted order
        rows = rows.with_columns(pl.col(xc).cast(pl.Utf8).fill_null("null"))
    others = [c for c in rows.columns if c.startswith(PARAM) and c != xc and rows[c].n_unique() > 1]
    if target:
        stem = Path(target).expanduser()
        stem = stem.with_suffix("") if stem.suffix.lower() in (".png", ".pdf") else stem
    else:
        stem = out / sweep_key / f"{yc}_vs_{xc.removeprefix(PARAM)}".replace(".", "_")
    files = [Path(f"{stem}{suffix}") for suffix in (".png", ".pdf")]
    _writable(files, "-o" if target else "the sweep folder")
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    groups = rows.group_by(["label", *others], maintain_order=True)
    for key, group in sorted(groups, key=lambda kg: [str(v) for v in kg[0]]):
        group = group.filter(pl.col(yc).is_not_null()).sort(xc)
        name = ", ".join([str(key[0]), *[f"{c.removeprefix(PARAM)}={v}" for c, v in zip(others, key[1:], strict=True)]])
        ax.errorbar(group[xc].to_numpy(), group[yc].to_numpy(),
                    yerr=None if sd is None else group[sd].fill_null(0.0).to_numpy(),
                    marker="o", capsize=3, label=name)
    ax.set_xlabel(xc.removeprefix(PARAM))
    ax.set_ylabel(yc + (f" (bars: ± {sd})" if sd else ""))
    ax.set_title(sweep_key, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    images = []
    for path in files:
        buf = _stdio.BytesIO()
        fig.savefig(buf, format=path.suffix[1:], dpi=150, metadata={"CreationDate": None} if path.suffix == ".pdf" else None)
        images.append(buf.getvalue())
    plt.close(fig)
    try:
        return [io.write_bytes(path, image) for path, image in zip(files, images, strict=True)]
    except OSError as e:
        raise UsageError(f"plot: cannot write {e.filename or files[0]}: {e.strerror or e}; give -o a file "
                         "in a folder you can write") from None


def _writable(files: list[Path], what: str) -> None:
    """Refuse, before drawing, a plot file that is a folder or whose folder cannot be made or
    written: one line naming the path and the fix."""
    for path in files:
        if path.is_dir():
            raise UsageError(f"plot: {path} is a folder; give {what} a file name (FILE writes FILE.png and FILE.pdf)")
    folder = files[0].parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UsageError(f"plot: cannot make the folder {folder}: {e.strerror or e}; give -o a file in a "
                         "folder you can write") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UsageError(f"plot: cannot write into {folder} (permission denied); give -o a file in a folder you "
                         "can write")


# =============================================================================================
# show: a run's summary and its policies
# =============================================================================================


def row_folder(row: dict, out: str | Path) -> Path | None:
    """The run folder of a run-table row where it is now: ``<out>/<run_id>`` (a paths.out
    that was moved or copied keeps its run_ids), else the recorded ``run_dir``; None if
    neither is a folder (the run folder was deleted)."""
    run_id, recorded = row.get("run_id"), row.get("run_dir")
    candidates = []
    if run_id and not Path(run_id).is_absolute():
        candidates.append(Path(out) / run_id)
    if recorded:
        candidates.append(Path(recorded))
    if run_id and Path(run_id).is_absolute():
        candidates.append(Path(run_id))
    return next((c for c in candidates if c.is_dir()), None)


def _run_folder(frame: pl.DataFrame, run: str, out: Path) -> Path:
    for candidate in (Path(run).expanduser(), out / run):
        if (candidate / P.RUN_SUMMARY).is_file() or (candidate / P.RUN_ERROR).is_file():
            return candidate.resolve()
    if not frame.is_empty():
        hit = frame.filter(pl.col("run_id") == run.rstrip("/"))
        if len(hit):
            folder = row_folder(hit.row(0, named=True), out)
            if folder is None:
                raise UsageError(f"run {run!r} is in the run table but its folder is gone (neither {out / run} "
                                 f"nor the recorded {hit['run_dir'][0]}): put it back, or `python -m pipeline.runs "
                                 f"rebuild --out {out}` drops it from the table")
            return folder
    raise UsageError(f"no run {run!r}: give a run_id of `python -m pipeline.runs` or a run folder")


def _run_id_of(frame: pl.DataFrame, run: str, out: Path) -> str | None:
    """The run_id of a run given by its run_id or its folder; None if the table has no such run."""
    if run in set(frame["run_id"].to_list()):
        return run
    for candidate in (Path(run).expanduser(), out / run):
        if candidate.is_dir():
            hit = frame.filter((pl.col("run_dir") == str(candidate.resolve()))
                               | (pl.col("run_id") == _run_id(candidate, out)))
            if len(hit):
                return hit["run_id"][0]
    return None


def _trial_order(path: Path):
    digits = re.sub(r"\D", "", path.stem)
    return (int(digits) if digits else -1, path.name)


def policy_files(run_dir: Path) -> dict[str, list[Path]]:
    """{task label: its policy .npz files} of a run: metrics.parquet's `policy` column (relative
    to the run folder), the summary's `policy_path`, ``policies/*.npz`` and
    ``policies/<label>/trial*.npz``, those that exist. Paths recorded absolute that pointed
    into the run folder are found in it wherever it is now (`records.resolve_output`)."""
    from pipeline.records import resolve_output

    run_dir = Path(run_dir)
    found: dict[str, list[Path]] = {}
    summary = _read_json(run_dir / P.RUN_SUMMARY) or {}
    recorded = summary.get("run_dir") if isinstance(summary, dict) else None

    def add(label, path):
        path = resolve_output(run_dir, path, recorded) if isinstance(path, (str, Path)) else None
        if path is not None and path.is_file() and path not in found.setdefault(label, []):
            found[label].append(path)

    metrics = run_dir / P.RUN_METRICS
    if metrics.is_file():
        try:
            frame = pl.read_parquet(metrics)
        except (pl.exceptions.PolarsError, OSError, ValueError):  # damaged: the folders below still say
            frame = pl.DataFrame()
        if "policy" in frame.columns:
            labels = frame["label"] if "label" in frame.columns else pl.Series([None] * len(frame))
            for label, path in zip(labels.to_list(), frame["policy"].to_list(), strict=True):
                add(label, path)
    for entry in (summary.get("tasks") if isinstance(summary, dict) else None) or []:
        add(entry.get("label"), entry.get("policy_path"))
    for path in sorted((run_dir / P.RUN_POLICY_DIR).glob("*.npz")):
        add(path.stem, path)
    for folder in sorted(p for p in (run_dir / P.RUN_POLICY_DIR).glob("*") if p.is_dir()):
        for path in sorted(folder.glob("trial*.npz"), key=_trial_order):
            add(folder.name, path)
    return {label: paths for label, paths in found.items() if paths}


def show(run_dir: Path) -> str:
    """A run's summary, its policy files, and how to load and use one."""
    lines = [f"run {run_dir}"]
    summary = _read_json(run_dir / P.RUN_SUMMARY)
    error = _read_json(run_dir / P.RUN_ERROR)
    if summary is None:
        lines.append(f"  status: {(error or {}).get('status', 'interrupted')}"
                     + (f" - {error_line(error)}" if error else " (no summary.json)"))
        return "\n".join(lines)
    for entry in summary.get("tasks") or []:
        parts = [f"{k} {_cell(_plain(entry[k]))}" for k in METRICS if entry.get(k) is not None]
        lines.append(f"  {entry.get('label')}: " + ", ".join(parts))
    files = policy_files(run_dir)
    if not any(files.values()):
        lines.append("  no policy file found (the cache entries it referenced may have been deleted)")
        return "\n".join(lines)
    lines.append("policy files:")
    for label, paths in files.items():
        for path in paths:
            lines.append(f"  {label}: {path}")
    from lwlspi import LWLSPI

    first = next(p for ps in files.values() for p in ps)
    try:
        model = LWLSPI.load(first)
    except (OSError, ValueError, KeyError) as e:
        lines.append(f"could not load {first}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
        return "\n".join(lines)
    lines += [f"loaded {first.name}: {model.n_obs_} observation(s), {model.n_act_} action(s), "
              f"{model.centres_.shape[0]} local models", "use it:",
              "  from lwlspi import LWLSPI",
              f"  m = LWLSPI.load({str(first)!r})",
              f"  u = m.policy(y)   # y: ndarray of shape (n, {model.n_obs_}) -> u: (n, {model.n_act_})"]
    return "\n".join(lines)


# =============================================================================================
# export-mlflow: the table into a local MLflow store under paths.out
# =============================================================================================

MLFLOW_DIR = "mlruns"  # <paths.out>/mlruns/mlflow.db (SQLite) and mlruns/artifacts/


def mlflow_uri(out: str | Path) -> str:
    """The tracking URI of the local store under `out` (SQLite)."""
    return f"sqlite:///{(Path(out).resolve() / MLFLOW_DIR / 'mlflow.db').as_posix()}"


def row_digest(row: dict) -> str:
    """A digest of a run-table row's outcome, what export-mlflow compares: every column that
    holds a value but the param.* ones (the overrides column holds them, and other runs add
    columns or widen their types) and run_dir (where the folder is, not what it holds)."""
    import hashlib

    from pipeline.records import same_numbers

    doc = {k: v for k, v in io.json_safe(row).items() if v is not None and not k.startswith(PARAM) and k != "run_dir"}
    text = json.dumps(same_numbers(doc), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def export_mlflow(frame: pl.DataFrame, out: str | Path, sweep: str | None = None, log=print) -> dict:
    """Log every row (a task of a run) as an MLflow run: params (the param.* columns, label,
    task, config_hash, ...), metrics (the numeric columns), the run's status, and as
    artifacts its summary.json, metrics.parquet and policy .npz files. One MLflow experiment
    per sweep (named by sweep_id), "runs" for single runs. A row already exported as it is now
    (tags ``lwlspi.row`` and ``lwlspi.content``, `row_digest`) is skipped; a row whose content
    changed (its run folder was run again: interrupted, then finished in the same
    hydra.run.dir) is exported again and its earlier MLflow run deleted ("replaced"). The run
    folder is ``<out>/<run_id>`` (or the recorded run_dir): a row whose folder is gone is left
    out with a warning, not exported. Returns {"exported": n, "skipped": n, "replaced": n,
    "missing": n, "uri": ...} (a replaced row counts as exported too)."""
    try:
        from mlflow.entities import Metric, Param, RunTag
        from mlflow.tracking import MlflowClient
    except ImportError as e:
        raise UsageError("export-mlflow needs the mlflow extra (mlflow-skinny, SQLAlchemy, alembic): "
                         f"pip install -e '.[mlflow]' ({e})") from None
    import logging

    for name in ("mlflow", "alembic"):
        logging.getLogger(name).setLevel(logging.WARNING)
    out = Path(out).resolve()
    root = out / MLFLOW_DIR
    (root / "artifacts").mkdir(parents=True, exist_ok=True)
    client = MlflowClient(tracking_uri=mlflow_uri(out), registry_uri=mlflow_uri(out))
    if sweep is not None:
        _, frame = _sweep_rows(frame, sweep, out)
    counts = {"exported": 0, "skipped": 0, "replaced": 0, "missing": 0, "uri": mlflow_uri(out)}
    experiments: dict[str, str] = {}
    started = time.monotonic()
    for i, row in enumerate(frame.iter_rows(named=True)):
        run_dir = row_folder(row, out)
        if run_dir is None:  # not exported: a later export, once the folder is back, adds it
            counts["missing"] += 1
            print(f"warning: mlflow: {row['run_id']} [{row['label']}] left out: its run folder is gone "
                  f"(neither {out / row['run_id']} nor the recorded {row['run_dir']}); put it back and export "
                  f"again, or `python -m pipeline.runs rebuild --out {out}` drops it from the table",
                  file=sys.stderr)
            continue
        name = row["sweep_id"] or "runs"
        if name not in experiments:
            found = client.get_experiment_by_name(name)
            experiments[name] = found.experiment_id if found else client.create_experiment(
                name, artifact_location=(root / "artifacts" / name.replace("/", "_")).as_uri())
        key = f"{row['run_id']}#{row['label']}"
        escaped = key.replace("'", "\\'")
        content = row_digest(row)
        earlier = client.search_runs([experiments[name]], filter_string=f"tags.`lwlspi.row` = '{escaped}'")
        if any(r.data.tags.get("lwlspi.content") == content for r in earlier):
            counts["skipped"] += 1
            continue
        for stale in earlier:  # the row changed (the run folder's run again, finished): the new one replaces it
            client.delete_run(stale.info.run_id)
        counts["replaced"] += bool(earlier)
        start = _parse_time(row["time"])
        run = client.create_run(experiments[name], start_time=int(start * 1000) if start else None,
                                run_name=f"{row['run_id']} [{row['label']}]",
                                tags={"lwlspi.row": key, "lwlspi.content": content, "run_id": row["run_id"],
                                      "status": row["status"],
                                      **({"error": row["error"][:5000]} if row["error"] else {})})
        rid = run.info.run_id
        params = {c.removeprefix(PARAM): row[c] for c in frame.columns if c.startswith(PARAM) and row[c] is not None}
        params.update({c: row[c] for c in ("label", "task", "experiment", "sweep_id", "config_hash",
                                           "git_revision", "git_dirty") if row[c] is not None})
        stamp = int(time.time() * 1000)
        metrics = [Metric(c, float(row[c]), stamp, 0) for c in ("duration_s", *METRICS, "computed")
                   if row.get(c) is not None and not (isinstance(row[c], float) and math.isnan(row[c]))]
        client.log_batch(rid, metrics=metrics, params=[Param(k, _text(v)[:6000]) for k, v in params.items()],
                         tags=[RunTag("overrides", row["overrides"] or "")])
        for f in (P.RUN_SUMMARY, P.RUN_METRICS, P.RUN_ERROR):
            if (run_dir / f).is_file():
                client.log_artifact(rid, str(run_dir / f))
        for path in policy_files(run_dir).get(row["label"], []):
            client.log_artifact(rid, str(path), artifact_path="policies")
        end = start + row["duration_s"] if start and row["duration_s"] is not None else None
        client.set_terminated(rid, status={"ok": "FINISHED", "failed": "FAILED"}.get(row["status"], "KILLED"),
                              end_time=int(end * 1000) if end else None)
        counts["exported"] += 1
        log(f"mlflow: {i + 1}/{len(frame)} {key} ({time.monotonic() - started:.1f} s)")
    return counts


# =============================================================================================
# The command line
# =============================================================================================


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.runs", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n")[2])
    parser.add_argument("command", nargs="?", default="list",
                        choices=["list", "compare", "plot", "show", "rebuild", "export-mlflow"])
    parser.add_argument("args", nargs="*", help="compare: run ids; plot: a sweep; show: a run")
    parser.add_argument("--out", default=None, help="paths.out of the runs (default: the project root)")
    parser.add_argument("--task", default=None, help="only this task (or task label)")
    parser.add_argument("--where", default=None, help='a SQL condition, e.g. "cost_mean < -1 AND trials = 20"')
    parser.add_argument("--last", type=int, default=None,
                        help="only the N most recent rows (0 = all; default 20, or all with --sort/--best/--sweep)")
    parser.add_argument("--sort", default=None, metavar="COLUMN", help="sort by this column (ascending)")
    parser.add_argument("--desc", action="store_true", help="with --sort: descending")
    parser.add_argument("--best", default=None, metavar="METRIC",
                        help="per sweep and task label, the finished run with the lowest METRIC")
    parser.add_argument("--max", action="store_true", help="with --best: the highest METRIC instead")
    parser.add_argument("--columns", default=None, help="comma-separated columns or globs, e.g. run_id,param.*,cost_mean")
    parser.add_argument("--all-columns", action="store_true", help="show every column")
    parser.add_argument("--format", default="table", choices=["table", "csv", "md", "json"])
    parser.add_argument("--x", default=None, help="plot: the swept parameter (e.g. noise.level)")
    parser.add_argument("--y", default="cost_mean", help="plot: the metric (default cost_mean; bars: its _sd)")
    parser.add_argument("-o", "--file", default=None,
                        help="plot: the output file (FILE.png and FILE.pdf; default: in the sweep folder)")
    parser.add_argument("--sweep", default=None, help="only the runs of this sweep (a sweep_id or its folder)")
    args = parser.parse_args(argv)
    from pipeline.errors import one_line_warnings

    one_line_warnings()
    out = Path(args.out or default_out()).expanduser().resolve()
    if out.exists() and not out.is_dir():
        parser.error(f"--out {out} is a file: give the folder the runs were written under (paths.out)")
    if args.command == "rebuild" and not out.is_dir():  # a typo would leave an empty runs/ behind
        parser.error(f"--out {out} does not exist: give the folder the runs were written under (paths.out)")
    if args.last is not None and args.last < 0:
        parser.error(f"--last must be >= 0 (0: every run), got {args.last}")
    if args.command == "list" and args.args:
        parser.error(f"list takes no run ids, got {' '.join(args.args)}: use show RUN or compare RUN RUN")
    try:
        code = _command(parser, args, out)
        sys.stdout.flush()  # here, so a closed pipe is caught below and not at exit
        return code
    except BrokenPipeError:  # `python -m pipeline.runs | head`: the reader has what it wanted
        from pipeline.errors import closed_pipe

        return closed_pipe()
    except RunTableError as e:
        print(f"error: {e.strerror}", file=sys.stderr)
        return 2
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def _command(parser, args, out: Path) -> int:
    if args.command == "rebuild":
        frame, old = rebuild(out)
        by = dict(frame.group_by("status").len().iter_rows()) if not frame.is_empty() else {}
        counts = ", ".join(f"{by[s]} {s}" for s in STATUSES if s in by) or "no runs"
        print(f"rebuilt {P.Paths.under(out).run_table}: {len(frame)} row(s) from "
              f"{frame['run_id'].n_unique() if len(frame) else 0} run folder(s) ({counts})"
              + (f"; the old table is kept as {old.name}" if old else ""))
        return 0
    frame = read_runs(out)
    if args.command == "show":
        if len(args.args) != 1:
            parser.error("show needs one run id or run folder")
        print(show(_run_folder(frame, args.args[0], out)))
        return 0
    if frame.is_empty():
        found = len(run_folders(out))
        said = (f"no runs recorded under {P.Paths.under(out).run_table}"
                + (f"; {found} run folder(s) found: `python -m pipeline.runs rebuild --out {out}` indexes them"
                   if found else ""))
        if args.command in ("compare", "plot") or args.sweep:  # they name runs or a sweep: unknown
            wanted = ", ".join(args.args) if args.command in ("compare", "plot") else args.sweep
            print(f"error: unknown run(s) or sweep {wanted}: {said}", file=sys.stderr)
            return 2
        print(said)
        return 0
    if args.command == "compare":
        if len(args.args) < 2:
            parser.error("compare needs at least two run ids")
        metrics, diff = compare(frame, args.args, out)
        print(render(metrics), end="")
        print("config keys that differ:" if not diff.is_empty() else "configs are identical (apart from paths)")
        if not diff.is_empty():
            print(render(diff), end="")
        return 0
    if args.command == "plot":
        if len(args.args) != 1 or not args.x:
            parser.error("plot needs a sweep and --x, e.g. plot multirun/DATE/TIME --x noise.level --y cost_mean")
        for path in plot_sweep(frame, args.args[0], args.x, args.y, out, args.file):
            print(path)
        return 0
    if args.command == "export-mlflow":
        counts = export_mlflow(frame, out, args.sweep)
        missing = f", {counts['missing']} left out (run folder gone)" if counts["missing"] else ""
        replaced = f" ({counts['replaced']} replacing a changed row)" if counts["replaced"] else ""
        print(f"mlflow: {counts['exported']} run(s) exported{replaced}, {counts['skipped']} already there{missing}; "
              f"store {counts['uri']}")
        return 0
    recorded = len(frame)
    if args.sweep:
        _, frame = _sweep_rows(frame, args.sweep, out)
    last = args.last if args.last is not None else (0 if args.sort or args.best or args.sweep else 20)
    try:
        frame = select(frame, args.task, args.where, last or None)
    except Exception as e:  # noqa: BLE001 - a user's bad --where expression
        print(f"error: --where: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    if frame.is_empty():  # said on stderr: stdout may be a csv or json that a script reads
        filters = [f"--{k} {v!r}" for k, v in (("task", args.task), ("where", args.where),
                                                  ("sweep", args.sweep)) if v]
        print(f"no run matches {' '.join(filters) or 'the selection'} ({recorded} recorded)",
              file=sys.stderr)
        if args.format == "table":
            return 0
    if args.best:
        frame = best(frame, args.best, maximise=args.max)
    if args.sort:
        frame = sort(frame, args.sort, args.desc)
    if args.columns:
        frame = pick_columns(frame, args.columns)
    elif not args.all_columns:
        keep = [column(frame, c) for c in (args.best, args.sort) if c]
        frame = frame.select(list(dict.fromkeys(_default_columns(frame) + keep)))
    sys.stdout.write(render(frame, args.format))
    return 0


if __name__ == "__main__":
    sys.exit(main())
