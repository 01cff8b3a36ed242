"""Policy improvement (18): minimise the blended local quadratics over u.

With hat w_k(y) the normalised weights, the blended model is, up to a constant,

    q(u) = 1/2 u^T H u + g^T u,   H = sum_k hat w_k L^u_k,   g = sum_k hat w_k (L^y_k y + l^1_k)

and (18) is its stationary point u* = -H^-1 g. Two ways to turn this into a command in
the box [u_min, u_max]:

* ``box_minimise`` (policy_improvement="box"): the exact minimiser of q over the box, for
  any H (definite, indefinite or singular). For Q <= 3 every face of the box is enumerated:
  the interior, each face with some coordinates held at a bound, the vertices. On each face
  the restricted stationary point is a candidate if it is feasible (faces whose restricted
  Hessian is singular are skipped: a minimiser there is also attained on a lower face).
  The best candidate is the global minimiser. For Q > 3, cyclic coordinate descent with
  exact one-dimensional box minimisation (a documented approximation: it finds a point
  where no single coordinate can improve, which is the global minimiser when H is
  positive definite).
* ``clip_minimise`` (policy_improvement="clip"): the literal (18), then clipped. Where H is
  singular the minimum-norm solution -pinv(H) g is used (so u* = 0 where H = 0 and g = 0).
"""

from __future__ import annotations

import functools
import itertools

import numpy as np

__all__ = ["blended_quadratic_value", "box_minimise", "clip_minimise"]

_DET_RTOL = 1e-13


def blended_quadratic_value(H, g, u) -> np.ndarray:
    """q(u) = 1/2 u^T H u + g^T u for stacks: H (n, Q, Q), g (n, Q), u (n, Q) -> (n,)."""
    Hu = np.einsum("nij,nj->ni", H, u)
    return np.einsum("ni,ni->n", u, 0.5 * Hu + g)


def _solve_small(A, b):
    """Solve A x = b for stacks of 1x1, 2x2 or 3x3 systems by Cramer's rule.

    A : (n, f, f), b : (n, f). Returns (x, ok) with ok False where A is (numerically)
    singular, judged by |det A| <= 1e-13 * prod of the row norms.
    """
    n, f, _ = A.shape
    if f == 0:
        return np.zeros((n, 0)), np.ones(n, dtype=bool)
    if f == 1:
        det = A[:, 0, 0]
        adj = np.ones((n, 1, 1))
    elif f == 2:
        a, b_, c, d = A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1]
        det = a * d - b_ * c
        adj = np.stack([np.stack([d, -b_], -1), np.stack([-c, a], -1)], -2)
    elif f == 3:
        cof = np.empty_like(A)
        for r in range(3):
            for s in range(3):
                rr = [x for x in range(3) if x != r]
                ss = [x for x in range(3) if x != s]
                minor = A[:, rr[0], ss[0]] * A[:, rr[1], ss[1]] - A[:, rr[0], ss[1]] * A[:, rr[1], ss[0]]
                cof[:, r, s] = (-1) ** (r + s) * minor
        det = np.einsum("nj,nj->n", A[:, 0, :], cof[:, 0, :])
        adj = np.swapaxes(cof, 1, 2)
    else:  # pragma: no cover - only called with f <= 3
        raise ValueError("_solve_small handles systems of size <= 3")
    scale = np.prod(np.linalg.norm(A, axis=2), axis=1)
    ok = np.abs(det) > _DET_RTOL * scale
    safe = np.where(ok, det, 1.0)
    x = np.einsum("nij,nj->ni", adj, b) / safe[:, None]
    return x, ok


