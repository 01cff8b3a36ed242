"""The stages of ``make reproduce-peers``: the field's methods on exactly LWLSPI's batches.

    gym_data     random transitions of a Gymnasium task (what every method learns from there)
    gym_lwlspi   LWLSPI with the generic switches on a gym_data batch, scored by its return
    fqi_trial    FQI with extra trees (baselines.fqi) on one batch: a paper trial's `noise`
                 dataset or a gym_data batch
    peer_trial   one d3rlpy method (baselines.peers) on one batch, trained in .venv-peers
                 through ``python -m pipeline.report.peer_stages JOB OUT`` (a subprocess)

Every method is scored by `score` on the same task document: the paper's systems from their
test starts (pipeline.stages.run_metrics, the `evaluate` stage's code), Gymnasium tasks over
the same seeded test episodes (gym_adapter.run_policy). Each stage writes ``result.json``
(plain numbers, the same bytes whoever computes it) and ``timing.json`` (its fit seconds,
which the report copies to reports/timing.json and never renders).

A task document (params["task"]):
    {"kind": "sim", "system": system_params, "eval": eval_params}          or
    {"kind": "gym", "env": id, "test_episodes": n, "test_seed": s}
A method that raises writes {"failed": "<the error>"} instead of its scores: every task is
reported, failures included.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

import numpy as np

from pipeline.graph import stage
from pipeline.params import seed_from_doc

RESULT, TIMING, CURVE, DATASET = "result.json", "timing.json", "curve.json", "dataset.parquet"
ROOT = Path(__file__).resolve().parents[2]
PEERS_PYTHON = ROOT / ".venv-peers" / "bin" / "python"


def _dump(path: Path, doc) -> None:
    path.write_text(json.dumps(doc, sort_keys=True, indent=1, default=_default) + "\n")


def _default(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON-serialisable: {value!r}")


def _write(out: Path, result: dict, seconds: float | None) -> list[str]:
    _dump(out / RESULT, result)
    _dump(out / TIMING, {"fit_seconds": None if seconds is None else round(float(seconds), 3)})
    return [RESULT, TIMING]


def _failed(exc: BaseException) -> dict:
    return {"failed": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:300]}


# =============================================================================================
# Scoring: one function for every method
# =============================================================================================


def score(task: dict, policy) -> dict:
    """The task's metrics of `policy` (y (n, R) -> u (n, Q)).

    sim : the means over the test starts of the `evaluate` stage's metrics (cost, t_up for the
        pendulum; cost, success, open_time for a door)
    gym : return (mean over the test episodes), return_sd, length (mean steps)
    """
    if task["kind"] == "sim":
        from pipeline.stages import make_system, run_metrics, trial_values

        env = make_system(task["system"])
        _, m = run_metrics(env, policy, task["eval"])
        return trial_values(m)
    from pipeline.data.gym_adapter import run_policy

    r = run_policy(task["env"], policy, int(task["test_episodes"]), seed=int(task["test_seed"]))
    return {"return": float(np.mean(r["returns"])), "return_sd": float(np.std(r["returns"], ddof=1))
            if len(r["returns"]) > 1 else 0.0, "length": float(np.mean(r["lengths"]))}


def _bounds(ds) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = ds.action_bounds
    return np.asarray(lo, float).reshape(-1), np.asarray(hi, float).reshape(-1)


# =============================================================================================
# Data of the Gymnasium tasks
# =============================================================================================


@stage("gym_data", version=1, sources=("pipeline.data.gym_adapter", "pipeline.data.dataset"))
def gym_data(params: dict, inputs: dict, out: Path) -> list[str]:
    """Exactly n_transitions uniform random transitions of a Gymnasium task: whole episodes
    (babble_env, one at a time from one Generator) until the budget, the last one cut there.

    params : {"env", "n_transitions", "seed": seed_doc}
    """
    import gymnasium as gym

    from pipeline.data.dataset import write_dataset
    from pipeline.data.gym_adapter import babble_env, env_metadata
    from sims.transitions import Transitions

    env = gym.make(params["env"])
    rng = np.random.default_rng(seed_from_doc(params["seed"]))
    left, parts = int(params["n_transitions"]), []
    while left > 0:
        tr = babble_env(env, rng, 1, n_steps=left)
        parts.append(tr.replace(episode=np.full(len(tr), len(parts), dtype=np.int64)))
        left -= len(tr)
    names = [f.name for f in Transitions.__dataclass_fields__.values()]
    tr = Transitions(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in names})
    write_dataset(out / DATASET, tr, env_metadata(env, exploration={"kind": "uniform random", "hold": 1}))
    return [DATASET]


# =============================================================================================
# LWLSPI on a Gymnasium batch
# =============================================================================================


@stage("gym_lwlspi", version=1, sources=("lwlspi", "pipeline.data.gym_adapter", "pipeline.params"))
def gym_lwlspi(params: dict, inputs: dict, out: Path) -> list[str]:
    """LWLSPI (pipeline.params.make_model(params["model"])) on a gym_data batch.

    params : {"task": gym task document, "model": model_params, "max_models": K cap}
    inputs : {"data": gym_data}

    A batch that needs more than max_models local models (high-dimensional observations) is a
    failure of its own, recorded with its K: the fit's cost grows with K times the square of
    the quadratic features, and the report's compute cap does not allow it.
    """
    from pipeline.data.dataset import read_dataset
    from pipeline.params import make_model

    ds = read_dataset(inputs["data"].file(DATASET))
    y, u, y_next, j, terminal = ds.arrays()
    seconds = None
    try:
        m = make_model(params["model"], _bounds(ds))
        k = m._allocate(m._prepare(y, u, y_next, j, terminal, None)).shape[0]  # the fit's own allocation
        if k > int(params["max_models"]):
            raise ValueError(f"{k} local models > the cap of {params['max_models']} (compute): sigma2 in data "
                             f"variances is too narrow for {y.shape[1]} observation dimensions")
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m.fit(y, u, y_next, j, terminal=terminal)
        seconds = time.perf_counter() - t0
        result = {**score(params["task"], m.policy), "converged": bool(m.converged_),
                  "n_iter": int(m.n_iter_), "n_models": int(m.centres_.shape[0])}
    except Exception as exc:  # a failure is a row of the report
        result = _failed(exc)
    return _write(out, {**result, "n_samples": int(y.shape[0])}, seconds)


# =============================================================================================
# FQI
# =============================================================================================


@stage("fqi_trial", version=1, sources=("baselines.fqi", "baselines._checks", "sims", "pipeline.data.gym_adapter",
                                        "pipeline.stages"))
def fqi_trial(params: dict, inputs: dict, out: Path) -> list[str]:
    """FQI with extra trees on one batch, scored like LWLSPI.

    params : {"task": task document, "fqi": {gamma, n_iter, n_actions_per_dim: {"1": n, "2": n},
              n_estimators, min_samples_split, max_features, n_jobs}, "random_state": int}
    inputs : {"data": a dataset.parquet stage (noise or gym_data)}
    """
    from baselines.fqi import FQI
    from pipeline.data.dataset import read_dataset

    f = params["fqi"]
    ds = read_dataset(inputs["data"].file(DATASET))
    y, u, y_next, j, terminal = ds.arrays()
    lo, hi = _bounds(ds)
    n_act = int(f["n_actions_per_dim"][str(lo.size)])
    seconds = None
    try:
        model = FQI(gamma=float(f["gamma"]), u_min=lo, u_max=hi, n_actions=n_act, n_iter=int(f["n_iter"]),
                    n_estimators=int(f["n_estimators"]), min_samples_split=int(f["min_samples_split"]),
                    max_features=float(f["max_features"]), n_jobs=f["n_jobs"],
                    random_state=int(params["random_state"]))
        t0 = time.perf_counter()
        model.fit(y, u, y_next, j, terminal)
        seconds = time.perf_counter() - t0
        result = {**score(params["task"], model.policy), "n_iter": int(model.n_iter_),
                  "n_actions": int(model.action_grid_.shape[0]),
                  "q_change_last": float(model.history_[-1]["q_change_max"])}
    except Exception as exc:
        result = _failed(exc)
    return _write(out, {**result, "n_samples": int(y.shape[0])}, seconds)


# =============================================================================================
# d3rlpy, in .venv-peers
# =============================================================================================


class PeersVenvMissing(RuntimeError):
    """.venv-peers is not built."""


def peers_available() -> bool:
    return PEERS_PYTHON.is_file()


@stage("peer_trial", version=1, sources=("baselines.peers", "sims", "pipeline.data.gym_adapter",
                                         "pipeline.stages"))
def peer_trial(params: dict, inputs: dict, out: Path) -> list[str]:
    """One d3rlpy method on one batch: trained and scored in .venv-peers (a subprocess of
    ``python -m pipeline.report.peer_stages``); writes result.json (final scores), curve.json
    (the scores every eval_every steps) and timing.json.

    params : {"task", "method": td3+bc | iql | cql, "n_steps", "eval_every", "seed", "n_threads"}
    inputs : {"data": a dataset.parquet stage}
    """
    if not peers_available():
        raise PeersVenvMissing(f"{PEERS_PYTHON} is missing: the d3rlpy peers run in their own venv; "
                               "fix: make peers-venv")
    with tempfile.TemporaryDirectory() as tmp:
        job = Path(tmp) / "job.json"
        _dump(job, {"params": params, "dataset": str(inputs["data"].file(DATASET))})
        env = dict(os.environ, OMP_NUM_THREADS=str(params["n_threads"]), MKL_NUM_THREADS=str(params["n_threads"]))
        proc = subprocess.run([str(PEERS_PYTHON), "-m", "pipeline.report.peer_stages", str(job), str(out)],
                              capture_output=True, text=True, env=env, cwd=ROOT)
    if proc.returncode != 0:
        last = [x for x in (proc.stderr or proc.stdout).splitlines() if x.strip()][-1:] or ["no output"]
        raise RuntimeError(f"peer_trial {params['method']} failed in .venv-peers: {last[0][:300]}")
    return [RESULT, CURVE, TIMING]


def _peer_job(job_path: Path, out: Path) -> None:
    """What .venv-peers runs: train, score every eval_every steps, write into out."""
    from baselines.peers import train_peer
    from pipeline.data.dataset import read_dataset

    job = json.loads(job_path.read_text())
    p = job["params"]
    ds = read_dataset(job["dataset"])
    lo, hi = _bounds(ds)
    try:
        r = train_peer(p["method"], ds.transitions(), lo, hi, n_steps=int(p["n_steps"]),
                       eval_every=int(p["eval_every"]), evaluate=lambda pol: score(p["task"], pol),
                       seed=int(p["seed"]), n_threads=int(p["n_threads"]))
        curve = [{k: v for k, v in c.items() if k != "train_seconds"} for c in r.curve]
        result = {**curve[-1], "n_steps": int(r.n_steps)} if curve else {"n_steps": int(r.n_steps)}
        seconds = {"fit_seconds": round(r.train_seconds, 3), "steps_per_second": round(r.steps_per_second, 2),
                   "curve_seconds": [round(c["train_seconds"], 3) for c in r.curve]}
    except Exception as exc:
        traceback.print_exc()
        curve, result, seconds = [], _failed(exc), {"fit_seconds": None}
    _dump(out / CURVE, curve)
    _dump(out / RESULT, {**result, "n_samples": len(ds)})
    _dump(out / TIMING, seconds)


def read(entry, name: str = RESULT):
    """One of a stage's JSON files (result.json by default)."""
    return json.loads(entry.file(name).read_text())


if __name__ == "__main__":
    _peer_job(Path(sys.argv[1]), Path(sys.argv[2]))
