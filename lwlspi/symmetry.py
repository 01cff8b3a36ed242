"""A known reflection symmetry of the system, used to augment the data (beyond the paper).

A system is mirror-symmetric under (y, u) -> (S_y y, S_u u), S_y and S_u diagonal with
entries +-1, when the mirrored transition (S_y y, S_u u) -> S_y y_next has the same cost j and
is as possible as the original (the pendulum of Sec. IV-A with y = (cos q, sin q, qdot):
S_y = (1, -1, -1), S_u = (-1); eqs. (19)-(20) are unchanged by q -> -q, tau -> -tau).
``LWLSPI(mirror=(S_y, S_u))`` fits on the data and their mirror images (2N transitions), so
every motion the babbling recorded in one direction is also known in the other.

This is prior knowledge about the system, not something learnt from the data: the caller
declares it. The cost is that of a fit on 2N transitions (about twice the time per iteration,
and a few more local models where the mirror images cover new states).
"""

from __future__ import annotations

import numpy as np

from ._errors import DimensionError

__all__ = ["check_mirror", "mirror_image", "mirror_transitions"]


def check_mirror(mirror, n_obs: int, n_act: int) -> tuple[np.ndarray, np.ndarray] | None:
    """None, or (S_y (R,), S_u (Q,)) of +-1 entries; raises naming the problem and the fix."""
    if mirror is None:
        return None
    fix = (f"pass mirror=(S_y, S_u) with {n_obs} and {n_act} signs (+1 or -1), e.g. "
           f"([1, -1, -1], [-1]) for the pendulum's (cos q, sin q, qdot) and torque")
    try:
        sy, su = mirror
        sy = np.asarray(sy, dtype=float)
        su = np.asarray(su, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"mirror must be None or a pair (S_y, S_u) of sign lists, got {mirror!r}: {fix}") from exc
    if sy.shape != (n_obs,) or su.shape != (n_act,):
        raise DimensionError(
            f"mirror must give one sign per observation ({n_obs}) and per command ({n_act}) "
            f"dimension, got shapes {sy.shape} and {su.shape}: {fix}"
        )
    if not (np.all(np.abs(sy) == 1) and np.all(np.abs(su) == 1)):
        raise ValueError(f"mirror signs must be +1 or -1, got {mirror!r}: {fix}")
    if np.all(sy == 1) and np.all(su == 1):
        raise ValueError(f"mirror {mirror!r} is the identity (it would only duplicate the data): {fix}, or None")
    return sy, su


def mirror_image(y, u, y_next, j, terminal, sample_weight, sy, su):
    """The mirror images (S_y y, S_u u) -> S_y y_next of transitions, with the same cost, flags
    and weights."""
    return y * sy, u * su, y_next * sy, j, terminal, sample_weight


def mirror_transitions(y, u, y_next, j, terminal, sample_weight, sy, su):
    """The transitions followed by their mirror images: every array twice as long, in that order."""
    arrays = (y, u, y_next, j, terminal, sample_weight)
    images = mirror_image(*arrays, sy, su)
    return tuple(np.concatenate([a, b]) for a, b in zip(arrays, images, strict=True))
