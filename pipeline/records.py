"""Run records: what a run folder keeps, and its rows in the run table.

A run folder holds

    config.yaml            the resolved config
    metrics.parquet        one row per (task label, trial)
    per_iteration.parquet  one row per (task label, trial, iteration), with eval.per_iteration
    provenance.json        run id, time, git revision, package versions, overrides, cache keys
    summary.json           one entry per task run (printed at the end)
    policies/<label>.npz   task=from_dataset: the fitted policy
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from importlib import metadata as _metadata
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from pipeline import kernels
from pipeline import paths as P
from pipeline.cache import digest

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
    """{"revision": sha or None, "dirty": bool or None} of the project checkout."""
    def git(*args):
        return subprocess.run(["git", "-C", str(P.PROJECT_ROOT), *args], capture_output=True,
                              text=True, timeout=10)
    try:
        rev = git("rev-parse", "HEAD")
        if rev.returncode != 0:
            return {"revision": None, "dirty": None}
        status = git("status", "--porcelain", "--untracked-files=no")
        return {"revision": rev.stdout.strip(), "dirty": bool(status.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"revision": None, "dirty": None}


def config_hash(cfg: DictConfig) -> str:
    """Hash of the resolved config without paths and labels: equal hashes, equal results."""
    doc = OmegaConf.to_container(cfg, resolve=True)
    for key in ("paths", "name", "hydra"):
        doc.pop(key, None)
    return digest(doc)


def _atomic_write(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_json(path: Path, doc) -> None:
    _atomic_write(path, lambda p: p.write_text(json.dumps(doc, indent=1, allow_nan=False, default=str) + "\n"))


def _nan_to_none(value):
    if isinstance(value, float) and value != value:
        return None
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_nan_to_none(v) for v in value]
    return value


def write_run(cfg: DictConfig, pairs, results, paths: P.Paths, overrides: list[str],
              record: bool = True, started: str | None = None) -> Path:
    """Write the run folder of `results` and (record=True) its rows in the run table and
    the latest report in paths.reports. Returns the path of summary.json."""
    from pipeline.config import to_yaml
    from pipeline.runs import append_runs

    run_dir = Path(results.run_dir).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    try:
        run_id = run_dir.relative_to(paths.out).as_posix()
    except ValueError:
        run_id = run_dir.as_posix()
    started = started or time.strftime("%Y-%m-%dT%H:%M:%S%z")
    experiment = OmegaConf.select(cfg, "experiment")
    _atomic_write(run_dir / P.RUN_CONFIG, lambda p: p.write_text(to_yaml(cfg)))
    trials = results.trials
    _atomic_write(run_dir / P.RUN_METRICS, lambda p: trials.write_parquet(p))
    per_it = results.per_iteration
    if per_it is not None:
        _atomic_write(run_dir / P.RUN_PER_ITERATION, lambda p: per_it.write_parquet(p))
    for res in results.tasks:
        if res.task == "from_dataset":
            target = run_dir / P.RUN_POLICY_DIR / f"{res.label}.npz"
            target.parent.mkdir(exist_ok=True)
            shutil.copyfile(res.summary["policy_path"], target)
            res.summary["cached_policy_path"] = res.summary["policy_path"]
            res.summary["policy_path"] = str(target)
    hashes = {label: config_hash(one) for label, one in pairs}
    git = git_revision()
    provenance = {
        "run_id": run_id, "time": started, "run_dir": str(run_dir), "argv": sys.argv,
        "overrides": list(overrides), "experiment": experiment, "git": git,
        "versions": package_versions(), "config_hash": hashes,
        "kernels": kernels.info(),
        "blas_threads": {v: os.environ.get(v) for v in
                         ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
        "tasks": {res.label: {"cache_keys": res.keys, "computed": res.computed,
                              "cached": res.cached, "stages": res.by_stage, **res.files} for res in results.tasks},
    }
    _write_json(run_dir / P.RUN_PROVENANCE, provenance)
    summary = {"run_id": run_id, "run_dir": str(run_dir), "experiment": experiment,
               "overrides": list(overrides), "tasks": _nan_to_none(results.summary)}
    _write_json(run_dir / P.RUN_SUMMARY, summary)
    if record:
        rows = []
        for res in results.tasks:
            s = res.summary
            rows.append({
                "run_id": run_id, "time": started, "label": res.label, "task": res.task,
                "experiment": experiment, "overrides": " ".join(overrides),
                "config_hash": hashes[res.label], "git_revision": git["revision"],
                "git_dirty": git["dirty"], "trials": s.get("trials"),
                **{k: s.get(k) for k in ("cost_mean", "cost_sd", "t_up_mean", "t_up_sd",
                                         "success_rate", "open_time_mean", "open_time_sd",
                                         "converged", "n_models_mean", "td_rmse_heldout")},
                "computed": res.computed, "run_dir": str(run_dir),
            })
        append_runs(paths, rows)
        if not _in_multirun():
            name = experiment or results.tasks[0].label if len(results.tasks) else "run"
            report = paths.report_dir(str(name))
            _write_json(report / P.RUN_SUMMARY, summary)
            _atomic_write(report / P.RUN_METRICS, lambda p: trials.write_parquet(p))
    return run_dir / P.RUN_SUMMARY


def _in_multirun() -> bool:
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN
    except Exception:  # noqa: BLE001 - no Hydra: a plain Python call
        return False