def box_minimise(H, g, u_min, u_max) -> np.ndarray:
    """argmin over u_min <= u <= u_max of 1/2 u^T H u + g^T u, for every row.

    H : ndarray of shape (n, Q, Q) (symmetrised inside); g : (n, Q); u_min, u_max : (Q,) or scalars.
    Returns an ndarray of shape (n, Q), inside the box. Exact for Q <= 3 (face enumeration),
    coordinate descent for Q > 3. Ties go to the first candidate in enumeration order
    (interior first, then faces in itertools.product order).
    """
    H = np.asarray(H, dtype=float)
    g = np.asarray(g, dtype=float)
    if g.ndim != 2 or H.shape != (*g.shape, g.shape[1]):
        from ._errors import DimensionError

        raise DimensionError(
            f"box_minimise expects H of shape (n, Q, Q) and g of shape (n, Q) with the same n and "
            f"Q, got H {H.shape} and g {g.shape}: one curvature matrix and one gradient per row"
        )
    H = 0.5 * (H + np.swapaxes(H, 1, 2))
    n, Q = g.shape
    lo, hi = _bounds(u_min, Q, "u_min"), _bounds(u_max, Q, "u_max")
    if Q > 3:
        return _coordinate_descent(H, g, lo, hi)
    slack = 1e-12 * (hi - lo)
    if Q == 1:
        return _box_minimise_1d(H[:, 0, 0], g[:, 0], lo[0], hi[0], slack[0])[:, None]
    return _box_minimise_faces(H, g, lo, hi, slack)


def _bounds(value, Q: int, name: str) -> np.ndarray:
    """A bound of the box as a (Q,) array: a scalar is every dimension's (as clip_minimise takes it)."""
    b = np.asarray(value, dtype=float)
    if b.ndim == 0:
        return np.full(Q, float(b))
    if b.shape != (Q,):
        raise ValueError(f"{name} must be a scalar or have shape ({Q},) (one per command), got shape {b.shape}")
    return b


# Rows x faces up to which _box_minimise_faces stacks the faces. Measured (2 cores, AVX2): stacked
# 2.6x as fast at Q = 2 on 20 rows, 1.6x on 1000, slower from about 2500 (the copies of the
# stacked arrays); at Q = 3, 4.6x on 20 rows, 1.4x on 400, slower from about 1000
_STACKED_CANDIDATES = 1 << 14
# Rows from which Q = 2 takes the columns (_faces_2d): as fast as stacking at about 160 rows,
# 0.8x its time at 320 and 0.3x at 1800; about 1.15x on 10-40 rows (a single rollout's starts)
_COLUMN_ROWS = 160


@functools.cache
def _faces(Q: int):
    """The faces of a Q-box in enumeration order (itertools.product of 0 free, 1 at u_min, 2 at
    u_max; the all-free pattern first), as (patterns (P, Q), groups): per number f >= 1 of free
    coordinates, (the faces' positions (G,), their free coordinates (G, f), fixed ones (G, Q - f))."""
    patterns = np.array(list(itertools.product((0, 1, 2), repeat=Q)), dtype=np.int64).reshape(-1, Q)
    groups = []
    for f in range(Q, 0, -1):
        at = np.flatnonzero(np.sum(patterns == 0, axis=1) == f)
        free = np.array([np.flatnonzero(patterns[p] == 0) for p in at]).reshape(len(at), f)
        fixed = np.array([np.flatnonzero(patterns[p] != 0) for p in at]).reshape(len(at), Q - f)
        groups.append((at, free, fixed))
    for a in (patterns, *(x for g in groups for x in g)):
        a.flags.writeable = False
    return patterns, tuple(groups)


