"""A run of ``python -m pipeline``: its tasks as nodes of the stage graph, run, and read back.

    plan(cfg)            -> one TaskPlan per task: the nodes of every trial, and the task's table
    run_experiment(cfg)  -> Results: the graph run (pipeline.graph.run), summaries, run records

A simulated task of n trials is n chains generate -> noise -> fit -> evaluate (trial i seeded
by SeedSequence(seed, spawn_key=(i, stage))) and one `trials` node that gathers them. A task on
a user's file is load -> noise -> fit (all episodes, and the training episodes) -> diagnose;
its split into training and held-out episodes needs the data, so it is planned in two steps.
On a folder or glob of Parquet shards the same chain runs streamed: load_shards -> noise_shards
-> fit_shards -> diagnose_shards (pipeline.data.shards).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
from omegaconf import DictConfig

from pipeline import config as _config
from pipeline import graph
from pipeline.cache import Cache, Entry, digest, file_sha256
from pipeline.params import (
    data_params,
    eval_params,
    execution_params,
    floats,
    model_params,
    noise_params,
    plain,
    seed_doc,
    seed_for,
    system_params,
)
from pipeline.paths import Paths
from pipeline.stages import (
    DATASET,
    DIAGNOSTICS,
    FIT_INFO,
    PER_ITERATION,
    POLICY,
    TRIALS,
    make_system,
)
from pipeline.summary import summarise

log = logging.getLogger("pipeline")

# =============================================================================================
# Plans
# =============================================================================================


@dataclass
class TaskPlan:
    """The nodes of one task of a run."""

    label: str
    task: str
    cfg: DictConfig
    trials: list[dict[str, graph.Node]] = field(default_factory=list)  # per trial: stage -> node
    table: graph.Node | None = None  # the `trials` node (simulated tasks)
    gamma_sample: float | None = None

    @property
    def targets(self) -> list[graph.Node]:
        if self.table is not None:
            return [self.table]
        return [n for t in self.trials for n in t.values()]


def plan_simulated(label: str, cfg: DictConfig) -> TaskPlan:
    """generate -> noise -> fit -> evaluate for every trial, and the task's `trials` table."""
    system, data = system_params(cfg), data_params(cfg)
    level, ev = noise_params(cfg), eval_params(cfg)
    model = model_params(cfg, float(make_system(system).dt))
    execution = execution_params(cfg)
    seed, n = int(cfg.seed), int(cfg.trials)
    out = TaskPlan(label, str(cfg.task.name), cfg, gamma_sample=model["gamma_sample"])
    inputs = {}
    for i in range(n):
        gen = graph.node("generate", {"system": system, "data": data,
                                      "seed": seed_doc(seed_for(seed, i, "generate"))})
        noisy = graph.node("noise", {"noise": level, "seed": seed_doc(seed_for(seed, i, "noise"))},
                           {"data": gen})
        fitted = graph.node("fit", {"model": model, "episodes": None}, {"data": noisy},
                            context={"execution": execution})
        evaluated = graph.node("evaluate", {"system": system, "eval": ev}, {"policy": fitted})
        out.trials.append({"generate": gen, "noise": noisy, "fit": fitted, "evaluate": evaluated})
        inputs[f"fit/{i}"], inputs[f"evaluate/{i}"] = fitted, evaluated
    out.table = graph.node("trials", {"label": label, "task": out.task, "trials": n}, inputs)
    return out


def plan(cfg: DictConfig) -> list[TaskPlan]:
    """The validated plan of every simulated task of `cfg` (a task on a file: `run_experiment`)."""
    return [plan_simulated(label, one) for label, one in _config.check(cfg)
            if one.task.source != "dataset"]


# =============================================================================================
# Results
# =============================================================================================


@dataclass
class TaskResult:
    """What one task of a run produced.

    entries : per trial, stage -> the cache entry of its output (open files through these).
    table : the entry of the task's `trials` node (simulated tasks).
    """

    label: str
    task: str
    summary: dict
    trials: pl.DataFrame                       # one row per trial
    per_iteration: pl.DataFrame | None = None  # one row per (trial, iteration)
    entries: list[dict[str, Entry]] = field(default_factory=list)
    table: Entry | None = None
    files: dict = field(default_factory=dict)  # notable files (datasets)
    computed: int = 0
    cached: int = 0
    by_stage: dict = field(default_factory=dict)  # stage -> {"computed": n, "cached": n}

    @property
    def keys(self) -> list[dict]:
        """The cache keys of each trial's stages."""
        return [{"trial": i, **{s: (e.key if e is not None else None) for s, e in t.items()}}
                for i, t in enumerate(self.entries)]

    def file(self, trial: int, stage: str, name: str) -> Path:
        """A file of one trial's stage output, through its cache entry."""
        return self.entries[trial][stage].file(name)


