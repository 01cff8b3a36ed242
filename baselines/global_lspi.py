"""Global LSPI baseline: one linear model over fixed features, quadratic in the command.

The local-versus-global comparison the paper argues (Sec. III-A.3) but never measures.
One global Q model (5) over the features

    psi(y, u) = g(y) (x) q(u),      q(u) = (1, u_1 .. u_Q, u_i u_j for i <= j)

where g(y) is a fixed basis in the observation (normalised Gaussian RBFs on a regular grid
over the data range, optionally followed by the monomials of y up to degree 2) and (x) is
the Kronecker product. The model stays quadratic in u, so the greedy policy (10) is the
minimiser of a quadratic over the box, exactly as LWLSPI's (18): lwlspi's box minimiser
is reused. Policy evaluation is plain LSTD-Q (9) with the successor features
psi(ybar_n, pi(ybar_n)); a terminal transition has no successor term.

    model = GlobalLSPI(gamma=0.85, u_min=-5, u_max=5, n_centres=15)
    model.fit(y, u, y_next, j, terminal)   # -> self: theta_, n_iter_, converged_, history_
    model.policy(y)                        # (n, R) -> (n, Q), inside [u_min, u_max]

Grid: ``n_centres`` per observation dimension (an int or one per dimension), placed by
``numpy.linspace`` between the smallest and largest value of that dimension over y and
y_next; widths sigma_r = ``width`` x the grid spacing of dimension r. Grid points whose
total normalised weight over the data is below ``min_support`` are dropped (a regular
grid over a 3-d range has many empty cells); a ``min_support`` that would drop every grid
point is refused (ValueError: no RBF feature would be left, and the policy would be
constant). Nothing is fitted to the data beyond this layout (no k-means, no adaptation).

Bad input is refused before any work: a NaN or inf in y, u, y_next or j (DataValueError,
naming the array and the row: one NaN would make the grid range NaN), terminal flags other
than bool or 0/1, no transitions, command bounds that are not both finite, data so large
that the features overflow float64 (DataValueError: rescale them), and a NaN or inf
observation for ``policy`` and ``q_value`` (whose answer would not be inside the box).
"""

from __future__ import annotations

import numbers
import time

import numpy as np

from baselines._checks import (
    broadcast_bounds,
    check_commands,
    check_observations,
    fit_arrays,
)
from lwlspi import DataValueError, NotFittedError
from lwlspi.estimator import Params
from lwlspi.improvement import box_minimise, clip_minimise
from lwlspi.weights import ROW_TILE, normalised_weights, tail_start

__all__ = ["GlobalLSPI", "u_quadratic", "y_monomials"]


# ---------------------------------------------------------------------------------------
# features
# ---------------------------------------------------------------------------------------


def u_quadratic(u) -> np.ndarray:
    """q(u) = (1, u, u_i u_j for i <= j): (n, Q) -> (n, 1 + Q + Q(Q+1)/2)."""
    n, Q = u.shape
    i, j = np.triu_indices(Q)
    return np.concatenate([np.ones((n, 1)), u, u[:, i] * u[:, j]], axis=1)


def y_monomials(y, degree: int) -> np.ndarray:
    """The monomials of y of degree 1 .. degree (degree 0, 1 or 2): (n, R) -> (n, F)."""
    cols = []
    if degree >= 1:
        cols.append(y)
    if degree >= 2:
        i, j = np.triu_indices(y.shape[1])
        cols.append(y[:, i] * y[:, j])
    return np.concatenate(cols, axis=1) if cols else np.zeros((y.shape[0], 0))


def _kron_rows(G, U) -> np.ndarray:
    """Row-wise Kronecker product: (n, A), (n, B) -> (n, A*B), column a*B + b = G[:, a] U[:, b]."""
    return (G[:, :, None] * U[:, None, :]).reshape(G.shape[0], -1)


# The columns of a product are tiled as its rows (lwlspi.weights.ROW_TILE): a column of a full
# tile has the same bytes wherever the tile is, those of the last, partial tile other bytes
COL_TILE = ROW_TILE


def _policy_columns(F: int, B: int) -> np.ndarray:
    """The columns of Psibar that depend on the policy: a*B + b for b >= 1 (q(u) without its 1)."""
    return np.flatnonzero(np.arange(F) % B != 0)


def _update_columns(C, Psi_t, Psi_next, cols) -> None:
    """Columns `cols` of C = Psi_t @ Psi_next written in place, with the bytes of the whole product:
    the rule of ``lwlspi.weights.product_rows``, for columns. Those before the last columns'
    product (``tail_start``) in one product of a multiple of COL_TILE columns (padded with a
    repeated column); the last columns in a product of their own, which ends in the same partial
    tile as the whole product."""
    tail = tail_start(C.shape[1], COL_TILE)
    inner = cols[cols < tail]
    if inner.size:
        sel = np.concatenate([inner, np.repeat(inner[:1], (-inner.size) % COL_TILE)])
        C[:, inner] = (Psi_t @ Psi_next[:, sel])[:, : inner.size]
    if np.any(cols >= tail):
        C[:, tail:] = Psi_t @ Psi_next[:, tail:]


