"""The stages of the results beyond the paper that are not LWLSPI trials of the pipeline: the
exact-model DP limits, the global LSPI baseline, and the Gymnasium checks.

Each writes one ``result.json`` of plain numbers (no wall times: those are the cache's and
timing.json's), so a report renders from them with the same bytes whoever computed them.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from pipeline.graph import batched, stage
from pipeline.params import seed_from_doc

RESULT = "result.json"
_TIMES = ("wall_time_s", "solve_time_s", "rollout_time_s")  # measured times: timing.json only


def _write(out: Path, doc: dict) -> list[str]:
    (out / RESULT).write_text(json.dumps(doc, sort_keys=True, indent=1, default=_default) + "\n")
    return [RESULT]


def _default(value):
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON-serialisable: {value!r}")


def _untimed(doc):
    """The DP result without its measured times (they would make equal results differ in bytes)."""
    if isinstance(doc, dict):
        return {k: _untimed(v) for k, v in doc.items() if k not in _TIMES}
    if isinstance(doc, list):
        return [_untimed(v) for v in doc]
    return doc


@stage("dp_limit", version=2, sources=("baselines.dp", "sims"))  # 2: rollout_time_s left out too
def dp_limit(params: dict, inputs: dict, out: Path) -> list[str]:
    """The DP limit of one task (baselines.dp.limit_metrics(task, **arguments)).

    params : {"task": name, "arguments": {discount, refine, require_success, ...}}
    """
    from baselines.dp import limit_metrics

    return _write(out, _untimed(limit_metrics(params["task"], **params["arguments"])))


def _shared_arguments(params: dict) -> dict:
    return {k: v for k, v in params["arguments"].items() if k != "require_success"}


def _limit_batch_key(params: dict) -> str:
    """The limits of one task that differ only in require_success (their terminal cost) share
    their grid models: computed together."""
    return json.dumps({"task": params["task"], "arguments": _shared_arguments(params)}, sort_keys=True,
                      default=str)


@batched("dp_limit", key=_limit_batch_key)
def dp_limit_batch(params_list: list[dict], inputs_list: list[dict]) -> list:
    """Several limits of one task and settings, one per require_success: one grid model per level
    for all (baselines.dp.limits_together), the bytes ``dp_limit`` writes for each."""
    from baselines.dp import limits_together

    first = params_list[0]
    results = limits_together(first["task"], [p["arguments"].get("require_success", False) for p in params_list],
                              **_shared_arguments(first))
    return [lambda out, r=r: _write(out, _untimed(r)) for r in results]


# 2: tested for params["duration"] (the paired LWLSPI rows' eval.duration), not data.n_steps
@stage("global_lspi", version=2, sources=("baselines.global_lspi", "baselines._checks", "lwlspi", "sims"))
def global_lspi(params: dict, inputs: dict, out: Path) -> list[str]:
    """Global LSPI (RBF(y) x quadratic(u) features) on one trial's babbling data, evaluated from
    the pendulum's test starts for the test duration of the LWLSPI rows it is paired with.

    params : {"settings": sensor, gamma, n_centres, width, max_iter; "data": n_episodes,
              n_steps; "seed": the trial's generate seed; "duration": seconds per test run}
    """
    import sims
    from baselines.global_lspi import GlobalLSPI

    s, d = params["settings"], params["data"]
    env = sims.make_system("pendulum", sensor=s["sensor"])
    tr = sims.babble(env, np.random.default_rng(seed_from_doc(params["seed"])), d["n_episodes"], d["n_steps"])
    m = GlobalLSPI(gamma=s["gamma"], u_min=env.u_min, u_max=env.u_max, n_centres=s["n_centres"],
                   width=s["width"], max_iter=s["max_iter"])
    m.fit(tr.observation, tr.action, tr.next_observation, tr.cost, tr.terminated)
    n_test = int(round(params["duration"] / env.dt))  # as pipeline.stages.run_metrics
    met = sims.metrics(env, sims.rollout(env, m.policy, env.test_starts(), n_test))
    return _write(out, {"cost": float(met["cost"].mean()), "t_up": float(met["t_up"].mean()),
                        "converged": bool(m.converged_), "n_iter": int(m.n_iter_),
                        "n_models": int(m.n_features_)})


@stage("gym_check", version=1, sources=("lwlspi", "pipeline.data.gym_adapter", "pipeline.params"))
def gym_check(params: dict, inputs: dict, out: Path) -> list[str]:
    """LWLSPI on random babbling of a Gymnasium environment, scored by its return.

    params : {"env", "n_episodes", "test_episodes", "seed": generate seed, "test_seed",
              "model": pipeline.params.model_params (its bounds null: the env's)}
    """
    import gymnasium as gym

    from pipeline.data.gym_adapter import babble_env, run_policy
    from pipeline.params import make_model

    env = gym.make(params["env"])
    tr = babble_env(env, np.random.default_rng(seed_from_doc(params["seed"])), params["n_episodes"])
    lo, hi = env.action_space.low.astype(float), env.action_space.high.astype(float)
    m = make_model(params["model"], (lo, hi))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m.fit(tr.observation, tr.action, tr.next_observation, tr.cost, terminal=tr.terminated)
    r = run_policy(env, m.policy, params["test_episodes"], seed=params["test_seed"])
    return _write(out, {"return": float(np.mean(r["returns"])), "converged": bool(m.converged_),
                        "n_iter": int(m.n_iter_), "n_models": int(m.centres_.shape[0])})


def read(entry) -> dict:
    """A baseline stage's result.json."""
    return json.loads(entry.file(RESULT).read_text())