@dataclass
class Results:
    """What `run_experiment` returns: one TaskResult per task, and the run folder if any."""

    tasks: list[TaskResult]
    run_dir: Path | None = None
    summary_path: Path | None = None

    @property
    def summary(self) -> list[dict]:
        return [t.summary for t in self.tasks]

    @property
    def trials(self) -> pl.DataFrame:
        """Per-trial metrics of every task, with a `label` column."""
        return pl.concat([t.trials for t in self.tasks], how="diagonal_relaxed")

    @property
    def per_iteration(self) -> pl.DataFrame | None:
        frames = [t.per_iteration for t in self.tasks if t.per_iteration is not None]
        return pl.concat(frames, how="diagonal_relaxed") if frames else None


def _counts(outcome: graph.Outcome, nodes: list[graph.Node]) -> tuple[int, int, dict]:
    """(computed, cached, per stage) of the given nodes in an outcome."""
    by: dict[str, dict[str, int]] = {}
    for n in graph.closure(nodes):
        c = by.setdefault(n.stage, {"computed": 0, "cached": 0})
        c["computed" if n.key in outcome.computed_keys else "cached"] += 1
    return (sum(c["computed"] for c in by.values()), sum(c["cached"] for c in by.values()), by)


def read_simulated(p: TaskPlan, outcome: graph.Outcome, entries: bool = True) -> TaskResult:
    """A simulated task's TaskResult from the entries of its nodes (``entries=False``: from its
    trials table alone, ``TaskResult.entries`` empty: for readers of the table only)."""
    table = outcome[p.table]
    frame = pl.read_parquet(table.file(TRIALS))
    per_it = pl.read_parquet(table.file(PER_ITERATION)) if table.has(PER_ITERATION) else None
    summary = summarise(p.label, p.task, frame)
    summary["n_samples"] = int(frame["n_samples"][0]) if len(frame) else 0
    summary["gamma_sample"] = p.gamma_sample
    trial_entries = [{s: outcome[n] for s, n in t.items()} for t in p.trials] if entries else []
    computed, cached, by = _counts(outcome, [p.table])
    return TaskResult(p.label, p.task, summary, frame, per_it, trial_entries, table,
                      computed=computed, cached=cached, by_stage=by)


# =============================================================================================
# A task on a user's file
# =============================================================================================


@dataclass
class DatasetPlan:
    """The nodes of a task on a user's file or shards, planned in two steps: load and noise
    first; the fits and diagnostics once the data's dimensions and episodes are known."""

    kind: str             # "" (one file) or "_shards" (a folder or glob of Parquet shards)
    data_path: str
    loaded: graph.Node
    noisy: graph.Node


def plan_dataset(cfg: DictConfig) -> DatasetPlan:
    """The first step of a task on a user's data: its load and noise nodes."""
    from pipeline.data import shards

    seed = int(cfg.seed)
    noise = {"noise": noise_params(cfg), "seed": seed_doc(seed_for(seed, 0, "noise"))}
    spec = str(cfg.data.path)
    if shards.is_sharded(spec):
        paths = shards.shard_paths(spec)
        loaded = graph.node("load_shards", {"suffix": "shards", "shards_sha256": [file_sha256(p) for p in paths]},
                            context={"paths": [str(p) for p in paths]})
        return DatasetPlan("_shards", spec, loaded, graph.node("noise_shards", noise, {"data": loaded}))
    path = Path(spec).expanduser().resolve()
    suffix = path.suffix.lower()
    mcap_args = plain(cfg.data.mcap) or {}
    bounds = None
    if cfg.model.u_min is not None and cfg.model.u_max is not None:
        bounds = (np.atleast_1d(floats(cfg.model.u_min)).tolist(), np.atleast_1d(floats(cfg.model.u_max)).tolist())
    loaded = graph.node("load", {"file_sha256": file_sha256(path), "suffix": suffix,
                                 "mcap": mcap_args if suffix == ".mcap" else {}, "bounds": bounds},
                        context={"path": str(path)})
    return DatasetPlan("", str(path), loaded, graph.node("noise", noise, {"data": loaded}))


