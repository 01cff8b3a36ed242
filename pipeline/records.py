"""Run records: what a run folder keeps, and its rows in the run table.

A run folder holds

    config.yaml            the resolved config
    metrics.parquet        one row per (task label, trial)
    per_iteration.parquet  one row per (task label, trial, iteration), with eval.per_iteration
    provenance.json        run id, time, git revision, package versions, overrides, cache keys
    summary.json           one entry per task run (printed at the end)
    policies/<label>/trial<i>.npz   each trial's policy (task=from_dataset: policies/<label>.npz)
    rollouts/<label>/trial<i>/      each trial's evaluation rollouts
    error.json             a run that failed or was interrupted (then no summary and no metrics)

metrics.parquet's ``policy`` and ``evaluation`` columns are relative to the run folder
(``policies/pendulum/trial0.npz``), so the file is the same bytes for the same config and a
moved or copied folder still finds them (`resolve_output`).
"""

from __future__ import annotations

import math
import os
import platform
import shutil
import subprocess
import sys
import time
from importlib import metadata as _metadata
from pathlib import Path

import polars as pl
from omegaconf import DictConfig, OmegaConf

from pipeline import kernels
from pipeline import paths as P
from pipeline.cache import digest
from pipeline.io import fsync_dir, hard_link, write_json, write_parquet, write_text

