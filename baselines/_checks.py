"""Input checks shared by the learning baselines (FQI, GlobalLSPI).

Each raises before any work, with a message naming the argument, the bad value and the fix
(the errors of lwlspi: DimensionError for a shape, DataValueError for a NaN or inf sample).
They only look at the arrays: a valid input passes unchanged.
"""

from __future__ import annotations

import numpy as np

from lwlspi import DataValueError, DimensionError


def as_float(name: str, value) -> np.ndarray:
    """``np.asarray(value, dtype=float)``, or a ValueError naming `name` if it is not numeric."""
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be an array of numbers, got {type(value).__name__} "
                         f"{_short(value)}") from exc


def check_finite(name: str, arr: np.ndarray, what: str, limit: float | None = None,
                 why: str = "") -> None:
    """DataValueError at the first NaN or inf of `arr` (or the first |value| > limit).

    what : the fix for a non-finite value ("remove or impute those samples"); why : the
    reason for `limit` and its fix.
    """
    ok = np.isfinite(arr) if limit is None else np.abs(arr) <= limit  # NaN fails both
    if np.all(ok):
        return
    bad = tuple(int(i) for i in np.argwhere(~ok)[0])
    value = arr[bad]
    where = f"first at row {bad[0]}" + (f", column {bad[1]}" if len(bad) == 2 else "")
    if np.isfinite(value):
        raise DataValueError(f"{name} has a value beyond +-{limit:g} ({where}, value {value:g}): {why}")
    raise DataValueError(f"{name} contains NaN or inf ({where}, value {value}): {what}")


def check_transitions(y, u, y_next, j, limit: float | None = None, why: str = ""):
    """Finite, non-empty float arrays of a fit's transitions (shapes are checked by the caller)."""
    if y.shape[0] == 0:
        raise ValueError(f"y is empty (shape {y.shape}): fit needs at least one transition")
    for name, arr in (("y", y), ("u", u), ("y_next", y_next)):
        check_finite(name, arr, "remove or impute those samples", limit, why)
    check_finite("j", j, "remove or impute those samples")


def fit_arrays(y, u, y_next, j, terminal=None, limit: float | None = None, why: str = ""):
    """The arrays of a fit as float, of consistent shapes (DimensionError), finite and non-empty
    (`check_transitions`), with a flag-valued terminal (`check_terminal`): (y, u, y_next, j)."""
    y, u, y_next, j = (as_float(n, a) for n, a in (("y", y), ("u", u), ("y_next", y_next), ("j", j)))
    if y.ndim != 2 or u.ndim != 2 or y_next.shape != y.shape or u.shape[0] != y.shape[0] \
            or j.shape != (y.shape[0],):
        raise DimensionError(f"expected y (N, R), u (N, Q), y_next (N, R), j (N,), got {y.shape}, "
                             f"{u.shape}, {y_next.shape}, {j.shape}")
    check_transitions(y, u, y_next, j, limit, why)
    check_terminal(terminal, y.shape[0])
    return y, u, y_next, j


def check_commands(u, n: int, Q: int, limit: float | None = None, why: str = "") -> np.ndarray:
    """u of shape (n, Q) with finite values, as float (q_value at any command)."""
    u = as_float("u", u)
    if u.ndim != 2 or u.shape != (n, Q):
        raise DimensionError(f"u must have shape ({n}, {Q}), got {u.shape}")
    check_finite("u", u, "Q is defined at finite commands only", limit, why)
    return u


def check_terminal(terminal, N: int) -> None:
    """terminal is None, or shape (N,) of booleans (or 0/1): a flag, never a weight."""
    if terminal is None:
        return
    t = np.asarray(terminal)
    if t.shape != (N,):
        raise DimensionError(f"terminal must have shape ({N},) to match y, got {t.shape}")
    if t.dtype != bool:
        ok = np.isin(t, (0, 1))
        if not np.all(ok):
            i = int(np.flatnonzero(~ok)[0])
            value = t[i].item() if isinstance(t[i], np.generic) else t[i]
            raise ValueError(f"terminal must be boolean (or 0/1), got {value!r} at row {i}: it marks "
                             f"a transition with no successor (it is not a weight); pass a bool array")


def check_observations(name: str, y, n_obs: int, limit: float | None = None, why: str = "") -> np.ndarray:
    """y of shape (n, n_obs) with finite values, as float (policy, q_value)."""
    y = as_float(name, y)
    if y.ndim != 2 or y.shape[1] != n_obs:
        hint = " (use y.reshape(1, -1) for one sample)" if y.shape == (n_obs,) else ""
        raise DimensionError(f"{name} must have shape (n, {n_obs}), got {y.shape}{hint}")
    check_finite(name, y, "the policy and Q are defined at finite observations only", limit, why)
    return y


def broadcast_bounds(u_min, u_max, Q: int) -> tuple[np.ndarray, np.ndarray]:
    """u_min, u_max broadcast to shape (Q,) as float copies, or a ValueError with the expected length."""
    out = []
    for name, value in (("u_min", u_min), ("u_max", u_max)):
        arr = as_float(name, value)
        try:
            out.append(np.broadcast_to(arr, (Q,)).copy())
        except ValueError:
            raise ValueError(f"{name} must be one number or {Q} numbers (one per command dimension of "
                             f"u), got {_short(value)} of shape {arr.shape}") from None
    return out[0], out[1]


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."