def _after_load(cfg: DictConfig, p: DatasetPlan, noisy: Entry) -> tuple[dict, np.ndarray]:
    """The model's params and the episode of every sample, from the loaded (noisy) data: an
    .mcap's or the shards' dimensions and bounds are known only now, so the model is checked
    against them again."""
    if p.kind == "_shards":
        from pipeline.data import shards

        noisy_paths = shards.entry_shards(noisy)
        meta = shards.inspect(noisy_paths)
        b = meta["action_bounds"]
        _config.check_model(cfg, int(meta["n_obs"]), int(meta["n_act"]),
                            (np.asarray(b["low"], dtype=float).tolist(), np.asarray(b["high"], dtype=float).tolist()))
        return model_params(cfg, float(meta["sample_period"])), shards.episode_column(noisy_paths)
    from pipeline.data.dataset import read_dataset

    ds = read_dataset(noisy.file(DATASET))
    _config.check_model(cfg, ds.n_obs, ds.n_act, tuple(np.asarray(b, dtype=float).tolist()
                                                       for b in ds.action_bounds))
    return model_params(cfg, float(ds.metadata["sample_period"])), ds.frame["episode"].to_numpy()


def plan_dataset_fits(cfg: DictConfig, p: DatasetPlan, model: dict, episode: np.ndarray) -> dict[str, graph.Node]:
    """The second step: fit (all episodes), fit_train (the training episodes, when some are held
    out) and diagnose; the split drawn from the episode numbers. Returns stage -> node."""
    seed = int(cfg.seed)
    episodes = np.unique(episode)
    fraction = float(cfg.eval.holdout_fraction)
    n_out = min(max(int(round(fraction * episodes.size)), 1), episodes.size - 1) \
        if fraction > 0 and episodes.size >= 2 else 0
    rng = np.random.default_rng(seed_for(seed, 0, "split"))
    heldout = sorted(int(e) for e in rng.permutation(episodes)[:n_out])
    train = sorted(int(e) for e in episodes if int(e) not in set(heldout))
    execution = execution_params(cfg)
    final = graph.node("fit" + p.kind, {"model": model, "episodes": None}, {"data": p.noisy},
                       context={"execution": execution})
    nodes = {"load": p.loaded, "noise": p.noisy, "fit": final}
    diag_inputs = {"final": final, "data": p.noisy}
    if heldout:
        nodes["fit_train"] = diag_inputs["train"] = graph.node(
            "fit" + p.kind, {"model": model, "episodes": train}, {"data": p.noisy}, context={"execution": execution})
    nodes["diagnose"] = graph.node("diagnose" + p.kind, {"heldout": heldout}, diag_inputs)
    return nodes


def dataset_status(cfg: DictConfig, cache: Cache) -> tuple[graph.Status, list[str]]:
    """What a task on a user's data would run (nothing is computed): the status of every node
    known now, and the stages that cannot be planned before the data are loaded (their keys
    need the data's dimensions and episodes), e.g. ["fit", "diagnose"]."""
    p = plan_dataset(cfg)
    noisy = cache.lookup(p.noisy.stage, p.noisy.key)
    if noisy is None:
        return graph.status(cache, [p.noisy]), ["fit" + p.kind, "diagnose" + p.kind]
    model, episode = _after_load(cfg, p, noisy)
    nodes = plan_dataset_fits(cfg, p, model, episode)
    return graph.status(cache, [nodes["diagnose"], nodes["fit"]]), []


