"""The quadratic basis (15) and the derivatives (17) of the appendix.

Ordering of the basis: with ``z = (y, u, 1)`` of length ``d + 1`` (``d = R + Q``),
``phi = UT[z z^T]`` lists the upper triangle row by row (``numpy.triu_indices``
order), so ``phi[0] = y_1^2``, ``phi[1] = y_1 y_2``, ..., ``phi[M-1] = 1``. This is
the ordering of the matrix Theta in eq. (22).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["n_features", "quadratic_features", "local_derivatives", "theta_matrices"]


def n_features(n_obs: int, n_act: int) -> int:
    """M = (d + 1)(d + 2) / 2 with d = R + Q, the length of the basis (15)."""
    d = n_obs + n_act
    return (d + 1) * (d + 2) // 2


@lru_cache(maxsize=64)
def _pairs(d: int) -> tuple[np.ndarray, np.ndarray]:
    """The upper-triangle index pairs (i, j) of a (d+1, d+1) matrix, row by row (read-only,
    computed once per d: numpy.triu_indices is Python-level work that holds the GIL)."""
    i, j = np.triu_indices(d + 1)
    i.flags.writeable = j.flags.writeable = False
    return i, j


def quadratic_features(y, u) -> np.ndarray:
    """(15) phi(y, u) = UT[(y, u, 1)(y, u, 1)^T].

    y : ndarray of shape (n, R); u : ndarray of shape (n, Q).
    Returns an ndarray of shape (n, M), M = (R+Q+1)(R+Q+2)/2.
    """
    y = np.asarray(y, dtype=float)
    u = np.asarray(u, dtype=float)
    if y.ndim != 2 or u.ndim != 2 or y.shape[0] != u.shape[0]:
        from ._errors import DimensionError

        raise DimensionError(
            f"quadratic_features expects y of shape (n, R) and u of shape (n, Q) with the same n, "
            f"got y {y.shape} and u {u.shape}"
        )
    n, R, d = y.shape[0], y.shape[1], y.shape[1] + u.shape[1]
    zt = np.empty((d + 1, n))  # z^T: each factor a contiguous row
    zt[:R], zt[R:d], zt[d] = y.T, u.T, 1.0
    out = np.empty(((d + 1) * (d + 2) // 2, n))
    start = 0
    for a in range(d + 1):  # row a of the upper triangle: z_a z_b for b = a..d, one product each
        np.multiply(zt[a], zt[a:], out=out[start : start + d + 1 - a])
        start += d + 1 - a
    return out.T  # (n, M), column-major: the layout (and so the BLAS sums) of z[:, i] * z[:, j]


def u_columns(n_obs: int, n_act: int) -> np.ndarray:
    """Indices of the basis functions that involve u (the rest depend on y only)."""
    i, j = _pairs(n_obs + n_act)
    in_u = lambda a: (a >= n_obs) & (a < n_obs + n_act)  # noqa: E731
    return np.flatnonzero(in_u(i) | in_u(j))


def theta_matrices(theta) -> np.ndarray:
    """(22) the symmetric matrices Theta_k, so that theta_k . phi = z^T Theta_k z.

    theta : ndarray of shape (K, M). Returns an ndarray of shape (K, d+1, d+1).
    """
    theta = np.asarray(theta, dtype=float)
    K, M = theta.shape
    d = int(round((np.sqrt(8 * M + 1) - 3) / 2))
    i, j = _pairs(d)
    Theta = np.zeros((K, d + 1, d + 1))
    half = np.where(i == j, 1.0, 0.5)
    Theta[:, i, j] = theta * half
    Theta[:, j, i] = theta * half
    return Theta


def local_derivatives(theta, n_obs: int, n_act: int):
    """(31) L^u_k, L^y_k, l^1_k with grad_u theta_k . phi(y, u) = L^y_k y + L^u_k u + l^1_k  (17).

    theta : ndarray of shape (K, M).
    Returns L_u of shape (K, Q, Q) (symmetric: the u-Hessian of the local model),
    L_y of shape (K, Q, R) and l_1 of shape (K, Q).
    """
    theta = np.asarray(theta, dtype=float)
    if theta.ndim != 2 or theta.shape[1] != n_features(n_obs, n_act):
        raise ValueError(f"theta must have shape (K, {n_features(n_obs, n_act)}) for n_obs={n_obs} and "
                         f"n_act={n_act} (the M of (15)), got shape {theta.shape}: pass the model's "
                         f"theta_ with its n_obs_ and n_act_")
    Theta = theta_matrices(theta)
    R, Q = n_obs, n_act
    u = slice(R, R + Q)
    L_y = 2.0 * Theta[:, u, :R]  # Theta_12 e_i + Theta_21^T e_i = 2 Theta_21 (Theta symmetric)
    L_u = 2.0 * Theta[:, u, u]  # 2 Theta_22^T e_i
    l_1 = 2.0 * Theta[:, u, R + Q]  # Theta_23 + Theta_32^T
    return L_u, L_y, l_1
