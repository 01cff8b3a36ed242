"""The stages of one trial, each a plain function registered in the stage graph.

    task + data + seed -> generate -> dataset.parquet -> noise -> dataset.parquet
                                     model config -> fit -> policy.npz + fit.json
                                     eval config  -> evaluate -> starts.parquet (+ rollouts)
    a task's trials -> trials -> trials.parquet (+ per_iteration.parquet)
    a user's file   -> load -> dataset.parquet -> noise -> fit (all / training episodes) -> diagnose
    a user's shards -> load_shards -> shard-*.parquet -> noise_shards -> fit_shards -> diagnose_shards
                       (the same, streamed shard by shard and chunk by chunk: pipeline.data.shards)

A stage reads only its inputs (`pipeline.cache.Entry`, opened with ``entry.file(name)``) and
its params, and writes only the files it names into the folder it is given. Its key, and how
it is scheduled, are `pipeline.graph`'s; which stages a run needs is `pipeline.experiment`'s.
"""

from __future__ import annotations

import json
import math
import shutil
import warnings
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from lwlspi.weights import BLOCK_ELEMENTS
from pipeline.graph import batched, stage
from pipeline.params import make_model, seed_doc, seed_from_doc

# File names of the stages' outputs.
DATASET = "dataset.parquet"
POLICY = "policy.npz"
FIT_INFO = "fit.json"
STARTS = "starts.parquet"
ITERATIONS = "iterations.parquet"
DIAGNOSTICS = "diagnostics.json"
TRIALS = "trials.parquet"
PER_ITERATION = "per_iteration.parquet"
ROLLOUT_FILES = ("state.npy", "action.npy", "cost.npy", "observation.npy")


def make_system(system: dict):
    """The sims system of `system_params`."""
    import sims

    return sims.make_system(system["system"], **dict(system["params"]))


def write_json(path: Path, doc: Any) -> None:
    """A stage's JSON output (inside its temporary entry folder, so no atomic rename here)."""
    path.write_text(json.dumps(doc, sort_keys=True, indent=1, default=_json_default))