def _dataset_task(label: str, cfg: DictConfig, cache: Cache) -> TaskResult:
    """load -> noise -> fit (all / training episodes) -> diagnose on a user's file, or the same
    chain streamed on a folder or glob of Parquet shards (pipeline.data.shards)."""
    p = plan_dataset(cfg)
    first = graph.run(cache, [p.noisy])
    model, episode = _after_load(cfg, p, first[p.noisy])
    nodes = plan_dataset_fits(cfg, p, model, episode)
    second = graph.run(cache, [nodes["diagnose"], nodes["fit"]])
    entries = {s: second[n] for s, n in nodes.items()}
    info = json.loads(entries["fit"].file(FIT_INFO).read_text())
    diag = json.loads(entries["diagnose"].file(DIAGNOSTICS).read_text())
    row = {"label": label, "task": "from_dataset", "trial": 0, "n_models": info["n_models"],
           "n_iter": info["n_iter"], "converged": info["converged"],
           "support_min": info["support_min"], "support_median": info["support_median"],
           "n_samples": info["n_samples"], "td_rmse_heldout": diag["td_rmse_heldout"],
           "td_rmse_train": diag["td_rmse_train"], "on_bounds_fraction": diag["on_bounds_fraction"]}
    summary = {"label": label, "task": "from_dataset", "trials": 1, "cost_mean": None,
               "cost_sd": None, "converged": int(info["converged"]), "n_iter": info["n_iter"],
               "n_samples": info["n_samples"], "n_episodes": diag["n_episodes"],
               "n_models": info["n_models"], "support_min": info["support_min"],
               "support_median": info["support_median"],
               "td_rmse_heldout": diag["td_rmse_heldout"], "td_rmse_train": diag["td_rmse_train"],
               "heldout_episodes": diag["heldout_episodes"],
               "on_bounds_fraction": diag["on_bounds_fraction"],
               "on_bounds_fraction_per_dim": diag["on_bounds_fraction_per_dim"],
               "gamma_sample": model["gamma_sample"], "sample_period": float(model["dt"]),
               "data_path": p.data_path,
               "data_sha256": p.loaded.params.get("file_sha256") or digest(p.loaded.params["shards_sha256"]),
               "n_models_mean": info["n_models"],  # the run table's column (one fit: its K)
               "policy_path": str(entries["fit"].file(POLICY)), "warnings": info["warnings"],
               "cycle": info.get("cycle")}
    counted = [first.counter, second.counter]
    by: dict[str, dict[str, int]] = {}
    for c in counted:
        for s, v in c.by_stage.items():
            row_ = by.setdefault(s, {"computed": 0, "cached": 0})
            row_["computed"] += v["computed"]
            row_["cached"] += v["cached"]
    # the second run finds load and noise again: count them once
    for s in ("load" + p.kind, "noise" + p.kind):
        if s in by:
            by[s]["cached"] -= 1
    return TaskResult(label, "from_dataset", summary, pl.DataFrame([row]), None, [entries],
                      computed=sum(v["computed"] for v in by.values()),
                      cached=sum(v["cached"] for v in by.values()), by_stage=by)


# =============================================================================================
# The whole run
# =============================================================================================


def _export(paths: Paths, task: str, entry: Entry) -> Path:
    """Hard-link a generated dataset into paths.datasets (a copy across file systems)."""
    from pipeline.io import hard_link

    source = entry.file(DATASET)
    target = paths.dataset_export(task, entry.key)
    if target.exists() and (os.path.samefile(target, source) or file_sha256(target) == file_sha256(source)):
        return target
    return hard_link(source, target)


def run_experiment(cfg: DictConfig, run_dir: str | os.PathLike | None = None,
                   overrides: list[str] | None = None, record: bool = True,
                   launcher: graph.Launcher | None = None) -> Results:
    """Run every task of `cfg` (validated first): all stages of all trials, through the graph.

    cfg : a composed config (``pipeline.config.compose([...])`` or Hydra's)
    run_dir : the run folder for the run records (config, metrics, provenance, summary);
        None writes no records.
    overrides : the command-line overrides, for the run table.
    record : also append to the run table and write reports/ (only with a run_dir).
    launcher : where the graph's waves run (default: in this process).

    Returns `Results` (per-task summaries, per-trial frames, per-iteration frames, entries).
    """
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    pairs = _config.check(cfg)  # every task valid before any work
    paths = Paths.from_config(pairs[0][1].paths)
    cache = Cache(paths.cache)
    plans = {label: plan_simulated(label, one) for label, one in pairs if one.task.source != "dataset"}
    outcome = graph.run(cache, [n for p in plans.values() for n in p.targets], launcher)
    results = []
    for label, one in pairs:
        if one.task.source == "dataset":
            res = _dataset_task(label, one, cache)
        else:
            res = read_simulated(plans[label], outcome)
            if one.data.export:
                res.files["datasets"] = sorted({str(_export(paths, res.task, t["generate"]))
                                                for t in res.entries})
        log.info(f"{label}: {res.computed} stage(s) computed, {res.cached} from the cache")
        results.append(res)
    out = Results(results)
    if run_dir is not None:
        from pipeline import records

        out.run_dir = Path(run_dir)
        out.summary_path = records.write_run(cfg, pairs, out, paths, overrides or [], record=record,
                                             started=started)
    return out


__all__ = ["DatasetPlan", "Results", "TaskPlan", "TaskResult", "dataset_status", "plan", "plan_dataset",
           "plan_dataset_fits", "plan_simulated", "read_simulated", "run_experiment"]