def _faces_stacked(H, g, lo, hi, slack) -> np.ndarray:
    """The face enumeration with every face's candidate computed at once: the faces with the
    same number f of free coordinates are stacked row-wise, (faces x n, f, f), and their
    restricted systems solved in one call; then q at every candidate in one call, and the first
    face of the smallest finite q wins (ties to the earlier face, NaN never). Per row, the same
    arithmetic as one face at a time (``_faces_one_by_one``), in a few dozen numpy calls instead
    of about 30 per face (27 faces at Q = 3)."""
    n, Q = g.shape
    patterns, groups = _faces(Q)
    P = patterns.shape[0]
    U = np.empty((P, n, Q))
    U[...] = np.where(patterns == 1, lo, hi)[:, None, :]  # the fixed coordinates (free ones below)
    ok = np.ones((P, n), dtype=bool)
    lo_ok, hi_ok = lo - slack, hi + slack
    for at, free, fixed in groups:
        G, f = free.shape
        # restricted stationary point of each face: H_FF u_F = -(g_F + H_FB u_B)
        H_ff = H[:, free[:, :, None], free[:, None, :]].swapaxes(0, 1).reshape(G * n, f, f)
        H_fb = H[:, free[:, :, None], fixed[:, None, :]].swapaxes(0, 1).reshape(G * n, f, Q - f)
        u_b = np.ascontiguousarray(U[at[:, None], :, fixed].swapaxes(1, 2)).reshape(G * n, Q - f)
        g_f = g[:, free].swapaxes(0, 1).reshape(G * n, f)
        x, good = _solve_small(H_ff, -(g_f + np.einsum("nij,nj->ni", H_fb, u_b)))
        x = x.reshape(G, n, f)
        inside = (x >= lo_ok[free][:, None, :]) & (x <= hi_ok[free][:, None, :])
        ok[at] = good.reshape(G, n) & np.all(inside, axis=2)
        U[at[:, None], :, free] = np.clip(x, lo[free][:, None, :], hi[free][:, None, :]).swapaxes(1, 2)
    Hs = np.broadcast_to(H, (P, n, Q, Q)).reshape(P * n, Q, Q)
    gs = np.broadcast_to(g, (P, n, Q)).reshape(P * n, Q)
    F = np.where(ok, blended_quadratic_value(Hs, gs, U.reshape(P * n, Q)).reshape(P, n), np.inf)
    F[np.isnan(F)] = np.inf  # a NaN q is never better than any candidate
    best = np.argmin(F, axis=0)  # the first face of the smallest q
    rows = np.arange(n)
    chosen = F[best, rows] < np.inf
    u = np.clip(np.zeros((n, Q)), lo, hi)  # where no face has a finite q
    u[chosen] = U[best[chosen], rows[chosen]]
    return u


def _box_minimise_faces(H, g, lo, hi, slack) -> np.ndarray:
    """The face enumeration of ``box_minimise`` for 1 <= Q <= 3 (H symmetric): all faces at once
    on a few rows (``_faces_stacked``: a rollout's step), one face at a time on many (where the
    arithmetic, not the number of numpy calls, is the cost: a fit's successors), on columns at
    Q = 2 (``_faces_2d``). The same bytes every way (tests/test_lwlspi_determinism.py)."""
    n, Q = g.shape
    if Q == 2 and n >= _COLUMN_ROWS:
        return _faces_2d(H, g, lo, hi, slack)
    if n * 3**Q <= _STACKED_CANDIDATES:
        return _faces_stacked(H, g, lo, hi, slack)
    return _faces_one_by_one(H, g, lo, hi, slack)


