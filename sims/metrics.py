"""Per-run performance measures of Sec. IV, computed from a Rollout.

Pendulum (Sec. IV-A)
    cost = sum_t j_t dt over the run (the time integral of (20));
    t_up = dt * #{t < T : |wrap(q_t)| < pi/4}, time spent upright (PendulumParams.t_up_angle
        = "raw" reads the unwrapped q_t instead: upright only near q = 0 itself).
Door (Sec. IV-B)
    cost = sum_t j_t dt over the run (the time integral of (21));
    success = |q_T| >= pi/2 and |q'_T| < 0.05 rad/s at the end of the run;
    open_time = t of the first sample with |q_t| >= pi/2 (NaN if never).

The sums run over the T samples t = 0..T-1, each lasting dt and charged the cost at its
start (the convention of `Rollout.cost`); open_time looks at all T+1 recorded states.
"""

from __future__ import annotations

import numpy as np

from sims.door import OPEN_ANGLE, REST_SPEED, Door
from sims.pendulum import T_UP_ANGLES, UPRIGHT_ANGLE, Pendulum, wrap_angle
from sims.transitions import Rollout


def pendulum_metrics(rollout: Rollout, t_up_angle: str = "wrapped") -> dict[str, np.ndarray]:
    """cost (n,) and t_up (n,) in seconds; t_up_angle "wrapped" (default) or "raw" (T_UP_ANGLES)."""
    if t_up_angle not in T_UP_ANGLES:
        raise ValueError(f"t_up_angle must be one of {T_UP_ANGLES}, got {t_up_angle!r}")
    q = rollout.state[:, :-1, 0]
    angle = wrap_angle(q) if t_up_angle == "wrapped" else q
    return {
        "cost": rollout.cost.sum(axis=1) * rollout.dt,
        "t_up": np.count_nonzero(np.abs(angle) < UPRIGHT_ANGLE, axis=1) * rollout.dt,
    }


def door_metrics(rollout: Rollout) -> dict[str, np.ndarray]:
    """cost (n,), success (n,) bool and open_time (n,) in seconds (NaN if never opened)."""
    q, v = rollout.state[..., 0], rollout.state[..., 1]
    is_open = np.abs(q) >= OPEN_ANGLE
    first = np.argmax(is_open, axis=1)
    open_time = np.where(is_open.any(axis=1), first * rollout.dt, np.nan)
    return {
        "cost": rollout.cost.sum(axis=1) * rollout.dt,
        "success": is_open[:, -1] & (np.abs(v[:, -1]) < REST_SPEED),
        "open_time": open_time,
    }


def _check_rollout(system, rollout: Rollout) -> None:
    """Refuse a rollout that was not recorded on `system`: its state and command widths, and
    the shapes of state (n, T+1, P), action (n, T, Q) and cost (n, T), must agree."""
    state, action, cost = (np.shape(a) for a in (rollout.state, rollout.action, rollout.cost))
    P, Q = system.n_state, system.n_act
    if len(state) != 3 or state[2] != P or len(action) != 3 or action[2] != Q:
        raise ValueError(
            f"rollout does not belong to {system.name}: its state has shape {state} and its action "
            f"{action}, but {system.name} has P = {P} state and Q = {Q} command dimensions (shapes "
            f"(n, T+1, {P}) and (n, T, {Q})); fix: score the rollout with the system it was run on"
        )
    n, T = state[0], state[1] - 1
    if action[:2] != (n, T) or cost != (n, T):
        raise ValueError(
            f"rollout arrays disagree: state {state} is (n, T+1, P) with n = {n}, T = {T}, so action "
            f"must be ({n}, {T}, {Q}) and cost ({n}, {T}), got {action} and {cost}"
        )


def metrics(system, rollout: Rollout) -> dict[str, np.ndarray]:
    """Per-run metrics of `rollout` on `system` (a Pendulum or a Door); see module docstring.

    Raises ValueError if the rollout's state or command width is not the system's (a
    rollout scored on another system: a pendulum run read as a door), or if its state,
    action and cost shapes disagree.
    """
    if isinstance(system, (Pendulum, Door)):
        _check_rollout(system, rollout)
    if isinstance(system, Pendulum):
        return pendulum_metrics(rollout, system.params.t_up_angle)
    if isinstance(system, Door):
        return door_metrics(rollout)
    raise TypeError(f"metrics are defined for Pendulum and Door systems, got {type(system).__name__}")
