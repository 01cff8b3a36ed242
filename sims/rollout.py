"""Run any policy callable y -> u on a system, vectorised over start states."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from sims.transitions import Rollout


class PolicyError(ValueError):
    """The policy returned something that is not a valid batch of commands."""


def _query(policy: Callable, y: np.ndarray, n_act: int, u_min: np.ndarray, u_max: np.ndarray, t: int) -> np.ndarray:
    out = policy(y)
    try:
        u = np.asarray(out, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise PolicyError(f"policy must return numbers (an array of shape ({y.shape[0]}, {n_act})), got "
                          f"{type(out).__name__} {str(out)[:60]!r} at sample {t} ({e})") from None
    n = y.shape[0]
    if u.shape == (n,) and n_act == 1:
        u = u[:, None]
    if u.shape != (n, n_act):
        raise PolicyError(
            f"policy must return commands of shape ({n}, {n_act}) for observations of shape "
            f"{y.shape}, got {u.shape} at sample {t}"
        )
    with np.errstate(over="ignore"):
        total = float(u.sum())
    if not math.isfinite(total):  # one reduction; NaN and inf propagate
        rows = np.flatnonzero(~np.all(np.isfinite(u), axis=1))
        if rows.size:  # else finite commands whose sum overflowed: clipped below
            bad = int(rows[0])
            raise PolicyError(f"policy returned a non-finite command {u[bad]} for run {bad} at sample {t}")
    return np.minimum(np.maximum(u, u_min), u_max)


def rollout(system, policy: Callable, x0: np.ndarray, n_steps: int, control_every: int = 1) -> Rollout:
    """Simulate `policy` from each start state for `n_steps` samples.

    The policy is called once per control step on the whole batch of observations,
    y of shape (n, R), and must return u of shape (n, Q) (shape (n,) is accepted when
    Q = 1). Its output is clipped to [u_min, u_max] and held for `control_every` samples.

    x0 : ndarray of shape (n, P) (or (P,) for a single run)
    Returns a Rollout with state (n, T+1, P), observation (n, T+1, R), action (n, T, Q),
    cost (n, T) where cost[:, t] = j(x_t, u_t), and dt.
    Raises ValueError for a start state that is not finite, PolicyError if the policy
    returns a wrong shape or a NaN/inf command.
    """
    x = np.asarray(x0, dtype=np.float64)
    if x.ndim == 1:
        x = x[None, :]
    if x.ndim != 2 or x.shape[1] != system.n_state:
        raise ValueError(f"x0 must have shape (n, {system.n_state}), got {np.shape(x0)}")
    if not np.all(np.isfinite(x)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(x), axis=1))[0])
        raise ValueError(f"x0 must be finite: run {bad} starts at {x[bad]}; fix: pass finite start "
                         f"states (a NaN start gives an all-NaN run, a NaN cost and t_up 0)")
    for name, value in (("n_steps", n_steps), ("control_every", control_every)):
        if int(value) != value or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value}")
    n_steps, control_every = int(n_steps), int(control_every)
    check_starts = getattr(system, "check_starts", None)  # a system with a bounded state (the doors' stops)
    if check_starts is not None:
        check_starts(x)
    n, P, Q = x.shape[0], system.n_state, system.n_act

    states = np.empty((n, n_steps + 1, P))
    observations = np.empty((n, n_steps + 1, system.n_obs))
    actions = np.empty((n, n_steps, Q))
    states[:, 0] = x
    observations[:, 0] = y = system.observe(x)
    u = None
    for t in range(n_steps):
        if t % control_every == 0:
            u = _query(policy, y, Q, system.u_min, system.u_max, t)
        actions[:, t] = u
        x = system.step(x, u)
        states[:, t + 1] = x
        observations[:, t + 1] = y = system.observe(x)
    cost = system.cost(states[:, :-1], actions)
    return Rollout(state=states, observation=observations, action=actions, cost=cost, dt=system.dt)
