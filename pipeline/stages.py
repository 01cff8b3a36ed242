"""The stages of one trial, and the run of a whole experiment.

    task + data + seed -> generate -> dataset.parquet -> noise -> dataset.parquet
                                     model config -> fit -> policy.npz + fit.json
                                     eval config  -> evaluate -> starts.parquet (+ rollouts)
    all trials (all tasks) -> report -> summary.json, metrics.parquet, run table

Each stage is a plain function from its declared inputs and parameters to the files it
writes into a folder it is given. `run_experiment` wires them through the cache
(`pipeline.cache`): a stage's key is the hash of its own parameters (`*_params`), the keys
of its inputs and its code version, so nothing else can change its output.

Seeds: trial i of a run with ``seed = s`` uses ``SeedSequence(s, spawn_key=(i, stage))``
(the same as ``SeedSequence(s).spawn(i + 1)[i].spawn(stage + 1)[stage]``), so one trial can
be re-run alone, by any launcher, in any order, with the same bytes.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from omegaconf import DictConfig, ListConfig, OmegaConf

from pipeline import config as _config
from pipeline.cache import Cache, code_version, digest, file_sha256
from pipeline.paths import Paths

log = logging.getLogger("pipeline")

# Bump a stage's CODE_VERSION when its own code changes what it writes. The code version in
# a key also holds the package version and the digest of the sources the stage runs (SOURCES).
CODE_VERSION = {"generate": 1, "load": 1, "noise": 1, "fit": 1, "evaluate": 1, "diagnose": 1}
SOURCES = {
    "generate": ("sims", "pipeline.data.dataset"),
    "load": ("pipeline.data.dataset", "pipeline.data.mcap_io"),
    "noise": ("pipeline.data.noise", "pipeline.data.dataset"),
    "fit": ("lwlspi", "pipeline.data.dataset"),
    "evaluate": ("sims", "lwlspi"),
    "diagnose": ("lwlspi", "pipeline.data.dataset"),
}
# The stage index in a trial's spawn key (trial, stage).
SEED_STAGE = {"generate": 0, "noise": 1, "split": 2}

DATASET = "dataset.parquet"
POLICY = "policy.npz"
FIT_INFO = "fit.json"
STARTS = "starts.parquet"
ITERATIONS = "iterations.parquet"
DIAGNOSTICS = "diagnostics.json"
ROLLOUT_FILES = ("state.npy", "action.npy", "cost.npy", "observation.npy")

# The paper's numbers, printed beside ours: (mean, s.d.); success in percent.
PAPER = {
    "pendulum": {"cost": (-1.79, 1.43), "t_up": (3.06, 1.11)},
    "door_pull": {"success": 100, "open_time": (1.04, 0.08), "cost": (-2.13, 0.08)},
    "door_push": {"success": 100, "open_time": (1.02, 0.11), "cost": (-2.16, 0.11)},
    "door_pull_closer": {"success": 45, "open_time": (1.35, 0.30), "cost": (-0.79, 0.92)},
    "door_push_obstacle": {"success": 75, "open_time": (1.10, 0.16), "cost": (-1.58, 0.95)},
    "door_swing": {"success": 75, "open_time": (1.20, 0.61), "cost": (-1.95, 0.54)},
    "door_swing_extra": {"success": 100, "open_time": (1.39, 0.29), "cost": (-1.86, 0.25)},
}


def seed_for(seed: int, trial: int, stage: str) -> np.random.SeedSequence:
    """The SeedSequence of one stage of one trial."""
    return np.random.SeedSequence(int(seed), spawn_key=(int(trial), SEED_STAGE[stage]))


def _seed_doc(ss: np.random.SeedSequence) -> dict:
    return {"entropy": int(ss.entropy), "spawn_key": [int(k) for k in ss.spawn_key]}


def _plain(node) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, (DictConfig, ListConfig)) else node


# =============================================================================================
# Stage parameters: the config subtree each stage reads, typed, as hashed into its key
# =============================================================================================


def system_params(cfg: DictConfig) -> dict:
    return {"system": str(cfg.task.system), "params": _plain(cfg.task.params) or {}}


def data_params(cfg: DictConfig) -> dict:
    d = cfg.data
    # the effective number of trajectories, so 5 x factor 7 and 35 x factor 1 share a cache entry
    return {"n_episodes": int(d.n_episodes) * int(d.episodes_factor), "n_steps": int(d.n_steps), "hold": int(d.hold),
            "n_samples": None if d.n_samples is None else int(d.n_samples)}


def noise_params(cfg: DictConfig) -> dict:
    return {"level": float(cfg.noise.level)}


def _floats(value):
    if value is None:
        return None
    value = _plain(value)
    return [float(v) for v in value] if isinstance(value, list) else float(value)


def model_params(cfg: DictConfig, dt: float) -> dict:
    """The LWLSPI arguments; gamma is the per-sample discount the learner gets."""
    m = cfg.model
    gamma, period = float(m.gamma), None if m.gamma_period is None else float(m.gamma_period)
    # gamma per gamma_period seconds -> per sample of dt seconds
    gamma_sample = gamma if period is None else gamma ** (dt / period)
    return {
        "sigma2": _floats(m.sigma2), "w_min": float(m.w_min), "gamma": gamma,
        "gamma_period": period, "dt": float(dt), "gamma_sample": gamma_sample,
        "max_iter": int(m.max_iter), "tol": float(m.tol), "ridge": float(m.ridge),
        "policy_improvement": str(m.policy_improvement),
        "u_min": _floats(m.u_min), "u_max": _floats(m.u_max), "extra": _plain(m.extra) or {},
    }


def eval_params(cfg: DictConfig) -> dict:
    e = cfg.eval
    return {"duration": float(e.duration), "control_every": int(e.control_every),
            "per_iteration": bool(e.per_iteration), "save_rollouts": bool(e.save_rollouts)}


# =============================================================================================
# The stages (plain functions: inputs and parameters in, files written into out_dir)
# =============================================================================================


def _make_system(system: dict):
    import sims

    return sims.make_system(system["system"], **dict(system["params"]))


def generate(system: dict, data: dict, seed: np.random.SeedSequence, out_dir: Path) -> list[str]:
    """Motor babbling on the simulator: writes dataset.parquet (pipeline.data.dataset format)."""
    import sims
    from pipeline.data.dataset import write_dataset

    env = _make_system(system)
    rng = np.random.default_rng(seed)
    n_steps, n_samples = data["n_steps"], data["n_samples"]
    n_episodes = data["n_episodes"] if n_samples is None else math.ceil(n_samples / n_steps)
    tr = sims.babble(env, rng, n_episodes, n_steps, hold=data["hold"])
    if n_samples is not None and n_samples < len(tr):  # cut the last trajectory
        from dataclasses import fields

        tr = type(tr)(**{f.name: getattr(tr, f.name)[:n_samples] for f in fields(tr)})
        truncated = tr.truncated.copy()
        truncated[-1] = not tr.terminated[-1]
        tr = tr.replace(truncated=truncated)
    metadata = {
        "system": {"name": system["system"], "params": system["params"]},
        "sample_period": env.dt,
        "action_bounds": {"low": env.u_min.tolist(), "high": env.u_max.tolist()},
        "seed": _seed_doc(seed),
        "exploration": {"kind": "babble", "hold": data["hold"], "n_episodes": n_episodes,
                        "n_steps": n_steps, "n_samples": len(tr)},
    }
    write_dataset(out_dir / DATASET, tr, metadata)
    return [DATASET]


def load(path: Path, mcap_args: dict, bounds: tuple | None, out_dir: Path) -> list[str]:
    """A user's file as a dataset: a .parquet is validated and copied; an .mcap is imported."""
    from pipeline.data.dataset import read_dataset, write_dataset

    if path.suffix.lower() == ".parquet":
        read_dataset(path)  # validates (raises DatasetError naming the problem)
        shutil.copyfile(path, out_dir / DATASET)
        return [DATASET]
    from pipeline.data.mcap_io import import_mcap, read_mcap_metadata

    tr = import_mcap(path, **mcap_args)
    meta = read_mcap_metadata(path) or {}
    t = np.asarray(tr.time, dtype=float)
    steps = np.diff(t)[np.diff(tr.episode) == 0]
    dt = float(meta.get("sample_period") or (np.median(steps) if steps.size else 1.0))
    if bounds is None:
        ab = meta.get("action_bounds")
        bounds = (ab["low"], ab["high"]) if ab else (tr.action.min(0).tolist(), tr.action.max(0).tolist())
    metadata = {"system": meta.get("system", {"name": "recorded", "params": {}}),
                "sample_period": dt, "action_bounds": {"low": bounds[0], "high": bounds[1]},
                "source": {"mcap": path.name, "import": mcap_args}}
    write_dataset(out_dir / DATASET, tr, metadata)
    return [DATASET]


