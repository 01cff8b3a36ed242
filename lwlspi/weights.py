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
    "successor_rows",
    "successor_weights",
    "product_rows",
    "successor_product",
    "leading_columns",
    "blended_products",
    "tail_start",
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


def successor_rows(y, y_next) -> np.ndarray:
    """(n,) bool: y_next[i] is y[i + 1], as bytes (so -0.0 and 0.0, or two NaNs, are not taken
    for each other); the last row never is."""
    y = np.ascontiguousarray(y, dtype=np.float64)
    y_next = np.ascontiguousarray(y_next, dtype=np.float64)
    shared = np.zeros(y.shape[0], dtype=bool)
    if y.shape[0] > 1:
        shared[:-1] = np.all(y_next[:-1].view(np.uint64) == y[1:].view(np.uint64), axis=1)
    return shared


def successor_weights(weights, y, y_next, W_y, centres, inv_sigma2, elements=BLOCK_ELEMENTS,
                      shared=None) -> np.ndarray:
    """weights(y_next, ...) (n, K), given W_y = weights(y, ...): the row of y_next[i] is copied
    from W_y[i + 1] wherever y_next[i] and y[i + 1] are the same bytes, and computed elsewhere.

    In data logged along trajectories, the successor of a transition is the next one's
    observation except at the ends of episodes, so this computes about one row in an episode's
    length instead of all of them. The weights of a row depend only on that row, so the result
    is bit-identical to ``in_blocks(weights, y_next, ...)``. shared : ``successor_rows(y,
    y_next)``, when the caller has it."""
    shared = successor_rows(y, y_next) if shared is None else shared
    if not shared.any():
        return in_blocks(weights, y_next, centres, inv_sigma2, elements)
    out = np.empty_like(W_y)
    out[:-1] = W_y[1:]  # one contiguous copy; the rows that are not shared are overwritten
    rest = ~shared  # the last row at least
    out[rest] = in_blocks(weights, y_next[rest], centres, inv_sigma2, elements)
    return out


# OpenBLAS computes a matrix product's rows in tiles of a few rows. A row computed in a full
# tile has the same bytes wherever the tile is, but the rows of the last, partial tile go through
# other kernels, and numpy hands a one-row product to gemv. ``product_rows``,
# ``successor_product`` and ``leading_columns`` therefore compute rows in products of a multiple
# of ROW_TILE rows, or in a product of the last rows that starts on a multiple of ROW_TILE (so
# it ends in the partial tile of the whole product, and has at least ROW_TILE rows).
ROW_TILE = 16


def tail_start(n: int, tile: int = ROW_TILE) -> int:
    """Where the product of the last rows of an n-row product starts (0: the whole product): on
    a multiple of `tile`, at least one tile before the end, so that it ends in the same partial
    tile as the whole product."""
    return max(0, n - n % tile - tile)


def product_rows(W, B, rows) -> np.ndarray:
    """(W @ B)[rows] (len(rows), m), with the bytes of those rows in the product of all of W's
    rows: rows before the last ROW_TILE-aligned block in one product of a multiple of ROW_TILE
    rows (padded with a repeated row), the others from the product of the last rows, which
    starts on a multiple of ROW_TILE and so is tiled as the whole product's end is."""
    rows = np.asarray(rows, dtype=np.intp)
    tail = tail_start(W.shape[0])
    if tail == 0:
        return (W @ B)[rows]
    out = np.empty((rows.size, B.shape[1]))
    head = rows < tail
    if head.any():
        idx = rows[head]
        idx = np.concatenate([idx, np.full(-idx.size % ROW_TILE, idx[0])])
        out[head] = (W[idx] @ B)[: np.count_nonzero(head)]
    if not head.all():
        out[~head] = (W[tail:] @ B)[rows[~head] - tail]
    return out


def successor_product(P, W_next, B, shared) -> np.ndarray:
    """W_next @ B (n, m), given P = W_y @ B and W_next = ``successor_weights``(..., W_y, ...):
    where row i + 1 of W_y is row i of W_next (shared, ``successor_rows``), row i of the
    product is row i + 1 of P, and the other rows are computed (``product_rows``). One
    product of about one row in an episode's length instead of all n rows, and, where rows
    are tiled as OpenBLAS tiles them (``ROW_TILE``), the bytes of ``W_next @ B``."""
    n = P.shape[0]
    take = shared.copy()
    take[max(0, tail_start(n) - 1) :] = False  # rows i and i + 1 both before the last rows' product
    out = np.empty_like(P)
    out[:-1] = P[1:]
    rest = np.flatnonzero(~take)
    if rest.size:
        out[rest] = product_rows(W_next, B, rest)
    return out


def leading_columns(P, W, B_left) -> np.ndarray:
    """W @ B_left (n, m) as its own product, contiguous, given P = W @ [B_left | B_right]: P's
    first m columns, which OpenBLAS computes with the same bytes in full tiles of rows, and
    the last rows (as ``product_rows`` tiles them) computed again."""
    n, m = P.shape[0], B_left.shape[1]
    tail = tail_start(n)
    if tail == 0:
        return W @ B_left
    out = np.ascontiguousarray(P[:, :m])
    out[tail:] = W[tail:] @ B_left
    return out


def blended_products(W_y, W_next, theta, table, shared) -> tuple[np.ndarray, np.ndarray]:
    """W_next @ [theta | table] (n, M + T) and W_y @ theta (n, M), with the bytes of those two
    products: where most successors are the next row's y (episode data), from the one product
    W_y @ [theta | table] (``successor_product``, ``leading_columns``); else the two products
    themselves (transitions in no order: reading rows off the data's product would save nothing)."""
    B = np.concatenate([theta, table], axis=1)
    if 2 * np.count_nonzero(shared) < shared.size:
        return W_next @ B, W_y @ theta
    at_y = W_y @ B
    return successor_product(at_y, W_next, B, shared), leading_columns(at_y, W_y, theta)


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