def _json_default(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON-serialisable: {value!r}")


# =============================================================================================
# Data
# =============================================================================================


@stage("generate", version=1, sources=("sims", "pipeline.data.dataset"))
def generate(params: dict, inputs: dict, out: Path) -> list[str]:
    """Motor babbling on the simulator: writes dataset.parquet (pipeline.data.dataset format).

    params : {"system": system_params, "data": data_params, "seed": seed_doc}
    """
    import sims
    from pipeline.data.dataset import write_dataset

    system, data, seed = params["system"], params["data"], seed_from_doc(params["seed"])
    env = make_system(system)
    rng = np.random.default_rng(seed)
    n_steps, n_samples = data["n_steps"], data["n_samples"]
    n_episodes = data["n_episodes"] if n_samples is None else math.ceil(n_samples / n_steps)
    tr = sims.babble(env, rng, n_episodes, n_steps, hold=data["hold"])
    if n_samples is not None and n_samples < len(tr):  # cut the last trajectory
        tr = type(tr)(**{f.name: getattr(tr, f.name)[:n_samples] for f in fields(tr)})
        truncated = tr.truncated.copy()
        truncated[-1] = not tr.terminated[-1]
        tr = tr.replace(truncated=truncated)
    metadata = {
        "system": {"name": system["system"], "params": system["params"]},
        "sample_period": env.dt,
        "action_bounds": {"low": env.u_min.tolist(), "high": env.u_max.tolist()},
        "seed": seed_doc(seed),
        "exploration": {"kind": "babble", "hold": data["hold"], "n_episodes": n_episodes,
                        "n_steps": n_steps, "n_samples": len(tr)},
    }
    write_dataset(out / DATASET, tr, metadata)
    return [DATASET]


@stage("load", version=3, sources=("pipeline.data.dataset", "pipeline.data.mcap_io"))
def load(params: dict, inputs: dict, out: Path) -> list[str]:
    """A user's file as a dataset: a .parquet is validated and copied (a plain Parquet file is
    written with the metadata its DatasetWarning named, once, in the config check); an .mcap is
    imported.

    params : {"file_sha256", "suffix", "mcap": import_mcap's keyword arguments, "bounds"}
        and, outside the key, "path" (the file whose sha256 is in the key).
    """
    from pipeline.data.dataset import DatasetWarning, read_dataset, write_dataset

    path, mcap_args, bounds = Path(params["path"]), params["mcap"], params["bounds"]
    if params["suffix"] == ".parquet":
        with warnings.catch_warnings():  # what a plain file's defaults are was said before any stage ran
            warnings.simplefilter("ignore", DatasetWarning)
            ds = read_dataset(path)  # validates (raises DatasetError naming the problem)
        if "plain_parquet" in ds.metadata.get("source", {}):
            write_dataset(out / DATASET, ds.transitions(), ds.metadata)
        else:
            shutil.copyfile(path, out / DATASET)
        return [DATASET]
    from pipeline.data.mcap_io import import_mcap, import_metadata, read_mcap_metadata

    tr = import_mcap(path, **mcap_args)
    # the file's sample period, system, units and bounds (if it has them and they fit the
    # import); the grid's sample_period and the user's bounds win
    metadata = import_metadata(read_mcap_metadata(path) or {}, tr,
                               sample_period=mcap_args.get("sample_period"), bounds=bounds)
    metadata["source"] = {"mcap": path.name, "import": mcap_args}
    write_dataset(out / DATASET, tr, metadata)
    return [DATASET]


@stage("noise", version=1, sources=("pipeline.data.noise", "pipeline.data.dataset"))
def noise(params: dict, inputs: dict, out: Path) -> list[str]:
    """Sensor noise on y and j (pipeline.data.noise): writes dataset.parquet.

    params : {"noise": noise_params (with "on" only when not both y and j), "seed": seed_doc};
    inputs : {"data"}
    """
    from pipeline.data.dataset import read_dataset, write_dataset
    from pipeline.data.noise import NOISE_ON, add_noise

    level, seed = params["noise"]["level"], seed_from_doc(params["seed"])
    on = params["noise"].get("on", NOISE_ON)  # absent = both y and j
    ds = read_dataset(inputs["data"].file(DATASET))
    tr = add_noise(ds.transitions(), level, np.random.default_rng(seed), on)
    extra = {"on": list(on)} if "on" in params["noise"] else {}
    metadata = dict(ds.metadata, noise={"level": level, "seed": seed_doc(seed), **extra})
    write_dataset(out / DATASET, tr, metadata)
    return [DATASET]


# =============================================================================================
# Learning
# =============================================================================================


@stage("fit", version=2, sources=("lwlspi", "pipeline.data.dataset", "pipeline.params"))
def fit(params: dict, inputs: dict, out: Path) -> list[str]:
    """LWLSPI on the dataset (or on some of its episodes): writes policy.npz and fit.json.

    params : {"model": model_params, "episodes": null or a list of episode numbers}, and
        outside the key {"execution": execution_params} (n_jobs)
    inputs : {"data"}

    fit.json: n_models, n_iter, converged, cycle, the data support of the models (sum over
    the data of each model's normalised weight: min and median), warnings, the history
    (relative change, TD error, rank-deficient models per iteration).
    """
    from pipeline.data.dataset import read_dataset

    ds = read_dataset(inputs["data"].file(DATASET))
    y, u, y_next, j, terminal = ds.arrays()
    if params["episodes"] is not None:
        keep = np.isin(ds.frame["episode"].to_numpy(), np.asarray(params["episodes"], dtype=np.int64))
        y, u, y_next, j, terminal = y[keep], u[keep], y_next[keep], j[keep], terminal[keep]
    model = make_model(params["model"], ds.action_bounds, params.get("execution"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.fit(y, u, y_next, j, terminal=terminal)
    model.save(out / POLICY)
    write_json(out / FIT_INFO, fit_info(model, y.shape[0], data_support(model, y), params, caught))
    return [POLICY, FIT_INFO]


def data_support(model, y, elements: int = BLOCK_ELEMENTS) -> np.ndarray:
    """sum_n hat w_k(y_n) for every model (K,), in blocks of about `elements` weights: memory
    bounded in N (the whole (N, K) array was 3 GB at 3e5 rows and 1319 models, past any
    max_memory), and by default blocks that stay in cache, as the fit's own weights are made
    (``lwlspi.weights.in_blocks``; blocks of 2^20 took 1.6 times as long). The rows are added
    in order, as ``model.weights(y).sum(axis=0)`` adds them (numpy sums the rows of a C-ordered
    array one after another), so the bytes are the same."""
    step = max(1, elements // model.centres_.shape[0])
    support = model.weights(y[:step]).sum(axis=0)
    for a in range(step, y.shape[0], step):
        support = np.add.reduce(np.concatenate([support[None], model.weights(y[a : a + step])]), axis=0)
    return support


def fit_info(model, n_samples: int, support: np.ndarray, params: dict, caught) -> dict:
    """fit.json of a fit: its size, convergence, the data support of the models (sum over the
    data of each model's normalised weight: min and median), warnings and history."""
    return {
        "n_samples": int(n_samples),
        "n_models": int(model.centres_.shape[0]),
        "n_iter": int(model.n_iter_),
        "converged": bool(model.converged_),
        "cycle": model.cycle_,
        "support_min": float(np.min(support)),
        "support_median": float(np.median(support)),
        "gamma_sample": params["model"]["gamma_sample"],
        "warnings": sorted({f"{w.category.__name__}: {w.message}" for w in caught}),
        "history": [{"iteration": h["iteration"], "relative_change": float(h["relative_change"]),
                     "td_rms": float(h["td_rms"]), "n_rank_deficient": int(h["n_rank_deficient"])}
                    for h in model.history_],
    }


# =============================================================================================
# Evaluation
# =============================================================================================


def run_metrics(env, policy, params: dict) -> tuple[Any, dict[str, np.ndarray]]:
    """Roll `policy` out from the system's test starts: (rollout, per-start metrics)."""
    import sims

    ro = sims.rollout(env, policy, env.test_starts(), _n_steps(env, params), control_every=params["control_every"])
    return ro, sims.metrics(env, ro)


def _n_steps(env, params: dict) -> int:
    return int(round(params["duration"] / env.dt))


def rollouts_side_by_side(env, policies, m: int, params: dict) -> list:
    """The rollouts of m policies from the system's test starts, in one loop: policies maps y of
    shape (m, n, R) to u of shape (m, n, Q) (block k: policy k at its own copy of the starts), and
    block k of the rows is policy k's rollout, the bytes of ``run_metrics``'s (a rollout works
    row by row)."""
    import sims
    from sims.transitions import Rollout

    starts = env.test_starts()
    n = starts.shape[0]
    ro = sims.rollout(env, lambda y: policies(y.reshape(m, n, -1)).reshape(m * n, -1), np.tile(starts, (m, 1)),
                      _n_steps(env, params), control_every=params["control_every"])
    return [Rollout(*(getattr(ro, f)[k * n:(k + 1) * n] for f in ("state", "observation", "action", "cost")), ro.dt)
            for k in range(m)]


def trial_values(m: dict[str, np.ndarray]) -> dict[str, float]:
    """A trial's headline values from the per-start metrics: means over the test starts."""
    out = {}
    for k, v in m.items():
        v = np.asarray(v, dtype=float)
        if k == "open_time":  # mean over the starts that opened the door
            out[k] = float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
        else:
            out[k] = float(v.mean())
    return out


@stage("evaluate", version=1, sources=("sims", "lwlspi"))
def evaluate(params: dict, inputs: dict, out: Path) -> list[str]:
    """The learnt policy from the system's test starts: writes starts.parquet (one row per
    start: its metrics), the rollout arrays (.npy) and, with per_iteration, iterations.parquet
    (the mean metrics of model.policy_at(i) for i = 0 .. n_iter).

    params : {"system": system_params, "eval": eval_params}; inputs : {"policy": a fit}
    """
    from lwlspi import LWLSPI

    ev = params["eval"]
    env = make_system(params["system"])
    model = LWLSPI.load(inputs["policy"].file(POLICY))
    ro, m = run_metrics(env, model.policy, ev)
    return _write_evaluation(out, env, model, ev, ro, m)


def _write_evaluation(out: Path, env, model, ev: dict, ro, m: dict[str, np.ndarray]) -> list[str]:
    """What evaluate writes, from its rollout `ro` of model.policy and their metrics `m`."""
    pl.DataFrame({"start": np.arange(len(next(iter(m.values()))), dtype=np.int64),
                  **{k: np.asarray(v) for k, v in m.items()}}).write_parquet(out / STARTS)
    names = [STARTS]
    if ev["save_rollouts"]:
        for name in ROLLOUT_FILES:
            np.save(out / name, getattr(ro, name.removesuffix(".npy")), allow_pickle=False)
        names += list(ROLLOUT_FILES)
    if ev["per_iteration"]:
        rows = [{"iteration": i, **trial_values(mi)} for i, mi in enumerate(per_iteration_metrics(env, model, ev))]
        pl.DataFrame(rows).write_parquet(out / ITERATIONS)
        names.append(ITERATIONS)
    return names


def _evaluation_batch_key(params: dict) -> str | None:
    """Evaluations of one system and one eval config roll out side by side (per_iteration ones
    alone: they roll out every iterate of their model side by side already)."""
    if params["eval"]["per_iteration"]:
        return None
    return json.dumps({"system": params["system"], "eval": params["eval"]}, sort_keys=True, default=str)


@batched("evaluate", key=_evaluation_batch_key)
def evaluate_batch(params_list: list[dict], inputs_list: list[dict]) -> list:
    """Several evaluations of one system and eval config: one rollout of all their policies side
    by side (lwlspi.model.policies_side_by_side), sliced into what ``evaluate`` writes for each,
    the same bytes (the rollout and the policies work row by row)."""
    import sims
    from lwlspi import LWLSPI
    from lwlspi.model import policies_side_by_side

    ev = params_list[0]["eval"]
    env = make_system(params_list[0]["system"])
    models = [LWLSPI.load(inputs["policy"].file(POLICY)) for inputs in inputs_list]
    parts = rollouts_side_by_side(env, policies_side_by_side(models), len(models), ev)

    def writer(model, ro):
        return lambda out: _write_evaluation(out, env, model, ev, ro, sims.metrics(env, ro))

    return [writer(model, ro) for model, ro in zip(models, parts, strict=True)]


def per_iteration_metrics(env, model, params: dict) -> list[dict[str, np.ndarray]]:
    """The per-start metrics of model.policy_at(i) for i = 0 .. n_iter, from one rollout of all
    the policies side by side (model.policies_at: the same bytes as one rollout each, in the
    numpy calls of one)."""
    import sims

    its = list(range(model.n_iter_ + 1))
    return [sims.metrics(env, ro) for ro in rollouts_side_by_side(env, model.policies_at(its), len(its), params)]


@stage("trials", version=1, sources=("pipeline.stages",), local=True)
def trials(params: dict, inputs: dict, out: Path) -> list[str]:
    """One task's trials in one table: trials.parquet (one row per trial: the mean metrics over
    the test starts and the fit's summary) and, if evaluated per iteration, per_iteration.parquet.

    params : {"label", "task", "trials": n}; inputs : {"fit/<i>", "evaluate/<i>"} per trial i
    """
    rows, iters = [], []
    for i in range(int(params["trials"])):
        fit_e, ev_e = inputs[f"fit/{i}"], inputs[f"evaluate/{i}"]
        info = json.loads(fit_e.file(FIT_INFO).read_text())
        starts = pl.read_parquet(ev_e.file(STARTS))
        values = trial_values({c: starts[c].to_numpy() for c in starts.columns if c != "start"})
        rows.append({"label": params["label"], "task": params["task"], "trial": i, **values,
                     "n_models": info["n_models"], "n_iter": info["n_iter"],
                     "converged": info["converged"], "support_min": info["support_min"],
                     "support_median": info["support_median"], "n_samples": info["n_samples"]})
        if ev_e.has(ITERATIONS):
            iters.append(pl.read_parquet(ev_e.file(ITERATIONS)).with_columns(
                pl.lit(params["label"]).alias("label"), pl.lit(i).cast(pl.Int64).alias("trial")))
    pl.DataFrame(rows).write_parquet(out / TRIALS)
    if iters:
        pl.concat(iters).write_parquet(out / PER_ITERATION)
        return [TRIALS, PER_ITERATION]
    return [TRIALS]


@stage("diagnose", version=1, sources=("lwlspi", "pipeline.data.dataset"))
def diagnose(params: dict, inputs: dict, out: Path) -> list[str]:
    """Offline diagnostics of a fit on recorded data: writes diagnostics.json.

    params : {"heldout": episode numbers}; inputs : {"final", "data"} and, with held-out
    episodes, {"train"} (the fit on the training episodes).

    TD error delta_n = j_n + gamma Q(y_n+1, pi(y_n+1)) [not terminal] - Q(y_n, u_n) of the
    policy fitted on the training episodes, on the held-out and the training episodes (RMS);
    the share of the final policy's commands (at every recorded y) on the action bounds.
    """
    from lwlspi import LWLSPI
    from pipeline.data.dataset import read_dataset

    heldout = params["heldout"]
    ds = read_dataset(inputs["data"].file(DATASET))
    y, u, y_next, j, terminal = ds.arrays()
    episode = ds.frame["episode"].to_numpy()
    doc: dict[str, Any] = {"heldout_episodes": [int(e) for e in heldout],
                           "n_episodes": int(np.unique(episode).size)}
    if "train" in inputs and heldout:
        m = LWLSPI.load(inputs["train"].file(POLICY))
        live = ~terminal
        q_next = np.where(live, m.q_value(y_next, m.policy(y_next)), 0.0)
        delta = j + m.gamma * q_next - m.q_value(y, u)
        test = np.isin(episode, np.asarray(heldout, dtype=np.int64))
        doc["td_rmse_heldout"] = float(np.sqrt(np.mean(delta[test] ** 2)))
        doc["td_rmse_train"] = float(np.sqrt(np.mean(delta[~test] ** 2)))
        doc["cost_rms"] = float(np.sqrt(np.mean(j**2)))
    else:
        doc["td_rmse_heldout"] = doc["td_rmse_train"] = None
    final = LWLSPI.load(inputs["final"].file(POLICY))
    pi = final.policy(y)
    lo, hi = final.u_min_, final.u_max_
    tol = 1e-9 * np.maximum(1.0, np.abs(hi - lo))
    on = (np.abs(pi - lo) <= tol) | (np.abs(pi - hi) <= tol)
    doc["on_bounds_fraction"] = float(on.any(axis=1).mean())
    doc["on_bounds_fraction_per_dim"] = on.mean(axis=0).tolist()
    (out / DIAGNOSTICS).write_text(json.dumps(doc, sort_keys=True, indent=1))
    return [DIAGNOSTICS]


# =============================================================================================
# A dataset in Parquet shards: the same four stages, streaming (pipeline.data.shards)
# =============================================================================================


@stage("load_shards", version=1, sources=("pipeline.data.dataset", "pipeline.data.shards"))
def load_shards(params: dict, inputs: dict, out: Path) -> list[str]:
    """A user's folder or glob of dataset shards: each validated (one at a time), then
    hard-linked (or copied) into the entry as shard-00000.parquet, ...

    params : {"suffix": "shards", "shards_sha256": one per shard, in order} and, outside the
        key, "paths" (the shards whose sha256 are in the key).
    """
    from pipeline.data import shards

    paths = [Path(p) for p in params["paths"]]
    shards.validate(paths)
    return shards.place(paths, out)


@stage("noise_shards", version=1, sources=("pipeline.data.noise", "pipeline.data.dataset",
                                           "pipeline.data.shards"))
def noise_shards(params: dict, inputs: dict, out: Path) -> list[str]:
    """Sensor noise on y and j of every shard, in two streaming passes (the variances over all
    shards, then the noise shard by shard): writes shard-00000.parquet, ... The law is the
    noise stage's; the draws differ from it (see pipeline.data.shards).

    params, inputs : as the noise stage's.
    """
    from pipeline.data import shards
    from pipeline.data.noise import NOISE_ON

    level, seed = params["noise"]["level"], seed_from_doc(params["seed"])
    on = params["noise"].get("on", NOISE_ON)
    extra = {"on": list(on)} if "on" in params["noise"] else {}
    doc = {"level": level, "seed": seed_doc(seed), **extra, "sharded": True}
    return shards.noisy_shards(shards.entry_shards(inputs["data"]), out, level,
                               np.random.default_rng(seed), on, doc)


def _shard_bounds(paths: list[Path]) -> tuple[np.ndarray, np.ndarray]:
    from pipeline.data import shards

    b = shards.inspect(paths[:1])["action_bounds"]
    return np.asarray(b["low"], dtype=np.float64), np.asarray(b["high"], dtype=np.float64)


@stage("fit_shards", version=1, sources=("lwlspi", "pipeline.data.dataset", "pipeline.data.shards",
                                         "pipeline.params"))
def fit_shards(params: dict, inputs: dict, out: Path) -> list[str]:
    """LWLSPI.fit_chunks over the shards (or over some of their episodes), chunk by chunk
    within model.max_memory: writes policy.npz and fit.json (as the fit stage's).

    params, inputs : as the fit stage's.
    """
    from pipeline.data import shards

    paths = shards.entry_shards(inputs["data"])
    source = shards.learner_chunks(paths, params["episodes"])
    model = make_model(params["model"], _shard_bounds(paths), params.get("execution"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.fit_chunks(source)
    model.save(out / POLICY)
    support, n = 0.0, 0
    for y, *_ in source():
        support = support + model.weights(y).sum(axis=0)
        n += y.shape[0]
    write_json(out / FIT_INFO, fit_info(model, n, support, params, caught))
    return [POLICY, FIT_INFO]


@stage("diagnose_shards", version=1, sources=("lwlspi", "pipeline.data.dataset", "pipeline.data.shards"))
def diagnose_shards(params: dict, inputs: dict, out: Path) -> list[str]:
    """The diagnose stage's diagnostics.json, accumulated batch by batch over the shards.

    params, inputs : as the diagnose stage's.
    """
    from lwlspi import LWLSPI
    from pipeline.data import shards
    from pipeline.data.dataset import column_numpy

    heldout = np.asarray(params["heldout"], dtype=np.int64)
    paths = shards.entry_shards(inputs["data"])
    m = LWLSPI.load(inputs["train"].file(POLICY)) if "train" in inputs and heldout.size else None
    final = LWLSPI.load(inputs["final"].file(POLICY))
    lo, hi = final.u_min_, final.u_max_
    tol = 1e-9 * np.maximum(1.0, np.abs(hi - lo))
    sq = {"test": 0.0, "train": 0.0, "j": 0.0}
    count = {"test": 0, "train": 0}
    on_any, on_dim, n = 0, np.zeros(lo.shape[0]), 0
    episodes: set[int] = set()
    for t in shards.batches(paths, shards.LEARNER + ("episode",)):
        y, u, y_next, j, terminal, episode = (column_numpy(t, c) for c in shards.LEARNER + ("episode",))
        episodes.update(np.unique(episode).tolist())
        n += y.shape[0]
        if m is not None:
            q_next = np.where(~terminal, m.q_value(y_next, m.policy(y_next)), 0.0)
            delta = j + m.gamma * q_next - m.q_value(y, u)
            test = np.isin(episode, heldout)
            sq["test"] += float(np.sum(delta[test] ** 2))
            sq["train"] += float(np.sum(delta[~test] ** 2))
            sq["j"] += float(np.sum(j**2))
            count["test"] += int(test.sum())
            count["train"] += int((~test).sum())
        pi = final.policy(y)
        on = (np.abs(pi - lo) <= tol) | (np.abs(pi - hi) <= tol)
        on_any += int(on.any(axis=1).sum())
        on_dim += on.sum(axis=0)
    doc: dict[str, Any] = {"heldout_episodes": [int(e) for e in heldout], "n_episodes": len(episodes)}
    if m is not None:
        rms = lambda s, c: float(np.sqrt(s / c)) if c else float("nan")  # noqa: E731
        doc["td_rmse_heldout"] = rms(sq["test"], count["test"])
        doc["td_rmse_train"] = rms(sq["train"], count["train"])
        doc["cost_rms"] = rms(sq["j"], n)
    else:
        doc["td_rmse_heldout"] = doc["td_rmse_train"] = None
    doc["on_bounds_fraction"] = on_any / n if n else float("nan")
    doc["on_bounds_fraction_per_dim"] = (on_dim / max(n, 1)).tolist()
    (out / DIAGNOSTICS).write_text(json.dumps(doc, sort_keys=True, indent=1))
    return [DIAGNOSTICS]
