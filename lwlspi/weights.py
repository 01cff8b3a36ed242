"""Gaussian weighting functions and the one-pass centre allocation of Sec. IV-A.

w_k(y) = exp(-sum_r (y_r - c_kr)^2 / (2 sigma2_r))  (raw activation, Sec. IV-A)
hat w_k(y) = w_k(y) / sum_j w_j(y)                  (normalised weight, (12)-(13))
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "EXP_FLOOR",
    "scaled_sq_dist",
    "raw_activation",
    "normalised_weights",
    "in_blocks",
    "successor_weights",
    "per_dimension",
    "allocate_centres",
    "allocate_centres_sequential",
]

# exp() arguments are clipped here: exp(-600) ~ 1e-261 is still a normal double, so
# no product with a feature value ever becomes denormal (a 4x slowdown otherwise).
EXP_FLOOR = -600.0

BLOCK_ELEMENTS = 1 << 16  # (rows x K) of the blocks ``in_blocks`` computes: 0.5 MB, in cache


def scaled_sq_dist(y: np.ndarray, c: np.ndarray, inv_sigma2: np.ndarray) -> np.ndarray:
    """sum_r (y_r - c_r)^2 / sigma2_r for every pair: y (n, R), c (K, R) -> (n, K).

    The sum runs over r in a fixed order with elementwise operations, so the value of a
    pair does not depend on how many other pairs are computed with it (the allocation
    relies on this to be bit-identical blockwise and sequentially).
    """
    out = np.zeros((y.shape[0], c.shape[0]))
    diff = np.empty_like(out)
    for r in range(y.shape[1]):  # out += (y_r - c_r)^2 / sigma2_r, in place (the same operations)
        np.subtract(y[:, r, None], c[None, :, r], out=diff)
        np.multiply(diff, diff, out=diff)
        np.multiply(diff, inv_sigma2[r], out=diff)
        out += diff
    return out


def raw_activation(y, c, inv_sigma2) -> np.ndarray:
    """w_k(y) = exp(-d^2 / 2), arguments clipped at EXP_FLOOR: (n, R), (K, R) -> (n, K)."""
    return np.exp(np.maximum(-0.5 * scaled_sq_dist(y, c, inv_sigma2), EXP_FLOOR))


def normalised_weights(y, c, inv_sigma2) -> np.ndarray:
    """hat w_k(y) = w_k(y) / sum_j w_j(y), computed with the largest exponent shifted to 0.

    The shift makes hat w well defined far from every centre (the nearest centre then takes
    all the weight) instead of 0/0. Returns an ndarray of shape (n, K); rows sum to 1.
    """
    a = scaled_sq_dist(y, c, inv_sigma2)
    a *= -0.5
    a -= a.max(axis=1, keepdims=True)
    np.maximum(a, EXP_FLOOR, out=a)  # in place: the same operations as exp(max(a, floor)) / sum
    np.exp(a, out=a)
    a /= a.sum(axis=1, keepdims=True)
    return a


def in_blocks(weights, y, centres, inv_sigma2, elements=BLOCK_ELEMENTS) -> np.ndarray:
    """weights(y, centres, inv_sigma2) (n, K) computed in blocks of about ``elements`` values.

    A block's passes (the squared distances, the shift, exp and the division) then stay in
    cache instead of streaming the whole (n, K) array through memory six times. The weights of
    a row do not depend on the other rows, so the result is bit-identical to one call."""
    n, K = y.shape[0], centres.shape[0]
    step = max(64, elements // max(K, 1))
    if n <= step:
        return weights(y, centres, inv_sigma2)
    out = np.empty((n, K))
    for a in range(0, n, step):
        out[a : a + step] = weights(y[a : a + step], centres, inv_sigma2)
    return out


def successor_weights(weights, y, y_next, W_y, centres, inv_sigma2, elements=BLOCK_ELEMENTS) -> np.ndarray:
    """weights(y_next, ...) (n, K), given W_y = weights(y, ...): the row of y_next[i] is copied
    from W_y[i + 1] wherever y_next[i] and y[i + 1] are the same bytes, and computed elsewhere.

    In data logged along trajectories, the successor of a transition is the next one's
    observation except at the ends of episodes, so this computes about one row in an episode's
    length instead of all of them. The weights of a row depend only on that row, so the result
    is bit-identical to ``in_blocks(weights, y_next, ...)``."""
    y = np.ascontiguousarray(y, dtype=np.float64)
    y_next = np.ascontiguousarray(y_next, dtype=np.float64)
    n = y.shape[0]
    shared = np.zeros(n, dtype=bool)
    if n > 1:  # compared as bytes: -0.0 and 0.0, or two NaNs, are not taken for each other
        shared[:-1] = np.all(y_next[:-1].view(np.uint64) == y[1:].view(np.uint64), axis=1)
    if not shared.any():
        return in_blocks(weights, y_next, centres, inv_sigma2, elements)
    out = np.empty_like(W_y)
    out[:-1] = W_y[1:]  # one contiguous copy; the rows that are not shared are overwritten
    rest = ~shared  # the last row at least
    out[rest] = in_blocks(weights, y_next[rest], centres, inv_sigma2, elements)
    return out


def per_dimension(inv_sigma2, R: int) -> np.ndarray:
    """1 / sigma2 as an (R,) array: a scalar is every dimension's (the same values, so the same
    bytes as the array); another shape is refused, naming the one expected."""
    inv = np.asarray(inv_sigma2, dtype=float)
    if inv.ndim == 0:
        return np.full(R, float(inv))
    if inv.shape != (R,):
        raise ValueError(f"inv_sigma2 must be a scalar or have shape ({R},) (one per dimension of y), "
                         f"got shape {inv.shape}")
    return inv


def _activated(y, c, inv_sigma2, w_min) -> np.ndarray:
    """Whether each datum activates each centre above w_min: (n, R), (K, R) -> (n, K) bool."""
    return raw_activation(y, c, inv_sigma2) > w_min


def allocate_centres_sequential(y, inv_sigma2, w_min) -> np.ndarray:
    """The literal one-pass allocation (reference implementation, slow: one datum at a time).

    Iterate through the data in order and place a new centre at a datum where no existing
    model's raw activation exceeds w_min. Returns an ndarray of shape (K, R).
    """
    y = np.asarray(y, dtype=float)
    inv_sigma2 = per_dimension(inv_sigma2, y.shape[1])
    centres: list[np.ndarray] = []
    for n in range(y.shape[0]):
        if not centres or not _activated(y[n : n + 1], np.asarray(centres), inv_sigma2, w_min).any():
            centres.append(y[n].copy())
    return np.asarray(centres).reshape(len(centres), y.shape[1])


def allocate_centres(y, inv_sigma2, w_min, block: int = 512, centres=None) -> np.ndarray:
    """The same one-pass allocation as ``allocate_centres_sequential``, vectorised.

    The data are taken in blocks. A block is first tested against all centres that exist
    when it starts; only data no existing centre covers are candidates. The first candidate
    necessarily becomes a centre; the remaining data of the block are then tested against
    that new centre alone, and so on. Every datum is therefore tested against exactly the
    centres placed before it, with the same arithmetic, so the result is identical to the
    sequential pass. ``centres`` (K0, R): the centres already placed (the pass continues from
    them, as for data read in chunks). Returns an ndarray of shape (K, R).
    """
    y = np.asarray(y, dtype=float)
    N, R = y.shape
    inv_sigma2 = per_dimension(inv_sigma2, R)
    centres = np.empty((0, R)) if centres is None else np.asarray(centres, dtype=float)
    for start in range(0, N, block):
        yb = y[start : start + block]
        if centres.shape[0]:
            uncovered = ~_activated(yb, centres, inv_sigma2, w_min).any(axis=1)
        else:
            uncovered = np.ones(yb.shape[0], dtype=bool)
        new = []
        idx = np.flatnonzero(uncovered)
        while idx.size:
            first = idx[0]
            new.append(first)
            rest = idx[1:]
            hit = _activated(yb[rest], yb[first : first + 1], inv_sigma2, w_min)[:, 0]
            idx = rest[~hit]
        if new:
            centres = np.concatenate([centres, yb[np.asarray(new)]], axis=0)
    return centres