def _faces_2d(H, g, lo, hi, slack) -> np.ndarray:
    """``_faces_one_by_one`` at Q = 2 written out on the (n,) columns of H and g: the same
    candidates, values and ties, with no (n, f, f) stacks to gather and no einsum.

    Every quantity is the one-face-at-a-time expression: a sum einsum forms over j starts from
    the output's +0.0, so a two-term sum is (p + p') + 0.0 here (nonzero values as p + p', a
    zero always +0.0); the free coordinate's rhs is -(g_F + H_FB u_B) with H_FB u_B such a sum,
    and the interior's -(g + 0.0) (einsum over no fixed coordinate); the singularity test and
    the Cramer solution are ``_solve_small``'s. q is only compared, so its zeros' signs do not
    matter and it is taken as written."""
    n = g.shape[0]
    h00, h01, h10, h11 = (np.ascontiguousarray(H[:, i, j]) for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
    g0, g1 = np.ascontiguousarray(g[:, 0]), np.ascontiguousarray(g[:, 1])
    lo0, lo1, hi0, hi1 = lo[0], lo[1], hi[0], hi[1]
    in0, in1 = (lo[0] - slack[0], hi[0] + slack[0]), (lo[1] - slack[1], hi[1] + slack[1])

    def q(u0, u1):  # blended_quadratic_value
        return u0 * (0.5 * (h00 * u0 + h01 * u1) + g0) + u1 * (0.5 * (h10 * u0 + h11 * u1) + g1)

    def edge(a, g_f, h_fb, u_b, bounds, box):  # one free coordinate: _solve_small with f = 1
        r = -(g_f + (h_fb * u_b + 0.0))
        ok = np.abs(a) > _DET_RTOL * np.sqrt(a * a)
        x = (r + 0.0) / np.where(ok, a, 1.0)
        ok &= (x >= bounds[0]) & (x <= bounds[1])
        return np.clip(x[:, None], *box)[:, 0], ok

    start = np.clip(np.zeros((n, 2)), lo, hi)
    best_u0, best_u1 = start[:, 0], start[:, 1]
    best_f = np.full(n, np.inf)

    def consider(u0, u1, ok):
        nonlocal best_u0, best_u1, best_f
        f = q(u0, u1) if ok is None else np.where(ok, q(u0, u1), np.inf)
        better = f < best_f
        best_f = np.where(better, f, best_f)
        best_u0, best_u1 = np.where(better, u0, best_u0), np.where(better, u1, best_u1)

    # the interior: H u = -(g + 0), by Cramer's rule
    r0, r1 = -(g0 + 0.0), -(g1 + 0.0)
    det = h00 * h11 - h01 * h10
    ok = np.abs(det) > _DET_RTOL * (np.sqrt(h00 * h00 + h01 * h01) * np.sqrt(h10 * h10 + h11 * h11))
    safe = np.where(ok, det, 1.0)
    x0 = ((h11 * r0 + (-h01) * r1) + 0.0) / safe
    x1 = (((-h10) * r0 + h00 * r1) + 0.0) / safe
    ok &= (x0 >= in0[0]) & (x0 <= in0[1]) & (x1 >= in1[0]) & (x1 <= in1[1])
    inner = np.clip(np.stack([x0, x1], axis=1), lo, hi)
    consider(inner[:, 0], inner[:, 1], ok)
    # then the faces in the order of _faces(2): (0, 1) (0, 2) (1, 0) (1, 1) (1, 2) (2, 0) (2, 1) (2, 2)
    for u1 in (lo1, hi1):
        u0, ok = edge(h00, g0, h01, u1, in0, (lo[:1], hi[:1]))
        consider(u0, u1, ok)
    for u0 in (lo0, hi0):
        u1, ok = edge(h11, g1, h10, u0, in1, (lo[1:], hi[1:]))
        consider(u0, u1, ok)
        consider(u0, lo1, None)
        consider(u0, hi1, None)
    return np.stack([best_u0, best_u1], axis=1)


def _faces_one_by_one(H, g, lo, hi, slack) -> np.ndarray:
    """The face enumeration one face at a time, in the order of ``_faces``: the best candidate so
    far is replaced only by a strictly smaller q."""
    n, Q = g.shape
    best_u = np.clip(np.zeros((n, Q)), lo, hi)
    best_f = np.full(n, np.inf)
    for pattern in _faces(Q)[0]:  # 0 free, 1 at u_min, 2 at u_max; the all-free pattern first
        free = np.flatnonzero(pattern == 0)
        fixed = np.flatnonzero(pattern != 0)
        u = np.empty((n, Q))
        u[:, fixed] = np.where(pattern[fixed] == 1, lo[fixed], hi[fixed])
        ok = np.ones(n, dtype=bool)
        if free.size:
            # restricted stationary point: H_FF u_F = -(g_F + H_FB u_B)
            rhs = -(g[:, free] + np.einsum("nij,nj->ni", H[:, free][:, :, fixed], u[:, fixed]))
            x, ok = _solve_small(H[:, free][:, :, free], rhs)
            ok &= np.all((x >= lo[free] - slack[free]) & (x <= hi[free] + slack[free]), axis=1)
            u[:, free] = np.clip(x, lo[free], hi[free])
        f = np.where(ok, blended_quadratic_value(H, g, u), np.inf)
        better = f < best_f
        best_f = np.where(better, f, best_f)
        best_u[better] = u[better]
    return best_u


def _box_minimise_1d(h, c, lo, hi, slack) -> np.ndarray:
    """The Q = 1 case of the face enumeration in closed form (the same candidates, values and ties).

    Candidates in enumeration order: the stationary point -c/h (where h != 0 and it lies in
    the box), u_min, u_max; the first with the smallest q(u) = u (h u / 2 + c) wins.
    """
    def q(u):
        return u * (0.5 * (h * u) + c)

    ok = h != 0.0
    x = -c / np.where(ok, h, 1.0)
    ok &= (x >= lo - slack) & (x <= hi + slack)
    inner = np.clip(x, lo, hi)
    f_inner = np.where(ok, q(inner), np.inf)
    f_lo, f_hi = q(np.full_like(c, lo)), q(np.full_like(c, hi))
    u = np.where(f_lo < f_inner, lo, inner)
    return np.where(f_hi < np.minimum(f_inner, f_lo), hi, u)


def _coordinate_descent(H, g, lo, hi, n_sweeps: int = 100, tol: float = 1e-12) -> np.ndarray:
    """Cyclic coordinate descent for Q > 3, started from the clipped (18) point.

    Each step minimises q exactly along one coordinate over [lo_i, hi_i] (the better
    bound when the curvature H_ii <= 0). Stops after n_sweeps or when a sweep moves no
    coordinate by more than tol * (hi - lo).
    """
    u = clip_minimise(H, g, lo, hi)
    Q = g.shape[1]
    for _ in range(n_sweeps):
        moved = 0.0
        for i in range(Q):
            c = g[:, i] + np.einsum("nj,nj->n", H[:, i, :], u) - H[:, i, i] * u[:, i]
            a = H[:, i, i]
            f_lo = 0.5 * a * lo[i] ** 2 + c * lo[i]
            f_hi = 0.5 * a * hi[i] ** 2 + c * hi[i]
            edge = np.where(f_lo <= f_hi, lo[i], hi[i])
            with np.errstate(divide="ignore", invalid="ignore"):
                inner = np.clip(-c / a, lo[i], hi[i])
            new = np.where(a > 0, inner, edge)
            moved = max(moved, float(np.max(np.abs(new - u[:, i]) / (hi[i] - lo[i]), initial=0.0)))
            u[:, i] = new
        if moved <= tol:
            break
    return u


def clip_minimise(H, g, u_min, u_max, rcond: float = 1e-12) -> np.ndarray:
    """(18) u* = -H^-1 g, clipped to the box; -pinv(H) g (relative cutoff rcond) where H is singular.

    H : (n, Q, Q); g : (n, Q). Returns an ndarray of shape (n, Q).
    """
    H = np.asarray(H, dtype=float)
    g = np.asarray(g, dtype=float)
    if g.shape[1] == 1:
        h = H[:, 0, 0]
        ok = np.abs(h) > 0.0
        u = np.where(ok, -g[:, 0] / np.where(ok, h, 1.0), 0.0)[:, None]
    else:
        u = -np.einsum("nij,nj->ni", np.linalg.pinv(H, rcond=rcond), g)
    return np.clip(u, u_min, u_max)
