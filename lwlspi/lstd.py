"""Locally weighted LSTD (13)-(14) for all K local models at once.

    A_k = sum_n w_kn phi_n (phi_n - gamma phibar_n)^T,   b_k = sum_n w_kn phi_n j_n   (Alg. 1, line 6)
    theta_k = A_k^-1 b_k                                                             (14)

A_k splits into a part that never changes, A^phi_k = sum_n w_kn phi_n phi_n^T, and a part
that depends on the current policy through phibar_n = phi(ybar_n, pi(ybar_n)). Both are
one dense matrix product of the (K, N) weight matrix with an (N, M*M) matrix of per-sample
outer products. Of phibar only the columns involving u change between iterations; the
others are accumulated once as well. Terminal transitions have phibar_n = 0.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LSTDAccumulator", "ScaledSystems", "accumulate_einsum", "rank_deficient", "solve_models", "weighted_outer",
           "td_errors", "td_bad_rows"]

_CHUNK = 32768  # rows per outer-product block (bounds the memory of the (N, M*M) product)


def weighted_outer(W, P, Pcols, P_t=None, block=_CHUNK) -> np.ndarray:
    """sum_n W[k, n] P[n, :, None] Pcols[n, None, :] for all k: (K,N), (N,M), (N,C) -> (K, M, C).

    P_t : P.T as a C-contiguous (M, N) array, when the caller keeps one (else made here, a copy
    unless P is column-major). block : rows per block of outer products, each one matrix
    product added to the sum (so the block sets the order of summation: the default is the
    in-memory pass's, whose bytes the committed results are)."""
    K, N = W.shape
    M, C = P.shape[1], Pcols.shape[1]
    out = np.zeros((K, M * C))
    if K == 1:
        # one model: BLAS takes the (1, rows) weights as a matrix-vector product, whose order of
        # summation depends on the layout of the products: keep them sample-major, (rows, M C)
        for s in range(0, N, block):
            e = min(s + block, N)
            out += W[:, s:e] @ (P[s:e, :, None] * Pcols[s:e, None, :]).reshape(e - s, M * C)
        return out.reshape(K, M, C)
    # K > 1: the products are formed feature-major, (M, C, rows): rows of contiguous multiplies,
    # not an inner loop of length C per sample; BLAS takes the transposed view as it is (the
    # matrix product packs its operands, whatever their layout). The same products and the same
    # matrix product as sample-major, so the same bytes (tests/test_lwlspi_parts.py), about a
    # fifth faster.
    P_t = np.ascontiguousarray(P.T) if P_t is None else P_t
    Pcols_t = np.ascontiguousarray(Pcols.T)
    products = np.empty((M, C, min(N, block)))
    for s in range(0, N, block):
        e = min(s + block, N)
        outer = products[:, :, : e - s]
        np.multiply(P_t[:, None, s:e], Pcols_t[None, :, s:e], out=outer)
        out += W[:, s:e] @ outer.reshape(M * C, e - s).T
    return out.reshape(K, M, C)


class LSTDAccumulator:
    """The statistics of (14) with the policy-independent parts computed once.

    W : (K, N) data weights (hat w or w, times the sample weights); Phi : (N, M);
    Phi_next_fixed : (N, M) successor features with the u-columns arbitrary (only the
    y-only columns are used); u_cols : indices of the basis functions involving u;
    live : (N,) 1.0 for a transition with a successor, 0.0 for a terminal one; j : (N,).
    """

    def __init__(self, W, Phi, Phi_next_fixed, u_cols, live, j):
        self.W = np.ascontiguousarray(W)
        self.Phi = np.ascontiguousarray(Phi)
        self.Phi_t = np.ascontiguousarray(Phi.T)  # feature-major, for weighted_outer at every iteration
        self.live = live
        M = Phi.shape[1]
        self.u_cols = np.asarray(u_cols)
        self.y_cols = np.setdiff1d(np.arange(M), self.u_cols)
        # A^phi_k = Phi^T W_k Phi (symmetric, policy independent)
        self.A_phi = weighted_outer(self.W, self.Phi, self.Phi)
        # b_k = Phi^T W_k j  (Alg. 1, line 6)
        self.b = self.W @ (self.Phi * j[:, None])
        # the y-only columns of sum_n w_kn phi_n phibar_n^T never change
        self.A_next = np.zeros_like(self.A_phi)
        fixed = Phi_next_fixed[:, self.y_cols] * live[:, None]
        self.A_next[:, :, self.y_cols] = weighted_outer(self.W, self.Phi, fixed)

    def statistics(self, Phi_next_u, gamma):
        """A_k (K, M, M) and b_k (K, M) for successor features whose u-columns are Phi_next_u (N, C)."""
        self.A_next[:, :, self.u_cols] = weighted_outer(self.W, self.Phi, Phi_next_u * self.live[:, None],
                                                        self.Phi_t)
        return self.A_phi - gamma * self.A_next, self.b


def accumulate_einsum(W, Phi, Phi_next, live, j, gamma):
    """The straightforward formation (reference and benchmark baseline), same result as LSTDAccumulator.

    A_k = einsum over n of w_kn phi_n (phi_n - gamma live_n phibar_n)^T; b_k = Phi^T W_k j.
    """
    D = Phi - gamma * live[:, None] * Phi_next
    A = np.einsum("kn,ni,nj->kij", W, Phi, D, optimize=False)
    b = np.einsum("kn,ni,n->ki", W, Phi, j, optimize=False)
    return A, b


class ScaledSystems:
    """The systems of (14), theta_k = A_k^-1 b_k for all k, Jacobi-scaled, with ridge and min-norm fallback.

    A : (K, M, M); diag_phi : (K, M), the diagonal of the symmetric part A^phi_k = Phi^T W_k Phi,
    which sets the scale S_k = sqrt(diag A^phi_k) (1 where a feature carries no weight).
    The system solved is (S^-1 A_k S^-1 + ridge I) (S theta_k) = S^-1 b_k, i.e. the ridge
    adds ridge * diag(A^phi_k) to A_k (a ridge relative to each feature's weighted energy).

    singular="lstsq": rank-revealing: the singular values of every scaled A_k are computed;
    where the smallest is above rcond * the largest the system is solved by LU, otherwise by
    the minimum-norm SVD solve (singular values below rcond * the largest dropped), so
    exactly dependent features give the minimum-(scaled)-norm theta, stable under rounding.
    singular="solve": LU solve (numpy.linalg.solve); models whose LU solve fails or gives
    non-finite values fall back to the SVD solve.

    What depends on A alone (the scaled systems, which of them are rank deficient and their
    SVD) is computed once, so ``solve`` of several b (evaluation="blended", where A_k =
    A^phi_k at every iteration) gives the bytes of ``solve_models`` for each.
    """

    def __init__(self, A, diag_phi, ridge, rcond, singular="lstsq"):
        M = A.shape[1]
        self.A = A  # what the systems were built from
        d = np.sqrt(diag_phi)
        d = np.where(d > 0, d, 1.0)
        self.inv = inv = 1.0 / d
        As = A * inv[:, :, None] * inv[:, None, :]
        if ridge:
            As = As + ridge * np.eye(M)
        self.As, self.rcond, self.singular = As, rcond, singular
        if singular != "solve":
            # rank-revealing: the singular values decide; LU where the rank is full (same
            # solution, cheaper), the minimum-norm SVD solve where it is not
            self.bad = rank_deficient(As, rcond)
            self.As_good = As[~self.bad]
            self.svd_bad = np.linalg.svd(As[self.bad]) if self.bad.any() else None

    def solve(self, b):
        """theta (K, M) for b (K, M), and the number of models whose system was rank deficient."""
        As, rcond = self.As, self.rcond
        K, M = b.shape
        bs = b * self.inv
        if self.singular == "solve":
            try:
                x = np.linalg.solve(As, bs[:, :, None])[:, :, 0]
                bad = ~np.all(np.isfinite(x), axis=1)
            except np.linalg.LinAlgError:
                x = np.zeros((K, M))
                bad = np.ones(K, dtype=bool)
            svd = np.linalg.svd(As[bad]) if bad.any() else None
        else:
            bad, svd = self.bad, self.svd_bad
            x = np.zeros((K, M))
            if not bad.all():
                x[~bad] = np.linalg.solve(self.As_good, bs[~bad][:, :, None])[:, :, 0]
        n_deficient = 0
        if bad.any():
            x[bad], n_deficient = _svd_solve(svd, bs[bad], rcond)
        return x * self.inv, n_deficient


# A model whose bound on cond_2 is below 1 / (_COND_MARGIN * rcond) has full rank, whatever the
# rounding of the bound and of the singular values (see rank_deficient)
_COND_MARGIN = 4.0


def rank_deficient(As, rcond) -> np.ndarray:
    """Which of the systems (K, M, M) are rank deficient: not all singular values s > rcond * s_max.

    The decision of the singular values, with the SVD computed only for the systems a cheaper
    bound leaves open: cond_2(A) <= ||A||_F ||A^-1||_F (one batched inverse, about a third of
    the SVD's time), so a system whose bound is below 1 / (4 rcond) has full rank. The margin
    of 4 covers the rounding of the inverse (relative error about M eps cond, below 1e-5 there)
    and of the computed singular values (about M eps s_max), so the systems it settles are
    those the SVD calls full rank; the others (or all, if the inverse fails) get the SVD.
    """
    K = As.shape[0]
    undecided = np.ones(K, dtype=bool)
    with np.errstate(all="ignore"):
        try:
            inv = np.linalg.inv(As)
        except np.linalg.LinAlgError:  # an exactly singular LU: the SVD decides all
            inv = None
        if inv is not None:
            bound = np.sqrt(np.einsum("kij,kij->k", As, As) * np.einsum("kij,kij->k", inv, inv))
            undecided = ~(bound < 1.0 / (_COND_MARGIN * rcond))  # NaN bounds stay undecided
    bad = np.zeros(K, dtype=bool)
    if undecided.any():
        s = np.linalg.svd(As[undecided], compute_uv=False)
        bad[undecided] = ~np.all(s > rcond * s[:, :1], axis=1)
    return bad


def solve_models(A, b, diag_phi, ridge, rcond, singular="lstsq"):
    """(14) theta_k = A_k^-1 b_k for all k (see ``ScaledSystems``): theta (K, M), n rank deficient."""
    return ScaledSystems(A, diag_phi, ridge, rcond, singular).solve(b)


def _svd_solve(svd, b, rcond):
    """Minimum-norm solution of A x = b for stacks (K, M, M), (K, M), from svd = numpy.linalg.svd(A)."""
    U, s, Vt = svd
    cut = rcond * s[:, :1]
    keep = s > cut
    s_inv = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
    x = np.einsum("kji,kj->ki", Vt, s_inv * np.einsum("kji,kj->ki", U, b))
    return x, int(np.sum(~keep.all(axis=1)))


def td_errors(theta, Phi, Phi_next, Wt, theta_next, j, live, gamma, theta_at=None) -> np.ndarray:
    """The TD error (6) of the global model (12) under the evaluated policy, per sample (N,).

    theta_next : (N, M), sum_k hat w_k(ybar_n) theta_k, the blended parameters at the successors.
    theta_at : (N, M), Wt @ theta (the same at the data), when the caller has it.
    """
    q = np.einsum("nm,nm->n", Phi, Wt @ theta if theta_at is None else theta_at)
    q_next = np.einsum("nm,nm->n", Phi_next, theta_next)
    return q - (j + gamma * live * q_next)


def td_bad_rows(sq) -> np.ndarray:
    """The samples behind a non-finite TD error: non-finite s delta^2, else (the sum overflowed)
    those within a factor 1e3 of the largest."""
    bad = ~np.isfinite(sq)
    return bad if bad.any() else sq >= 1e-3 * np.max(sq)