# ---------------------------------------------------------------------------------------
# the estimator
# ---------------------------------------------------------------------------------------


class GlobalLSPI(Params):
    """LSPI with one global model psi(y, u) = g(y) (x) q(u), quadratic in u.

    Parameters
    ----------
    gamma : float in [0, 1)
        Discount factor per sample.
    u_min, u_max : float or array of shape (Q,)
        Command bounds.
    n_centres : int >= 0 or sequence of R ints
        RBF grid points per observation dimension (0: no RBF block).
    width : float > 0
        RBF standard deviation in units of the grid spacing.
    poly_degree : {0, 1, 2}
        Monomials of y appended to the RBF block (with no RBF block, a constant is used).
    min_support : float >= 0
        Grid points with a total normalised weight over the data below this are dropped (at
        least one must stay: ValueError otherwise).
    max_iter, tol : policy-iteration limit and relative-change tolerance (as LWLSPI).
    ridge : float >= 0
        Relative ridge: ridge * diag(Psi^T Psi) is added to A.
    policy_improvement : {"box", "clip"}
        As LWLSPI: exact box minimiser, or the stationary point clipped.
    """

    def __init__(self, gamma=0.85, u_min=-1.0, u_max=1.0, n_centres=15, width=1.0,
                 poly_degree=0, min_support=0.5, max_iter=20, tol=1e-6, ridge=1e-8,
                 policy_improvement="box"):
        self.gamma = gamma
        self.u_min = u_min
        self.u_max = u_max
        self.n_centres = n_centres
        self.width = width
        self.poly_degree = poly_degree
        self.min_support = min_support
        self.max_iter = max_iter
        self.tol = tol
        self.ridge = ridge
        self.policy_improvement = policy_improvement

    # -- validation --------------------------------------------------------------------

    def _validate(self, R, Q):
        def real(name, lo, hi, lo_open=False, hi_open=False):
            v = getattr(self, name)
            ok = isinstance(v, numbers.Real) and not isinstance(v, bool) and np.isfinite(v)
            ok = ok and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
            if not ok:
                raise ValueError(f"{name} must be in {'(' if lo_open else '['}{lo}, {hi}"
                                 f"{')' if hi_open else ']'}, got {v!r}")

        real("gamma", 0, 1, hi_open=True)
        real("width", 0, np.inf, lo_open=True, hi_open=True)
        real("min_support", 0, np.inf, hi_open=True)
        real("tol", 0, np.inf, hi_open=True)
        real("ridge", 0, np.inf, hi_open=True)
        if not (isinstance(self.max_iter, numbers.Integral) and not isinstance(self.max_iter, (bool, np.bool_))
                and self.max_iter >= 1):
            raise ValueError(f"max_iter must be an integer >= 1 (not a bool), got {self.max_iter!r}; fix: "
                             f"pass an int such as 20")
        if self.poly_degree not in (0, 1, 2):
            raise ValueError(f"poly_degree must be 0, 1 or 2, got {self.poly_degree!r}")
        if self.policy_improvement not in ("box", "clip"):
            raise ValueError(f"policy_improvement must be 'box' or 'clip', got {self.policy_improvement!r}")
        n_given = np.asarray(self.n_centres)
        if n_given.dtype.kind not in "iuf" or n_given.ndim > 1 \
                or (n_given.ndim == 1 and n_given.shape[0] != R):
            count = f" ({n_given.shape[0]} values for R = {R})" if n_given.ndim == 1 else ""
            raise ValueError(f"n_centres must be one integer >= 0 or {R} integers >= 1 (one per "
                             f"observation dimension of y), got {self.n_centres!r}{count}")
        n_c = np.broadcast_to(n_given, (R,))
        if not np.all((n_c == np.round(n_c)) & (n_c >= 0)) or (np.any(n_c == 0) and np.any(n_c > 0)):
            raise ValueError(f"n_centres must be one integer >= 0 or {R} integers >= 1, got {self.n_centres!r}")
        if np.all(n_c == 0) and self.poly_degree == 0:
            raise ValueError("n_centres=0 needs poly_degree 1 or 2 (otherwise there is no feature of y)")
        u_min, u_max = broadcast_bounds(self.u_min, self.u_max, Q)
        if np.any(u_min >= u_max) or not (np.all(np.isfinite(u_min)) and np.all(np.isfinite(u_max))):
            raise ValueError(f"u_min must be < u_max and both finite, got {u_min} and {u_max} (the greedy "
                             f"command is the minimiser over that box); fix: pass the finite command bounds")
        return n_c.astype(int), u_min, u_max

    _PARAMS = ("gamma", "u_min", "u_max", "n_centres", "width", "poly_degree", "min_support",
               "max_iter", "tol", "ridge", "policy_improvement")

    def check_params(self, n_obs: int, n_act: int) -> GlobalLSPI:
        """Validate the hyper-parameters for data with n_obs observation and n_act action
        dimensions, as `fit` does first (ValueError naming the bad value); returns self."""
        self._validate(int(n_obs), int(n_act))
        return self

    # -- features ----------------------------------------------------------------------

    def _layout(self, y_all, n_c):
        """Grid centres (C, R) and inverse variances (R,) over the range of the data."""
        lo, hi = y_all.min(axis=0), y_all.max(axis=0)
        axes = [np.linspace(a, b, n) for a, b, n in zip(lo, hi, n_c, strict=True)]
        spacing = np.where(n_c > 1, (hi - lo) / np.maximum(n_c - 1, 1), np.maximum(hi - lo, 1.0))
        spacing = np.where(spacing > 0, spacing, 1.0)
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, y_all.shape[1])
        return centres, 1.0 / (self.width * spacing) ** 2

    def features_y(self, y) -> np.ndarray:
        """g(y): (n, R) -> (n, F_y), the fitted y basis."""
        blocks = []
        if self.centres_.shape[0]:
            blocks.append(normalised_weights(y, self.centres_, self.inv_sigma2_))
        else:
            blocks.append(np.ones((y.shape[0], 1)))
        blocks.append(y_monomials(y, self.poly_degree))
        return np.concatenate(blocks, axis=1)

    # -- fit ---------------------------------------------------------------------------

    def fit(self, y, u, y_next, j, terminal=None):
        """LSPI on transitions. y (N, R), u (N, Q), y_next (N, R), j (N,), terminal (N,) bool
        (or 0/1), all finite (DataValueError naming the array and the row otherwise).

        Returns self; theta_ (F_y, F_u), n_iter_, converged_, history_ (per iteration:
        theta, relative_change, td_rms, seconds).
        """
        y, u, y_next, j = fit_arrays(y, u, y_next, j, terminal)  # one NaN would make the grid range, and every centre, NaN
        N, R = y.shape
        Q = u.shape[1]
        live = np.ones(N) if terminal is None else (~np.asarray(terminal, dtype=bool)).astype(float)
        n_c, self.u_min_, self.u_max_ = self._validate(R, Q)
        self.n_obs_, self.n_act_ = R, Q

        # data too large for float64: named by _check_features (DataValueError), not warned of first
        with np.errstate(over="ignore", invalid="ignore"):
            # ---- fixed layout: grid over the data range, empty grid points dropped
            if n_c[0] > 0:
                centres, inv_sigma2 = self._layout(np.concatenate([y, y_next]), n_c)
                weights = normalised_weights(y, centres, inv_sigma2)
                _check_features("the RBF weights of y", weights, y, u, j)
                support = weights.sum(axis=0)
                if not np.any(support >= self.min_support):
                    raise ValueError(
                        f"min_support={self.min_support!r} drops every one of the {centres.shape[0]} grid points "
                        f"(the largest total normalised weight of a grid point over the {N} samples is "
                        f"{support.max():.4g}), which would leave no RBF feature and a constant policy: lower "
                        f"min_support below that, or use fewer n_centres")
                centres = centres[support >= self.min_support]
            else:
                centres, inv_sigma2 = np.zeros((0, R)), np.ones(R)
            self.centres_, self.inv_sigma2_ = centres, inv_sigma2

            # ---- policy-independent statistics
            G, G_next = self.features_y(y), self.features_y(y_next)
            Psi = _kron_rows(G, u_quadratic(u))  # (N, F)
            F = Psi.shape[1]
            A_phi = Psi.T @ Psi
            b = Psi.T @ j  # (9) b = Psi^T j
            _check_features("the LSTD statistics Psi^T Psi, Psi^T j", np.column_stack([A_phi, b]), y, u, j)
        scale = np.sqrt(np.diag(A_phi))
        scale = np.where(scale > 0, scale, 1.0)

        u_next = np.clip(np.zeros((N, Q)), self.u_min_, self.u_max_)  # pi_0 = 0
        history, theta_old, converged = [], None, False
        cross = None  # Psi^T Psibar; the columns of q(u)'s constant term never change
        moving = _policy_columns(F, Psi.shape[1] // G.shape[1])
        for it in range(1, self.max_iter + 1):
            t0 = time.perf_counter()
            Psi_next = _kron_rows(G_next, u_quadratic(u_next)) * live[:, None]
            if cross is None:
                cross = Psi.T @ Psi_next
            else:
                _update_columns(cross, Psi.T, Psi_next, moving)
            A = A_phi - self.gamma * cross  # (9) A = Psi^T (Psi - gamma Psibar)
            theta = _solve_scaled(A, b, scale, self.ridge)
            rel = np.inf if theta_old is None else float(
                np.linalg.norm(theta - theta_old) / max(np.linalg.norm(theta_old), 1e-300))
            delta = Psi @ theta - (j + self.gamma * Psi_next @ theta)  # (6) on the data
            converged = rel < self.tol
            theta_mat = theta.reshape(G.shape[1], -1)
            if not converged and it < self.max_iter:
                u_next = self._greedy(theta_mat, G_next)  # (10)
            history.append({"iteration": it, "theta": theta_mat, "relative_change": rel,
                            "td_rms": float(np.sqrt(np.mean(delta**2))),
                            "seconds": time.perf_counter() - t0})
            theta_old = theta
            if converged:
                break
        self.theta_ = history[-1]["theta"]
        self.n_iter_ = len(history)
        self.converged_ = converged
        self.history_ = history
        self.n_features_ = F
        return self

    # -- policy ------------------------------------------------------------------------

    def _greedy(self, theta_mat, G):
        """(10) argmin_u over the box of q(u)-coefficients G theta: H u + g = 0 on the faces."""
        Q = self.n_act_
        c = G @ theta_mat  # (n, 1 + Q + Q(Q+1)/2): constant, linear, quadratic coefficients
        g = c[:, 1 : 1 + Q]
        i, k = np.triu_indices(Q)
        H = np.zeros((G.shape[0], Q, Q))
        quad = c[:, 1 + Q :]
        H[:, i, k] += quad
        H[:, k, i] += quad  # the diagonal gets 2 c_ii, off-diagonals c_ik: the Hessian of q
        if self.policy_improvement == "box":
            return box_minimise(H, g, self.u_min_, self.u_max_)
        return clip_minimise(H, g, self.u_min_, self.u_max_)

    def _check(self, y):
        if not hasattr(self, "theta_"):
            raise NotFittedError("This GlobalLSPI instance is not fitted yet: call fit(y, u, y_next, j)")
        return check_observations("y", y, self.n_obs_)

    def policy(self, y) -> np.ndarray:
        """The learnt policy: (n, R) -> (n, Q), inside [u_min, u_max] (y finite: DataValueError
        for a NaN or inf)."""
        y = self._check(y)
        return self._greedy(self.theta_, self.features_y(y))

    def policy_at(self, i: int):
        """The greedy policy of iteration i (1 .. n_iter_) as a callable y -> u."""
        if not hasattr(self, "theta_"):
            raise NotFittedError("This GlobalLSPI instance is not fitted yet: call fit(y, u, y_next, j)")
        if not 1 <= i <= self.n_iter_:
            raise ValueError(f"i must be in [1, {self.n_iter_}], got {i!r}")
        theta = self.history_[i - 1]["theta"]
        return lambda y: self._greedy(theta, self.features_y(self._check(y)))

    def q_value(self, y, u) -> np.ndarray:
        """(5) Q(y, u) = theta . psi(y, u): (n, R), (n, Q) -> (n,)."""
        y = self._check(y)
        u = check_commands(u, y.shape[0], self.n_act_)
        return _kron_rows(self.features_y(y), u_quadratic(u)) @ self.theta_.ravel()


def _check_features(what: str, arr, y, u, j) -> None:
    """DataValueError when `arr` (computed from finite data) is not finite: the data are too large
    for float64 arithmetic (the RBF distances or the products overflow), not too sparse."""
    if np.all(np.isfinite(arr)):
        return
    r = int(np.argwhere(~np.isfinite(arr))[0][0])
    raise DataValueError(
        f"{what} are not finite (first at row {r}) for data as large as |y| {np.abs(y).max():.3g}, |u| "
        f"{np.abs(u).max():.3g}, |j| {np.abs(j).max():.3g}: the features overflow float64; fix: rescale "
        f"y and y_next (and u, j) to a moderate range, e.g. unit scale, before fit")


def _solve_scaled(A, b, scale, ridge) -> np.ndarray:
    """(9) theta = A^-1 b on the Jacobi-scaled system, with a relative ridge; lstsq if singular."""
    As = A / scale[:, None] / scale[None, :]
    if ridge:
        As = As + ridge * np.eye(A.shape[0])
    bs = b / scale
    try:
        x = np.linalg.solve(As, bs)
        if not np.all(np.isfinite(x)):
            raise np.linalg.LinAlgError
    except np.linalg.LinAlgError:
        x = np.linalg.lstsq(As, bs, rcond=1e-10)[0]
    return x / scale
