"""The reports' own stages: evaluation-only readings of fitted policies.

    fig3's fits -> pendulum_readings -> readings.parquet

`pendulum_readings` answers "which reading of the paper's metrics reproduces its numbers"
(issue 12, item 3) without refitting: every trial's learnt policy (an input `fit/<i>`) is run
from each start set for the longest horizon, and every reading of the cost and of t_up is
computed from the same rollouts. A shorter horizon is the first part of the longer rollout
(the policy is deterministic and the batch of starts the same), so the horizons share it.

Readings (per test run, then the mean over the 10 starts, as for the trial's headline values):

- cost: ``integral`` sum_t j_t dt (ours, `sims.metrics`), ``mean`` (1/T) sum_t j_t,
  ``sum`` sum_t j_t, ``discounted`` sum_t gamma^t j_t (gamma per sample, the fit's);
  each with the action term of (20) (``action=True``: j = -l cos q + w_tau tau^2) or without
  (j = -l cos q, the height alone);
- t_up: dt #{t : |angle_t| < pi/4} with the angle ``wrapped`` (ours) or ``raw`` (unwrapped);
- starts: `sims.pendulum.TEST_STARTS` ("paper", "even", "offset"); horizon: seconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from pipeline.graph import stage

READINGS = "readings.parquet"
COST_READINGS = ("integral", "mean", "sum", "discounted")


def cost_readings(j: np.ndarray, dt: float, gamma: float) -> dict[str, np.ndarray]:
    """Every cost reading of per-sample costs j (n, T): name -> (n,)."""
    T = j.shape[1]
    return {"integral": j.sum(axis=1) * dt, "mean": j.mean(axis=1), "sum": j.sum(axis=1),
            "discounted": (gamma ** np.arange(T) * j).sum(axis=1)}


@stage("pendulum_readings", version=1, sources=("sims", "lwlspi", "pipeline.report.stages"))
def pendulum_readings(params: dict, inputs: dict, out: Path) -> list[str]:
    """Every (starts, horizon, cost reading, action term, t_up angle) of every trial's policy.

    params : {"system": system_params, "control_every", "gamma" (per sample), "trials",
              "starts": [TEST_STARTS names], "horizons": [seconds], "cost": [COST_READINGS],
              "action_term": [bools], "t_up_angle": [T_UP_ANGLES names]}
    inputs : {"fit/<i>"} for i < trials
    Writes readings.parquet: one row per (trial, starts, horizon, cost, action_term, t_up_angle)
    with the trial's cost and t_up (means over the starts).
    """
    import sims
    from lwlspi import LWLSPI
    from pipeline.stages import POLICY, make_system
    from sims.pendulum import UPRIGHT_ANGLE, wrap_angle

    system = params["system"]
    horizons = [float(h) for h in params["horizons"]]
    rows = []
    for i in range(int(params["trials"])):
        model = LWLSPI.load(inputs[f"fit/{i}"].file(POLICY))
        for starts in params["starts"]:
            env = make_system({"system": system["system"],
                               "params": dict(system["params"], test_starts=starts)})
            dt = env.dt
            n_max = int(round(max(horizons) / dt))
            ro = sims.rollout(env, model.policy, env.test_starts(), n_max,
                              control_every=int(params["control_every"]))
            q = ro.state[:, :-1, 0]
            height = -env.params.l * np.cos(q)
            for horizon in horizons:
                T = int(round(horizon / dt))
                t_up = {"wrapped": wrap_angle(q[:, :T]), "raw": q[:, :T]}
                for action in params["action_term"]:
                    j = (ro.cost if action else height)[:, :T]
                    costs = cost_readings(j, dt, float(params["gamma"]))
                    for name in params["cost"]:
                        for angle in params["t_up_angle"]:
                            up = np.count_nonzero(np.abs(t_up[angle]) < UPRIGHT_ANGLE, axis=1) * dt
                            rows.append({"trial": i, "starts": starts, "horizon": horizon, "cost_reading": name,
                                         "action_term": bool(action), "t_up_angle": angle,
                                         "cost": float(costs[name].mean()), "t_up": float(up.mean())})
    pl.DataFrame(rows).write_parquet(out / READINGS)
    return [READINGS]
