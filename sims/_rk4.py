"""Classical fourth-order Runge-Kutta for the scalar second-order systems in `sims`.

Both systems of Sec. IV are one-degree-of-freedom mechanisms, q'' = a(q, q'), with the
command held over each sample. The integrator works on separate 1-D arrays (q, v) of
the batch, because on batches of 5-20 runs numpy's per-call overhead, not arithmetic,
sets the cost: one sub-step is about 45 array operations.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

Accel = Callable[[np.ndarray, np.ndarray], np.ndarray]


def rk4_substep(q: np.ndarray, v: np.ndarray, accel: Accel, h: float) -> tuple[np.ndarray, np.ndarray]:
    """One RK4 step of length h for q' = v, v' = accel(q, v).

    q, v : ndarray of shape (n,)
    Returns the new (q, v), each of shape (n,).
    """
    h2 = 0.5 * h
    # Stage k: the q-slope is the stage velocity v_k, the v-slope the stage acceleration a_k.
    a1 = accel(q, v)
    v2 = v + h2 * a1
    a2 = accel(q + h2 * v, v2)
    v3 = v + h2 * a2
    a3 = accel(q + h2 * v2, v3)
    v4 = v + h * a3
    a4 = accel(q + h * v3, v4)
    h6 = h / 6.0
    s_v = v2 + v3  # (s + s rather than 2 * s: an array add is cheaper than a scalar multiply)
    s_a = a2 + a3
    q_new = q + h6 * (v + s_v + s_v + v4)
    v_new = v + h6 * (a1 + s_a + s_a + a4)
    return q_new, v_new


def check_batch(x: np.ndarray, u: np.ndarray, n_state: int, n_act: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate a batch of states and commands; return them as float64 arrays.

    x : array-like of shape (n, n_state); u : array-like of shape (n, n_act)
    """
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != n_state:
        raise ValueError(f"x must have shape (n, {n_state}), got {x.shape}")
    if u.ndim != 2 or u.shape != (x.shape[0], n_act):
        raise ValueError(f"u must have shape ({x.shape[0]}, {n_act}) to match x, got {u.shape}")
    return x, u


def check_states(x: np.ndarray, n_state: int) -> np.ndarray:
    """Validate a batch of states of shape (n, n_state) (any leading shape allowed: (..., n_state))."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < 1 or x.shape[-1] != n_state:
        raise ValueError(f"x must have shape (..., {n_state}), got {x.shape}")
    return x


def check_commands(u, x: np.ndarray, n_act: int) -> np.ndarray:
    """Commands matching states x (..., n_state): (..., n_act), or (...) when n_act = 1 (as
    `rollout` takes a policy's (n,)); anything else is refused (a cost of the wrong shape
    was broadcast silently)."""
    u = np.asarray(u, dtype=np.float64)
    if n_act == 1 and u.shape == x.shape[:-1]:
        u = u[..., None]
    if u.shape != x.shape[:-1] + (n_act,):
        raise ValueError(f"u must have shape {x.shape[:-1] + (n_act,)} to match x of shape {x.shape}, "
                         f"got {u.shape}")
    return u


def is_finite_real(value) -> bool:
    """A finite real number: an int or a float (numpy's too), not a bool, not a string."""
    return (isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool | np.bool_)
            and bool(np.isfinite(value)))


def check_params(params, positive=(), non_negative=(), whole=()) -> None:
    """The parameters of a frozen params dataclass named in each group: finite numbers > 0,
    finite numbers >= 0, and whole numbers >= 1 (`check_number`, `check_whole`)."""
    for name in positive:
        check_number(params, name, 0.0, low_open=True)
    for name in non_negative:
        check_number(params, name, 0.0)
    for name in whole:
        check_whole(params, name)


def check_number(params, name: str, low: float, low_open: bool = False, high: float = np.inf,
                 optional: bool = False) -> None:
    """A parameter of a frozen params dataclass: a finite real number (not a bool, not a string)
    in [low, high] (or (low, high] with low_open); None where optional."""
    value = getattr(params, name)
    if optional and value is None:
        return
    ok = is_finite_real(value) and (value > low if low_open else value >= low) and value <= high
    if not ok:
        bounds = f"{'(' if low_open else '['}{low:g}, {high:g}{']' if np.isfinite(high) else ')'}"
        default = {f.name: f.default for f in dataclasses.fields(params)}.get(name)
        raise ValueError(f"{name} must be a finite number in {bounds}{' or None' if optional else ''}, "
                         f"got {value!r}: pass such a number (the default is {default!r})")


def check_whole(params, name: str, low: int = 1) -> None:
    """A whole-number parameter >= low, stored as an int (2.0 becomes 2: `range` needs one)."""
    value = getattr(params, name)
    if not (is_finite_real(value) and int(value) == value and value >= low):
        raise ValueError(f"{name} must be a whole number >= {low}, got {value!r}")
    object.__setattr__(params, name, int(value))