def noise(dataset: Path, params: dict, seed: np.random.SeedSequence, out_dir: Path) -> list[str]:
    """Sensor noise on y and j (pipeline.data.noise): writes dataset.parquet."""
    from pipeline.data.dataset import read_dataset, write_dataset
    from pipeline.data.noise import add_noise

    ds = read_dataset(dataset)
    tr = add_noise(ds.transitions(), params["level"], np.random.default_rng(seed))
    metadata = dict(ds.metadata, noise={"level": params["level"], "seed": _seed_doc(seed)})
    write_dataset(out_dir / DATASET, tr, metadata)
    return [DATASET]


def _model(params: dict, bounds: tuple[np.ndarray, np.ndarray]):
    from lwlspi import LWLSPI

    u_min = bounds[0] if params["u_min"] is None else params["u_min"]
    u_max = bounds[1] if params["u_max"] is None else params["u_max"]
    return LWLSPI(sigma2=params["sigma2"], w_min=params["w_min"], gamma=params["gamma_sample"],
                  u_min=u_min, u_max=u_max, max_iter=params["max_iter"], tol=params["tol"],
                  ridge=params["ridge"], policy_improvement=params["policy_improvement"],
                  initial_policy=None, **params["extra"])


def fit(dataset: Path, params: dict, out_dir: Path, episodes: list[int] | None = None) -> list[str]:
    """LWLSPI on the dataset (or on some of its episodes): writes policy.npz and fit.json.

    fit.json: n_models, n_iter, converged, cycle, the data support of the models (sum over
    the data of each model's normalised weight: min and median), warnings, the history
    (relative change, TD error, rank-deficient models per iteration).
    """
    from pipeline.data.dataset import read_dataset

    ds = read_dataset(dataset)
    y, u, y_next, j, terminal = ds.arrays()
    if episodes is not None:
        keep = np.isin(ds.frame["episode"].to_numpy(), np.asarray(episodes, dtype=np.int64))
        y, u, y_next, j, terminal = y[keep], u[keep], y_next[keep], j[keep], terminal[keep]
    model = _model(params, ds.action_bounds)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.fit(y, u, y_next, j, terminal=terminal)
    model.save(out_dir / POLICY)
    support = model.weights(y).sum(axis=0)
    info = {
        "n_samples": int(y.shape[0]),
        "n_models": int(model.centres_.shape[0]),
        "n_iter": int(model.n_iter_),
        "converged": bool(model.converged_),
        "cycle": model.cycle_,
        "support_min": float(support.min()),
        "support_median": float(np.median(support)),
        "gamma_sample": params["gamma_sample"],
        "warnings": sorted({f"{w.category.__name__}: {w.message}" for w in caught}),
        "history": [{"iteration": h["iteration"], "relative_change": float(h["relative_change"]),
                     "td_rms": float(h["td_rms"]), "n_rank_deficient": int(h["n_rank_deficient"])}
                    for h in model.history_],
    }
    (out_dir / FIT_INFO).write_text(json.dumps(info, sort_keys=True, indent=1, default=_json_default))
    return [POLICY, FIT_INFO]