_PACKAGES = ("lwlspi", "numpy", "scipy", "polars", "pyarrow", "hydra-core", "omegaconf",
             "hydra-joblib-launcher", "hydra-submitit-launcher", "tqdm", "mcap")


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = _metadata.version(name)
        except _metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def git_revision() -> dict:
    """{"revision": sha or None, "dirty": bool or None} of the project checkout; None, None for an
    installed package (no checkout) or a copy of the sources that is no git work tree of its own
    (the revision of an enclosing repository is not that of the code)."""
    def git(*args):
        return subprocess.run(["git", "-C", str(P.PROJECT_ROOT), *args], capture_output=True,
                              text=True, timeout=10)
    if not P.SOURCE_CHECKOUT:
        return {"revision": None, "dirty": None}
    try:
        top = git("rev-parse", "--show-toplevel")
        if top.returncode != 0 or Path(top.stdout.strip()).resolve() != Path(P.PROJECT_ROOT).resolve():
            return {"revision": None, "dirty": None}
        rev = git("rev-parse", "HEAD")
        if rev.returncode != 0:
            return {"revision": None, "dirty": None}
        status = git("status", "--porcelain", "--untracked-files=no")
        return {"revision": rev.stdout.strip(), "dirty": bool(status.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"revision": None, "dirty": None}


# The command line the user typed, as `python -m pipeline` read it before it rewrote sys.argv for
# Hydra (flags first, the sweep callback added); in the environment, so a launcher's workers
# (joblib, submitit) record it too.
ARGV_ENV = "LWLSPI_ARGV"


def command_line() -> list[str]:
    """The run's command line as typed (provenance.json ``argv``): what `python -m pipeline`
    recorded in ARGV_ENV, else this process's sys.argv (a run from Python)."""
    import json

    try:
        argv = json.loads(os.environ.get(ARGV_ENV) or "null")
    except ValueError:
        argv = None
    if isinstance(argv, list) and all(isinstance(a, str) for a in argv):
        return argv
    return list(sys.argv)


def same_numbers(value):
    """`value` with every number that a float holds exactly as a float (``0`` as ``0.0``,
    ``1`` as ``1.0``; booleans stay booleans, ints beyond 2**53 stay ints), recursively: a
    value typed ``noise.level=0`` or ``0.0`` hashes the same, as the stages' keys do."""
    if isinstance(value, dict):
        return {k: same_numbers(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [same_numbers(v) for v in value]
    if isinstance(value, int) and not isinstance(value, bool):
        try:
            as_float = float(value)
        except OverflowError:
            return value
        return as_float if math.isfinite(as_float) and int(as_float) == value else value
    return value


def config_hash(cfg: DictConfig, data_sha256: str | None = None) -> str:
    """Hash of the resolved config without paths and labels, of the numerical kernels the
    process runs (`pipeline.cache.kernels`, as the stage keys hold them: pinned and unpinned
    runs differ in their results) and of the data's content for a task on a user's file
    (data_sha256: data.path names a file that can change): equal hashes, equal results for
    the same code (git_revision). Numbers are compared by value (``eval.duration=1`` and
    ``1.0`` hash alike)."""
    from pipeline.cache import kernels as kernel_path

    doc = OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)
    for key in ("paths", "name", "hydra"):
        doc.pop(key, None)
    doc = same_numbers(doc)
    doc = {"config": doc, "kernels": kernel_path()}
    if data_sha256 is not None:
        doc["data_sha256"] = data_sha256
    return digest(doc)


# What a run writes into its folder (and nothing else there is the pipeline's): removed before
# a run writes its records, so a folder written twice (the same hydra.run.dir) holds one outcome.
RUN_FILES = (P.RUN_CONFIG, P.RUN_METRICS, P.RUN_PER_ITERATION, P.RUN_PROVENANCE, P.RUN_SUMMARY, P.RUN_ERROR)
RUN_FOLDERS = (P.RUN_POLICY_DIR, P.RUN_ROLLOUT_DIR)
OUTPUT_COLUMNS = ("policy", "evaluation")  # metrics.parquet's paths, relative to the run folder

# Run folders whose records this process is writing (write_run started and did not finish):
# a failure recorded there keeps this run's provenance.json and config.yaml, not an earlier run's.
_WRITING: set[Path] = set()


def clear_outputs(run_dir: Path, keep: tuple[str, ...] = ()) -> None:
    """Remove what an earlier run left in `run_dir`: the files of `RUN_FILES` and the folders
    of `RUN_FOLDERS` (but those in `keep`); Hydra's .hydra/, pipeline.log and anything else
    stay."""
    for name in RUN_FILES:
        if name not in keep:
            (run_dir / name).unlink(missing_ok=True)
    for name in RUN_FOLDERS:
        folder = run_dir / name
        if name in keep:
            continue
        if folder.is_symlink() or folder.is_file():
            folder.unlink()
        elif folder.is_dir():
            shutil.rmtree(folder)


def stored_path(path: str | None, run_dir: Path) -> str | None:
    """A path of a run's output as metrics.parquet stores it: relative to the run folder
    (posix) when it is inside it, else as given."""
    if path is None:
        return None
    try:
        return Path(path).relative_to(run_dir).as_posix()
    except ValueError:
        return str(path)


def stored_frame(frame: pl.DataFrame, run_dir: Path) -> pl.DataFrame:
    """`frame` with its `OUTPUT_COLUMNS` relative to the run folder (`stored_path`)."""
    columns = [pl.Series(name, [stored_path(v, run_dir) for v in frame[name].to_list()], dtype=pl.Utf8)
               for name in OUTPUT_COLUMNS if name in frame.columns]
    return frame.with_columns(columns) if columns else frame


def resolve_output(run_dir: str | os.PathLike, path: str | None,
                   recorded_dir: str | os.PathLike | None = None) -> Path | None:
    """Where a path that a run's records hold (metrics.parquet's ``policy`` / ``evaluation``, the
    summary's ``policy_path``) is now, the run folder being `run_dir`: a relative path is taken
    from the run folder. An absolute one (records written before the paths became relative,
    or the summary's) is looked up in the run folder first when it pointed into it (into
    `recorded_dir`, the summary's ``run_dir``, or into a ``policies/`` or ``rollouts/`` folder),
    so a moved or copied run folder finds its own files; else it is returned as written.
    None for no path."""
    if path is None or str(path) == "":
        return None
    run_dir, p = Path(run_dir), Path(path)
    if not p.is_absolute():
        return run_dir / p
    tails = []
    if recorded_dir:
        try:
            tails.append(p.relative_to(recorded_dir))
        except ValueError:
            pass
    tails += [Path(*p.parts[i:]) for i in range(len(p.parts) - 1, 0, -1) if p.parts[i] in RUN_FOLDERS]
    for tail in tails:
        if (run_dir / tail).exists():
            return run_dir / tail
    return p


def write_run(cfg: DictConfig, pairs, results, paths: P.Paths, overrides: list[str],
              record: bool = True, started: str | None = None) -> Path:
    """Write the run folder of `results` and (record=True) its rows in the run table and
    the latest report in paths.reports. Returns the path of summary.json."""
    from pipeline.config import to_yaml
    from pipeline.runs import append_runs

    run_dir = Path(results.run_dir).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    clear_outputs(run_dir)  # a run folder has one outcome: this one (no earlier policies, metrics, error)
    _WRITING.add(run_dir)
    try:
        run_id = run_dir.relative_to(paths.out).as_posix()
    except ValueError:
        run_id = run_dir.as_posix()
    started = started or time.strftime("%Y-%m-%dT%H:%M:%S%z")
    experiment = OmegaConf.select(cfg, "experiment")
    write_text(run_dir / P.RUN_CONFIG, to_yaml(cfg))
    for res in results.tasks:
        keep_outputs(run_dir, res)
    trials = stored_frame(results.trials, run_dir)  # the same bytes wherever the folder is
    write_parquet(run_dir / P.RUN_METRICS, trials)
    per_it = results.per_iteration
    if per_it is not None:
        write_parquet(run_dir / P.RUN_PER_ITERATION, per_it)
    data = {res.label: res.summary.get("data_sha256") for res in results.tasks}
    hashes = {label: config_hash(one, data.get(label)) for label, one in pairs}
    git = git_revision()
    provenance = {
        "run_id": run_id, "time": started, "run_dir": str(run_dir), "argv": command_line(),
        "overrides": list(overrides), "experiment": experiment, "git": git,
        "versions": package_versions(), "config_hash": hashes,
        "kernels": kernels.info(),
        "blas_threads": {v: os.environ.get(v) for v in
                         ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
        "tasks": {res.label: {"cache_keys": res.keys, "computed": res.computed,
                              "cached": res.cached, "stages": res.by_stage, **res.files} for res in results.tasks},
    }
    write_json(run_dir / P.RUN_PROVENANCE, provenance, sort_keys=False)
    summary = {"run_id": run_id, "run_dir": str(run_dir), "experiment": experiment,
               "overrides": list(overrides), "tasks": results.summary}
    write_json(run_dir / P.RUN_SUMMARY, summary, sort_keys=False)
    if record:
        from pipeline.runs import table_rows

        rows = table_rows(summary, provenance, run_dir, paths.out)
        if _in_multirun():
            append_runs(paths, rows)
        else:
            name = experiment or results.tasks[0].label if len(results.tasks) else "run"
            _latest_and_row(paths, paths.report_dir(str(name)), summary, trials, rows)
    _WRITING.discard(run_dir)
    return run_dir / P.RUN_SUMMARY


def _latest_and_row(paths: P.Paths, report: Path, summary: dict, trials, rows: list[dict]) -> None:
    """reports/latest/<name>/ replaced whole by this run's summary.json + metrics.parquet, then
    the run's row added to the table. The pair is written in a hidden sibling folder and swapped
    in by two renames, so the folder never holds one run's summary beside another's metrics; if
    the row cannot be added the pair it replaced goes back, so it never names a failed run. All
    under one lock (runs/.latest.lock): two runs finishing at once take turns, and the later
    one's pair stays."""
    from pipeline.cache import file_lock
    from pipeline.runs import append_runs

    with file_lock(paths.latest_lock):
        report.parent.mkdir(parents=True, exist_ok=True)
        for stale in report.parent.glob(f".{report.name}.*"):  # of a writer killed mid-swap
            shutil.rmtree(stale, ignore_errors=True)
        stage = report.parent / f".{report.name}.new-{os.getpid()}"
        stage.mkdir()
        write_parquet(stage / P.RUN_METRICS, trials)
        write_json(stage / P.RUN_SUMMARY, summary, sort_keys=False)
        previous = None
        if report.exists():
            previous = report.parent / f".{report.name}.old-{os.getpid()}"
            os.replace(report, previous)
        os.replace(stage, report)
        fsync_dir(report.parent)
        try:
            append_runs(paths, rows)
        except BaseException:
            shutil.rmtree(report, ignore_errors=True)
            if previous is not None:
                os.replace(previous, report)
            raise
        if previous is not None:
            shutil.rmtree(previous, ignore_errors=True)


def keep_outputs(run_dir: Path, res) -> None:
    """Hard-link what a task's metrics refer to into the run folder, so deleting .cache/ loses
    nothing a run reports: each trial's policy (policies/<label>/trial<i>.npz; a task on a
    user's file: policies/<label>.npz) and evaluation rollouts (rollouts/<label>/trial<i>/).
    The `policy` and `evaluation` columns of the task's trials, and a file task's
    ``policy_path``, point there (absolute; metrics.parquet stores them relative to the run
    folder: `stored_frame`)."""
    from pipeline.stages import POLICY, ROLLOUT_FILES

    label = P.safe_name(res.label, "task label")
    if res.task == "from_dataset":
        target = hard_link(res.entries[0]["fit"].file(POLICY), run_dir / P.RUN_POLICY_DIR / f"{label}.npz")
        res.summary["policy_path"] = str(target)
        res.trials = res.trials.with_columns(pl.lit(str(target)).alias("policy"))
        return
    policies, evaluations = [], []
    for i, entries in enumerate(res.entries):
        policies.append(str(hard_link(entries["fit"].file(POLICY),
                                 run_dir / P.RUN_POLICY_DIR / label / f"trial{i}.npz")))
        folder = run_dir / P.RUN_ROLLOUT_DIR / label / f"trial{i}"
        for name in ROLLOUT_FILES:
            if entries["evaluate"].has(name):
                hard_link(entries["evaluate"].file(name), folder / name)
        evaluations.append(str(folder) if folder.is_dir() else None)
    res.trials = res.trials.with_columns(pl.Series("policy", policies, dtype=pl.Utf8),
                                         pl.Series("evaluation", evaluations, dtype=pl.Utf8))


def _in_multirun() -> bool:
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN
    except Exception:  # noqa: BLE001 - no Hydra: a plain Python call
        return False


def record_failure(run_dir: str | os.PathLike, paths: P.Paths, cfg_or_overrides=None,
                   error: BaseException | str = "", status: str = "failed",
                   started: str | None = None, bug: bool = False) -> Path:
    """Record a run that failed during its stages: ``error.json`` in its folder (status, the
    error's type and one-line message, the time, the overrides, the task, whether it was a
    bug) and its row in the run table (status failed, or "interrupted" for a kill). Returns
    the path of error.json.

    cfg_or_overrides : the run's config (its overrides are taken from Hydra or the run
        folder's .hydra/overrides.yaml) or the list of overrides; None: from .hydra/.
    started : the run's start time (ISO 8601), if known.
    """
    import errno as _errno
    import json

    import yaml

    from pipeline.runs import STATUSES, append_runs, table_rows

    if status not in STATUSES[1:]:
        raise ValueError(f"status must be one of {', '.join(STATUSES[1:])}, got {status!r}")
    run_dir = Path(run_dir).resolve()
    doc = {"status": status, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "started": started,
           "bug": bool(bug)}
    if isinstance(error, BaseException):
        lines = str(error).strip().splitlines()
        code = _errno.errorcode.get(error.errno) if isinstance(error, OSError) and error.errno else None
        doc["type"] = type(error).__name__
        doc["message"] = (lines[0] if lines else "") + (f" ({code})" if code else "")
    else:
        lines = str(error).strip().splitlines()
        doc["type"], doc["message"] = None, lines[0] if lines else ""
    overrides = None
    if isinstance(cfg_or_overrides, DictConfig):
        cfg = cfg_or_overrides
        doc["experiment"] = OmegaConf.select(cfg, "experiment")
        doc["task"] = OmegaConf.select(cfg, "task.name")
        doc["label"] = OmegaConf.select(cfg, "name") or doc["task"]
        try:
            doc["config_hash"] = config_hash(cfg)
        except Exception:  # noqa: BLE001 - a config that fails to resolve has no hash
            doc["config_hash"] = None
        try:
            from hydra.core.hydra_config import HydraConfig

            if HydraConfig.initialized():
                overrides = list(HydraConfig.get().overrides.task)
        except Exception:  # noqa: BLE001 - no Hydra: a plain Python call
            pass
    elif cfg_or_overrides is not None:
        overrides = [str(o) for o in cfg_or_overrides]
    hydra_overrides = run_dir / ".hydra" / "overrides.yaml"
    if overrides is None and hydra_overrides.is_file():
        overrides = yaml.safe_load(hydra_overrides.read_text()) or []
    doc["overrides"] = overrides or []
    try:
        doc["run_id"] = run_dir.relative_to(paths.out).as_posix()
    except ValueError:
        doc["run_id"] = run_dir.as_posix()
    # one outcome per folder, and no metrics or policies for a failure; this run's provenance and
    # config stay if it got as far as writing them, an earlier run's go
    ours = run_dir in _WRITING
    _WRITING.discard(run_dir)
    if run_dir.is_dir():
        clear_outputs(run_dir, keep=(P.RUN_PROVENANCE, P.RUN_CONFIG) if ours else ())
    target = write_json(run_dir / P.RUN_ERROR, doc, sort_keys=False)
    provenance = None
    if (run_dir / P.RUN_PROVENANCE).is_file():
        provenance = json.loads((run_dir / P.RUN_PROVENANCE).read_text())
    append_runs(paths, table_rows(None, provenance, run_dir, paths.out, error=doc))
    return target