def _json_default(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON-serialisable: {value!r}")


def _run_metrics(env, policy, params: dict) -> tuple[Any, dict[str, np.ndarray]]:
    import sims

    n_steps = int(round(params["duration"] / env.dt))
    ro = sims.rollout(env, policy, env.test_starts(), n_steps, control_every=params["control_every"])
    return ro, sims.metrics(env, ro)


def evaluate(policy: Path, system: dict, params: dict, out_dir: Path) -> list[str]:
    """The learnt policy from the system's test starts: writes starts.parquet (one row per
    start: its metrics), the rollout arrays (.npy) and, with per_iteration, iterations.parquet
    (the mean metrics of model.policy_at(i) for i = 0 .. n_iter)."""
    from lwlspi import LWLSPI

    env = _make_system(system)
    model = LWLSPI.load(policy)
    ro, m = _run_metrics(env, model.policy, params)
    pl.DataFrame({"start": np.arange(len(next(iter(m.values()))), dtype=np.int64),
                  **{k: np.asarray(v) for k, v in m.items()}}).write_parquet(out_dir / STARTS)
    names = [STARTS]
    if params["save_rollouts"]:
        for name in ROLLOUT_FILES:
            np.save(out_dir / name, getattr(ro, name.removesuffix(".npy")), allow_pickle=False)
        names += list(ROLLOUT_FILES)
    if params["per_iteration"]:
        rows = []
        for i in range(model.n_iter_ + 1):
            _, mi = _run_metrics(env, model.policy_at(i), params)
            rows.append({"iteration": i, **_trial_values(mi)})
        pl.DataFrame(rows).write_parquet(out_dir / ITERATIONS)
        names.append(ITERATIONS)
    return names


def _trial_values(m: dict[str, np.ndarray]) -> dict[str, float]:
    """A trial's headline values from the per-start metrics: means over the test starts."""
    out = {}
    for k, v in m.items():
        v = np.asarray(v, dtype=float)
        if k == "open_time":  # mean over the starts that opened the door
            out[k] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
        else:
            out[k] = float(v.mean())
    return out


def diagnose(policy: Path, policy_train: Path | None, dataset: Path, heldout: list[int],
             out_dir: Path) -> list[str]:
    """Offline diagnostics of a fit on recorded data: writes diagnostics.json.

    TD error delta_n = j_n + gamma Q(y_n+1, pi(y_n+1)) [not terminal] - Q(y_n, u_n) of the
    policy fitted on the training episodes, on the held-out and the training episodes (RMS);
    the share of the final policy's commands (at every recorded y) on the action bounds.
    """
    from lwlspi import LWLSPI
    from pipeline.data.dataset import read_dataset

    ds = read_dataset(dataset)
    y, u, y_next, j, terminal = ds.arrays()
    episode = ds.frame["episode"].to_numpy()
    out: dict[str, Any] = {"heldout_episodes": [int(e) for e in heldout],
                           "n_episodes": int(np.unique(episode).size)}
    if policy_train is not None and heldout:
        m = LWLSPI.load(policy_train)
        live = ~terminal
        q_next = np.where(live, m.q_value(y_next, m.policy(y_next)), 0.0)
        delta = j + m.gamma * q_next - m.q_value(y, u)
        test = np.isin(episode, np.asarray(heldout, dtype=np.int64))
        out["td_rmse_heldout"] = float(np.sqrt(np.mean(delta[test] ** 2)))
        out["td_rmse_train"] = float(np.sqrt(np.mean(delta[~test] ** 2)))
        out["cost_rms"] = float(np.sqrt(np.mean(j**2)))
    else:
        out["td_rmse_heldout"] = out["td_rmse_train"] = None
    final = LWLSPI.load(policy)
    pi = final.policy(y)
    lo, hi = final.u_min_, final.u_max_
    tol = 1e-9 * np.maximum(1.0, np.abs(hi - lo))
    on = (np.abs(pi - lo) <= tol) | (np.abs(pi - hi) <= tol)
    out["on_bounds_fraction"] = float(on.any(axis=1).mean())
    out["on_bounds_fraction_per_dim"] = on.mean(axis=0).tolist()
    (out_dir / DIAGNOSTICS).write_text(json.dumps(out, sort_keys=True, indent=1))
    return [DIAGNOSTICS]


# =============================================================================================
# Plumbing: trials through the cache
# =============================================================================================


@dataclass
class TaskResult:
    """What one task of a run produced."""

    label: str
    task: str
    summary: dict
    trials: pl.DataFrame                      # one row per trial
    per_iteration: pl.DataFrame | None = None  # one row per (trial, iteration)
    keys: list[dict] = field(default_factory=list)  # the cache keys of each trial's stages
    files: dict = field(default_factory=dict)       # notable files (datasets, policy)
    computed: int = 0
    cached: int = 0
    by_stage: dict = field(default_factory=dict)  # stage -> {"computed": n, "cached": n}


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


class _Runner:
    """Calls stages through the cache and counts hits."""

    def __init__(self, cache: Cache):
        self.cache = cache
        self.computed = 0
        self.cached = 0
        self.by_stage: dict[str, dict[str, int]] = {}  # stage -> {"computed": n, "cached": n}

    def key(self, stage: str, doc: dict) -> str:
        return digest({"stage": stage, "code": code_version(CODE_VERSION[stage], SOURCES[stage]), **doc})

    def __call__(self, stage: str, doc: dict, compute) -> tuple[str, Path]:
        key = self.key(stage, doc)
        entry = self.cache.get_or_compute(stage, key, compute, meta=doc)
        if entry.computed:
            self.computed += 1
        else:
            self.cached += 1
        counts = self.by_stage.setdefault(stage, {"computed": 0, "cached": 0})
        counts["computed" if entry.computed else "cached"] += 1
        return key, entry.path


def _export(paths: Paths, task: str, key: str, source: Path) -> Path | None:
    """Hard-link a generated dataset into paths.datasets (a copy across file systems)."""
    target = paths.dataset_export(task, key)
    if target.exists() and (os.path.samefile(target, source) or file_sha256(target) == file_sha256(source)):
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        os.link(source, tmp)
    except OSError:
        shutil.copyfile(source, tmp)
    os.replace(tmp, target)
    return target


def _progress(iterable, desc: str, total: int):
    from tqdm.auto import tqdm

    return tqdm(iterable, desc=desc, total=total, leave=False, disable=None, unit="trial")


def _simulated_task(label: str, cfg: DictConfig, run: _Runner, paths: Paths) -> TaskResult:
    system, data = system_params(cfg), data_params(cfg)
    level, ev = noise_params(cfg), eval_params(cfg)
    dt = float(_make_system(system).dt)
    model = model_params(cfg, dt)
    seed, trials = int(cfg.seed), int(cfg.trials)
    rows, iters, keys, exported = [], [], [], []
    for i in _progress(range(trials), label, trials):
        ss_gen, ss_noise = seed_for(seed, i, "generate"), seed_for(seed, i, "noise")
        k_gen, p_gen = run("generate", {"system": system, "data": data, "seed": _seed_doc(ss_gen)},
                           lambda d, s=ss_gen: generate(system, data, s, d))
        if cfg.data.export:
            exported.append(str(_export(paths, cfg.task.name, k_gen, p_gen / DATASET)))
        k_noise, p_noise = run("noise", {"input": k_gen, "noise": level, "seed": _seed_doc(ss_noise)},
                               lambda d, p=p_gen, s=ss_noise: noise(p / DATASET, level, s, d))
        k_fit, p_fit = run("fit", {"input": k_noise, "model": model},
                           lambda d, p=p_noise: fit(p / DATASET, model, d))
        k_ev, p_ev = run("evaluate", {"input": k_fit, "system": system, "eval": ev},
                         lambda d, p=p_fit: evaluate(p / POLICY, system, ev, d))
        info = json.loads((p_fit / FIT_INFO).read_text())
        starts = pl.read_parquet(p_ev / STARTS)
        values = _trial_values({c: starts[c].to_numpy() for c in starts.columns if c != "start"})
        rows.append({"label": label, "task": str(cfg.task.name), "trial": i, **values,
                     "n_models": info["n_models"], "n_iter": info["n_iter"],
                     "converged": info["converged"], "support_min": info["support_min"],
                     "support_median": info["support_median"], "n_samples": info["n_samples"],
                     "policy": str(p_fit / POLICY), "evaluation": str(p_ev)})
        if ev["per_iteration"]:
            iters.append(pl.read_parquet(p_ev / ITERATIONS).with_columns(
                pl.lit(label).alias("label"), pl.lit(i).cast(pl.Int64).alias("trial")))
        keys.append({"trial": i, "generate": k_gen, "noise": k_noise, "fit": k_fit, "evaluate": k_ev})
    frame = pl.DataFrame(rows)
    summary = summarise(label, str(cfg.task.name), frame)
    summary["n_samples"] = int(frame["n_samples"][0]) if len(frame) else 0
    summary["gamma_sample"] = model["gamma_sample"]
    per_it = pl.concat(iters) if iters else None
    return TaskResult(label, str(cfg.task.name), summary, frame, per_it, keys,
                      {"datasets": sorted(set(exported))})


def _dataset_task(label: str, cfg: DictConfig, run: _Runner, paths: Paths) -> TaskResult:
    from pipeline.data.dataset import read_dataset

    path = Path(str(cfg.data.path)).expanduser().resolve()
    mcap_args = _plain(cfg.data.mcap) or {}
    bounds = None
    if cfg.model.u_min is not None and cfg.model.u_max is not None:
        bounds = (np.atleast_1d(_floats(cfg.model.u_min)).tolist(), np.atleast_1d(_floats(cfg.model.u_max)).tolist())
    k_load, p_load = run("load", {"file_sha256": file_sha256(path), "suffix": path.suffix.lower(),
                                  "mcap": mcap_args if path.suffix.lower() == ".mcap" else {},
                                  "bounds": bounds},
                         lambda d: load(path, mcap_args, bounds, d))
    seed = int(cfg.seed)
    level = noise_params(cfg)
    ss_noise = seed_for(seed, 0, "noise")
    k_noise, p_noise = run("noise", {"input": k_load, "noise": level, "seed": _seed_doc(ss_noise)},
                           lambda d: noise(p_load / DATASET, level, ss_noise, d))
    ds = read_dataset(p_noise / DATASET)
    dt = float(ds.metadata["sample_period"])
    model = model_params(cfg, dt)
    episodes = np.unique(ds.frame["episode"].to_numpy())
    n_out = int(round(float(cfg.eval.holdout_fraction) * episodes.size))
    if float(cfg.eval.holdout_fraction) > 0 and episodes.size >= 2:
        n_out = min(max(n_out, 1), episodes.size - 1)
    else:
        n_out = 0
    rng = np.random.default_rng(seed_for(seed, 0, "split"))
    heldout = sorted(int(e) for e in rng.permutation(episodes)[:n_out])
    train = sorted(int(e) for e in episodes if int(e) not in set(heldout))
    k_fit, p_fit = run("fit", {"input": k_noise, "model": model, "episodes": None},
                       lambda d: fit(p_noise / DATASET, model, d))
    k_train = p_train = None
    if heldout:
        k_train, p_train = run("fit", {"input": k_noise, "model": model, "episodes": train},
                               lambda d: fit(p_noise / DATASET, model, d, episodes=train))
    k_diag, p_diag = run("diagnose", {"final": k_fit, "train": k_train, "input": k_noise,
                                      "heldout": heldout},
                         lambda d: diagnose(p_fit / POLICY, None if p_train is None else p_train / POLICY,
                                            p_noise / DATASET, heldout, d))
    info = json.loads((p_fit / FIT_INFO).read_text())
    diag = json.loads((p_diag / DIAGNOSTICS).read_text())
    row = {"label": label, "task": "from_dataset", "trial": 0, "n_models": info["n_models"],
           "n_iter": info["n_iter"], "converged": info["converged"],
           "support_min": info["support_min"], "support_median": info["support_median"],
           "n_samples": info["n_samples"], "td_rmse_heldout": diag["td_rmse_heldout"],
           "td_rmse_train": diag["td_rmse_train"], "on_bounds_fraction": diag["on_bounds_fraction"],
           "policy": str(p_fit / POLICY)}
    frame = pl.DataFrame([row])
    summary = {"label": label, "task": "from_dataset", "trials": 1, "cost_mean": None,
               "cost_sd": None, "converged": int(info["converged"]), "n_iter": info["n_iter"],
               "n_samples": info["n_samples"], "n_episodes": diag["n_episodes"],
               "n_models": info["n_models"], "support_min": info["support_min"],
               "support_median": info["support_median"],
               "td_rmse_heldout": diag["td_rmse_heldout"], "td_rmse_train": diag["td_rmse_train"],
               "heldout_episodes": diag["heldout_episodes"],
               "on_bounds_fraction": diag["on_bounds_fraction"],
               "on_bounds_fraction_per_dim": diag["on_bounds_fraction_per_dim"],
               "gamma_sample": model["gamma_sample"], "data_path": str(path),
               "policy_path": str(p_fit / POLICY), "warnings": info["warnings"]}
    keys = [{"trial": 0, "load": k_load, "noise": k_noise, "fit": k_fit, "fit_train": k_train,
             "diagnose": k_diag}]
    return TaskResult(label, "from_dataset", summary, frame, None, keys,
                      {"policy": str(p_fit / POLICY)})


# =============================================================================================
# Report
# =============================================================================================


def _mean_sd(values) -> tuple[float | None, float | None]:
    """Mean and sample s.d. (ddof=1; 0 for one value) over the finite values; None if none."""
    v = np.asarray([x for x in values if x is not None], dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None, None
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def summarise(label: str, task: str, trials: pl.DataFrame) -> dict:
    """One summary.json entry from a task's per-trial frame (mean ± s.d. across trials)."""
    out: dict[str, Any] = {"label": label, "task": task, "trials": len(trials)}
    out["cost_mean"], out["cost_sd"] = _mean_sd(trials["cost"].to_list())
    out["converged"] = int(trials["converged"].sum())
    if "t_up" in trials.columns:
        out["t_up_mean"], out["t_up_sd"] = _mean_sd(trials["t_up"].to_list())
    if "success" in trials.columns:
        success = trials["success"].to_numpy() >= 0.5
        out["success_rate"] = float(success.mean())
        opened = trials.filter(pl.Series(success))["open_time"].to_list()  # of successful trials
        out["open_time_mean"], out["open_time_sd"] = _mean_sd(opened)
    out["n_models_mean"], out["n_models_sd"] = _mean_sd(trials["n_models"].to_list())
    if label in PAPER or task in PAPER:
        out["paper"] = {k: list(v) if isinstance(v, tuple) else v
                        for k, v in PAPER.get(label, PAPER.get(task)).items()}
    return out


def _pm(mean, sd, unit="") -> str:
    return "n/a" if mean is None else f"{mean:.2f} ± {sd:.2f}{unit}"


def format_summary(s: dict) -> list[str]:
    """The printed lines of one summary entry."""
    if s["task"] == "from_dataset":
        td = s["td_rmse_heldout"]
        return [
            f"{s['label']}: offline fit on {s['n_samples']} samples ({s['n_episodes']} episodes) of {s['data_path']}",
            f"  models K = {s['n_models']}, data support per model min {s['support_min']:.3g} / median {s['support_median']:.3g}",
            f"  held-out TD error (RMS, episodes {s['heldout_episodes']}): "
            + ("n/a (one episode only)" if td is None else f"{td:.4g} (training episodes {s['td_rmse_train']:.4g})"),
            f"  policy on the action bounds at {100 * s['on_bounds_fraction']:.1f} % of the recorded y",
            f"  converged: {'yes' if s['converged'] else 'no'} after {s['n_iter']} iterations",
            f"  policy: {s['policy_path']}",
        ]
    paper = s.get("paper", {})
    head = f"{s['label']}: {s['trials']} trials, {s.get('n_samples', '?')} samples each, {s['converged']}/{s['trials']} fits converged, K = {_pm(s['n_models_mean'], s['n_models_sd'])}"
    cost = f"  cost  {_pm(s['cost_mean'], s['cost_sd']):>16}"
    if "cost" in paper:
        cost += f"   (paper {_pm(*paper['cost'])})"
    lines = [head, cost]
    if "t_up_mean" in s:
        t = f"  t_up  {_pm(s['t_up_mean'], s['t_up_sd'], ' s'):>16}"
        if "t_up" in paper:
            t += f"   (paper {_pm(*paper['t_up'], ' s')})"
        lines.append(t)
    if "success_rate" in s:
        succ = f"  success {100 * s['success_rate']:5.0f} %"
        if "success" in paper:
            succ += f"          (paper {paper['success']} %)"
        lines.append(succ)
        t = f"  open time {_pm(s['open_time_mean'], s['open_time_sd'], ' s'):>12}"
        if "open_time" in paper:
            t += f"   (paper {_pm(*paper['open_time'], ' s')})"
        lines.append(t)
    return lines


# =============================================================================================
# The whole experiment
# =============================================================================================


def run_experiment(cfg: DictConfig, run_dir: str | os.PathLike | None = None,
                   overrides: list[str] | None = None, record: bool = True) -> Results:
    """Run every task of `cfg` (validated first): all stages of all trials, through the cache.

    cfg : a composed config (``pipeline.config.compose([...])`` or Hydra's)
    run_dir : the run folder for the run records (config, metrics, provenance, summary);
        None writes no records.
    overrides : the command-line overrides, for the run table.
    record : also append to the run table and write reports/ (only with a run_dir).

    Returns `Results` (per-task summaries, per-trial frames, per-iteration frames).
    """
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    pairs = _config.check(cfg)  # every task valid before any work
    paths = Paths.from_config(pairs[0][1].paths)
    run = _Runner(Cache(paths.cache))
    results = []
    for label, one in pairs:
        before = (run.computed, run.cached)
        run.by_stage = {}
        if one.task.source == "dataset":
            res = _dataset_task(label, one, run, paths)
        else:
            res = _simulated_task(label, one, run, paths)
        res.computed, res.cached = run.computed - before[0], run.cached - before[1]
        res.by_stage = run.by_stage
        log.info(f"{label}: {res.computed} stage(s) computed, {res.cached} from the cache")
        results.append(res)
    out = Results(results)
    if run_dir is not None:
        from pipeline import records

        out.run_dir = Path(run_dir)
        out.summary_path = records.write_run(cfg, pairs, out, paths, overrides or [], record=record,
                                             started=started)
    return out
