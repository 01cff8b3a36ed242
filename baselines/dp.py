"""The "limit" baseline: finite-horizon dynamic programming with the known model.

A controller that knows the dynamics ``system.step`` and the cost ``system.cost``
and optimises the evaluation metric itself: the undiscounted sum of ``j * dt``
over the test horizon (10 s for the pendulum, 3 s for a door). It is computed by
backward value iteration on a grid over the true state,

    V_T(x) = 0
    V_t(x) = min_{u in U} [ c(x, u) + gamma^h V_{t+h}(f^h(x, u)) ],   t = T-h, ..., 0

where ``f^h`` is ``h`` sample periods with the command held (``hold = h``, 1 by
default), ``c`` the cost accumulated over them, ``U`` a finite action set and
``V_{t+h}`` is read between grid nodes by multilinear interpolation (periodic on
an angle axis, clamped at the edges of a bounded axis, nearest value on a
discrete axis such as the obstacle door's jam flag). The controller re-solves
the one-step look-ahead at the actual state at run time,

    u_t = argmin_{u in U} [ c(x_t, u) + gamma^h V_{t+h}(f^h(x_t, u)) ],

so it is a time-varying feedback policy of the true state (the doors' learner
only sees the handle, the limit sees ``(q, qdot)``).

Everything is vectorised: the grid transitions are simulated once, the
interpolation is stored as a sparse matrix ``P`` of shape (N*A, N), and each
backup is one sparse product, one add and one minimum over the actions. Both run
in blocks of ``BLOCK_ROWS`` (node, action) pairs (rows of ``P``), so that a block's
arrays stay in cache; every number is the same as without blocks.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = [
    "Axis",
    "FiniteHorizonDP",
    "NotSolvedError",
    "box_actions",
    "check_limit",
    "limit_metrics",
    "limits_together",
    "solve_together",
    "DPController",
    "LimitTask",
    "TASKS",
    "door_success_terminal_cost",
]


class NotSolvedError(RuntimeError):
    """The value function is used before ``solve()``."""


def _whole(value) -> int | None:
    """value as an int when it is a whole number (an int, or a float without a fraction; not a
    bool, a string, NaN or inf), else None."""
    if isinstance(value, (bool, np.bool_, str, bytes)):
        return None
    try:
        k = int(value)
    except (TypeError, ValueError, OverflowError):
        return None
    return k if k == value else None


def _int_or_as_given(n):
    """n as an int when whole, else unchanged (for Axis._check to refuse, not silently truncate)."""
    k = _whole(n)
    return n if k is None else k


# ----------------------------------------------------------------------------
# Grid axes
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Axis:
    """One axis of the state grid, one per state dimension.

    A continuous axis has ``n`` nodes from ``lo`` to ``hi`` (both included) and
    is interpolated linearly, clamped at the ends; a periodic one has ``n``
    nodes ``lo + i (hi - lo) / n`` and wraps with period ``hi - lo``. A discrete
    axis (``values`` given) takes the nearest of a few values and is never
    interpolated (a mode flag).
    """

    lo: float = 0.0
    hi: float = 1.0
    n: int = 2
    periodic: bool = False
    values: tuple[float, ...] | None = None

    @classmethod
    def linear(cls, lo: float, hi: float, n: int) -> Axis:
        return cls(float(lo), float(hi), _int_or_as_given(n), False, None)

    @classmethod
    def angle(cls, n: int, lo: float = -np.pi, hi: float = np.pi) -> Axis:
        return cls(float(lo), float(hi), _int_or_as_given(n), True, None)

    @classmethod
    def discrete(cls, values) -> Axis:
        values = tuple(float(v) for v in values)
        if not values:
            raise ValueError("Axis.discrete needs at least one value, got none; fix: pass the values "
                             "the state takes, e.g. Axis.discrete([0.0, 1.0]) for a flag")
        return cls(min(values), max(values), len(values), False, values)

    @property
    def size(self) -> int:
        return len(self.values) if self.values is not None else self.n

    @property
    def nodes(self) -> np.ndarray:
        if self.values is not None:
            return np.asarray(self.values, dtype=float)
        if self.periodic:
            return self.lo + (self.hi - self.lo) * np.arange(self.n) / self.n
        return np.linspace(self.lo, self.hi, self.n)

    def _check(self, i: int) -> None:
        if self.values is not None:
            if not self.values:
                raise ValueError(f"axis {i}: a discrete axis needs at least one value, got none; fix: "
                                 f"pass the values the state takes, e.g. Axis.discrete([0.0, 1.0])")
            if not np.all(np.isfinite(self.values)):
                raise ValueError(f"axis {i}: discrete values must be finite, got {self.values} (a NaN "
                                 f"value makes every value NaN); fix: pass the finite values the state takes")
            if len(set(self.values)) != len(self.values):
                raise ValueError(f"axis {i}: discrete values must be distinct, got {self.values}")
            return
        if not self.hi > self.lo:
            raise ValueError(f"axis {i}: need hi > lo, got lo={self.lo}, hi={self.hi}")
        if not (np.isfinite(self.lo) and np.isfinite(self.hi)):
            raise ValueError(f"axis {i}: lo and hi must be finite, got lo={self.lo}, hi={self.hi} (an "
                             f"infinite end makes every node and value NaN); fix: bound the axis by the "
                             f"range the runs reach (the ends clamp), e.g. Axis.linear(-8, 8, n)")
        if _whole(self.n) is None:
            raise ValueError(f"axis {i}: n must be a whole number of nodes, got {self.n!r}; fix: pass "
                             f"an int, e.g. Axis.linear(lo, hi, 51)")
        if self.n < (3 if self.periodic else 2):
            raise ValueError(f"axis {i}: too few nodes, got n={self.n} (need >= 3 periodic, >= 2 linear)")

    def _locate(self, x: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Node indices and interpolation weights of points x (M,) on this axis."""
        if self.values is not None:
            v = np.asarray(self.values)
            idx = np.abs(x[:, None] - v[None, :]).argmin(axis=1)
            return [idx], [np.ones_like(x)]
        if self.periodic:
            h = (self.hi - self.lo) / self.n
            s = np.mod(x - self.lo, self.hi - self.lo) / h
            i0 = np.floor(s).astype(np.int64)
            f = s - i0
            i0 = np.mod(i0, self.n)  # s == n after rounding
            return [i0, np.mod(i0 + 1, self.n)], [1.0 - f, f]
        h = (self.hi - self.lo) / (self.n - 1)
        s = (np.clip(x, self.lo, self.hi) - self.lo) / h
        i0 = np.minimum(np.floor(s).astype(np.int64), self.n - 2)
        f = s - i0
        return [i0, i0 + 1], [1.0 - f, f]


def _interpolation_matrix(axes: tuple[Axis, ...], X: np.ndarray) -> sp.csr_matrix:
    """P of shape (M, N): (P @ V)[m] is the multilinear interpolant of V at X[m].

    X : ndarray of shape (M, P); V is flat over the grid in C order of ``axes``.
    Each row has prod_i (2 if axis i is continuous else 1) entries summing to 1.
    """
    M = X.shape[0]
    sizes = [a.size for a in axes]
    strides = np.cumprod([1, *sizes[::-1]])[:-1][::-1]
    located = [a._locate(X[:, i]) for i, a in enumerate(axes)]
    cols, weights = [], []
    for corner in itertools.product(*[range(len(idx)) for idx, _ in located]):
        col = np.zeros(M, dtype=np.int64)
        w = np.ones(M)
        for i, c in enumerate(corner):
            col += strides[i] * located[i][0][c]
            w = w * located[i][1][c]
        cols.append(col)
        weights.append(w)
    k = len(cols)
    indices = np.stack(cols, axis=1).reshape(-1)
    data = np.stack(weights, axis=1).reshape(-1)
    indptr = np.arange(0, M * k + 1, k, dtype=np.int64)
    N = int(np.prod(sizes))
    index_dtype = np.int32 if max(M * k, N) < 2**31 - 1 else np.int64
    return sp.csr_matrix(
        (data, indices.astype(index_dtype), indptr.astype(index_dtype)), shape=(M, N)
    )


def _terminal_values(terminal_cost, X: np.ndarray) -> np.ndarray:
    """terminal_cost(X) as the finite V_T of the N grid nodes X, else ValueError."""
    N = X.shape[0]
    v = np.asarray(terminal_cost(X), dtype=float)
    if v.size != N:
        raise ValueError(f"terminal_cost must return one value per state, shape ({N},) for the {N} grid "
                         f"nodes, got shape {v.shape}; fix: return an array of x.shape[0] values")
    v = v.reshape(N)
    if not np.all(np.isfinite(v)):
        i = int(np.flatnonzero(~np.isfinite(v))[0])
        raise ValueError(f"terminal_cost must be finite, got {v[i]} at grid node {i} (state {X[i]}; it "
                         f"would make the values NaN); fix: return finite costs (a large weight, not inf)")
    return v


# (node, action) pairs per block of the grid simulation and of a backup: the block's
# temporaries stay in cache (the results are the same for any block size)
BLOCK_ROWS = 1 << 16


ACTION_SLACK = 1e-9  # relative to the box width: rounding, not a wider command


def _check_actions_in_box(U: np.ndarray, system) -> None:
    """Refuse an action set outside the system's [u_min, u_max] (the rollout applies the
    commands as given, so a wider set would buy a better-than-possible "limit")."""
    if not np.all(np.isfinite(U)):
        row = int(np.flatnonzero(~np.all(np.isfinite(U), axis=1))[0])
        raise ValueError(f"actions must be finite, got {U[row]} in row {row}")
    Q = U.shape[1]
    lo = np.broadcast_to(np.asarray(system.u_min, dtype=float), (Q,))
    hi = np.broadcast_to(np.asarray(getattr(system, "u_max", np.inf), dtype=float), (Q,))
    slack = ACTION_SLACK * np.where(np.isfinite(hi - lo), hi - lo, 0.0)
    outside = (U < lo - slack) | (U > hi + slack)
    if np.any(outside):
        row = int(np.flatnonzero(outside.any(axis=1))[0])
        raise ValueError(
            f"actions must lie inside the system's command box, u_min = {lo} to u_max = {hi} "
            f"(the rollout applies them as given: a wider set gives a better-than-possible "
            f"limit), got actions from {U.min(axis=0)} to {U.max(axis=0)} (first outside: row "
            f"{row}, {U[row]}); fix: box_actions(system.u_min, system.u_max, n)")


def box_actions(u_min, u_max, n: int) -> np.ndarray:
    """A full grid of n values per action dimension over the box, corners included.

    Returns ndarray of shape (n ** Q, Q).
    """
    u_min = np.atleast_1d(np.asarray(u_min, dtype=float))
    u_max = np.atleast_1d(np.asarray(u_max, dtype=float))
    k = _whole(n)
    if k is None or k < 2:
        raise ValueError(f"need n >= 2 actions per dimension (to include the bounds), a whole number, "
                         f"got {n!r}; fix: pass an int n >= 2, e.g. box_actions(u_min, u_max, 11)")
    n = k
    if u_min.shape != u_max.shape or u_min.ndim != 1:
        raise ValueError(f"u_min and u_max must have one bound per action dimension each, got shapes "
                         f"{u_min.shape} and {u_max.shape}; fix: pass bounds of the same length "
                         f"(system.u_min, system.u_max)")
    if not (np.all(np.isfinite(u_min)) and np.all(np.isfinite(u_max))):
        raise ValueError(f"u_min and u_max must be finite, got {u_min} and {u_max}; fix: pass the "
                         f"system's command box (system.u_min, system.u_max)")
    grids = [np.linspace(lo, hi, n) for lo, hi in zip(u_min, u_max, strict=True)]
    mesh = np.meshgrid(*grids, indexing="ij")
    return np.stack([m.reshape(-1) for m in mesh], axis=1)


# ----------------------------------------------------------------------------
# The dynamic programme
# ----------------------------------------------------------------------------


def _discount(value) -> float:
    """gamma per sample period as a float in (0, 1], else ValueError naming the value and the fix."""
    number = value
    if isinstance(number, (bool, np.bool_, str, bytes)) or not isinstance(number, (int, float, np.number)):
        number = float("nan")
    if not 0.0 < float(number) <= 1.0:
        raise ValueError(f"discount must be in (0, 1], got {value!r}; fix: pass gamma per "
                         f"sample period as a number (1.0 = the undiscounted metric)")
    return float(number)


class FiniteHorizonDP:
    """Finite-horizon backward value iteration on a state grid, with a known model.

    Parameters
    ----------
    system : object with ``step(x, u)``, ``cost(x, u)``, ``dt``, ``n_state`` and
        optionally ``observe(x)`` (the ``sims`` contract).
    horizon : int, the number of sample periods T (pendulum 400, door 600).
    axes : sequence of ``Axis``, one per state dimension, in state order.
    actions : ndarray of shape (A, Q), the finite action set, inside the system's
        ``[u_min, u_max]`` (up to a relative 1e-9 of the box for rounding; ValueError
        otherwise: the rollout applies the commands as given).
    discount : float in (0, 1], gamma per sample period (1 = the metric itself).
    hold : int, sample periods per decision (the command is held); must divide T.
    terminal_cost : optional callable x (n, P) -> (n,), V_T (default 0). Not part of
        the metric; used to ask for a terminal condition (e.g. a door at rest, open).

    Attributes after ``solve()``
    ----------------------------
    V_ : ndarray of shape (T/hold + 1, N), the value at the grid nodes per decision
        time, ``V_[-1] = 0`` (or the terminal cost).
    policy_index_ : ndarray of shape (T/hold, N), argmin action index per node.
    nodes_ : ndarray of shape (N, P), the grid nodes.
    solve_time_ : float, wall seconds for ``solve()``.
    """

    def __init__(self, system, horizon, axes, actions, discount=1.0, hold=1, terminal_cost=None):
        self.system = system
        self.horizon = horizon
        self.axes = axes
        self.actions = actions
        self.discount = discount
        self.hold = hold
        self.terminal_cost = terminal_cost

    # -- validation --------------------------------------------------------
    def _validate(self):
        T, h = _whole(self.horizon), _whole(self.hold)
        if T is None or T < 1:
            raise ValueError(f"horizon must be a positive integer of sample periods, got {self.horizon!r}; "
                             f"fix: pass a whole number of samples, e.g. round(duration / system.dt)")
        if h is None or h < 1 or T % h:
            raise ValueError(f"hold must be a positive integer dividing horizon={T}, got {self.hold!r}; "
                             f"fix: pass a divisor of the horizon (1 = a decision every sample)")
        discount = _discount(self.discount)
        axes = tuple(self.axes)
        P = int(self.system.n_state)
        if len(axes) != P:
            raise ValueError(f"need one Axis per state dimension: expected {P}, found {len(axes)}")
        for i, a in enumerate(axes):
            a._check(i)
        U = np.asarray(self.actions, dtype=float)
        if U.ndim == 1:
            U = U[:, None]
        Q = len(np.atleast_1d(self.system.u_min))
        if U.ndim != 2 or U.shape[1] != Q or U.shape[0] < 1:
            raise ValueError(f"actions must have shape (A, {Q}), found {np.shape(self.actions)}")
        _check_actions_in_box(U, self.system)
        return T, h, float(discount), axes, U

    # -- model over h held samples ------------------------------------------
    def _held_step(self, X, Urep):
        """(f^h(x, u), c(x, u)) with c = sum_{i<h} gamma^i j(x_i, u) dt."""
        dt = float(self.system.dt)
        c = np.zeros(X.shape[0])
        for i in range(self._h):
            c += self._gamma**i * self.system.cost(X, Urep) * dt
            X = self.system.step(X, Urep)
        return X, c

    def _expand(self, X):
        """All (state, action) pairs: X (n, P) -> (n*A, P), (n*A, Q), state-major."""
        n, A = X.shape[0], self._U.shape[0]
        return np.repeat(X, A, axis=0), np.tile(self._U, (n, 1))

    def _grid_model(self, X, nb):
        """The interpolation of f^h and the cost over all (node, action) pairs, nb nodes at a time.

        Returns one CSR matrix per block of nb nodes (rows: the block's pairs, state-major;
        together the rows of ``_interpolation_matrix`` at f^h) and c of shape (N * A,).
        """
        axes, N, A = self._axes, X.shape[0], self._U.shape[0]
        c = np.empty(N * A)
        blocks = []
        for n0 in range(0, N, nb):
            m0, m1 = n0 * A, min(N, n0 + nb) * A
            Xn, c[m0:m1] = self._held_step(*self._expand(X[n0:n0 + nb]))
            blocks.append(_interpolation_matrix(axes, Xn))
        return blocks, c

    def solve(self) -> FiniteHorizonDP:
        return solve_together([self])[0]

    # -- run time -------------------------------------------------------------
    def _check_solved(self):
        if not hasattr(self, "V_"):
            raise NotSolvedError("call solve() before using the value function or the controller")

    def _states(self, x) -> np.ndarray:
        """x as finite states of shape (n, P) (one state (P,) is one row), else ValueError."""
        P = int(self.system.n_state)
        out = np.atleast_2d(np.asarray(x, dtype=float))
        if out.ndim != 2 or out.shape[1] != P:
            raise ValueError(f"x must be states of shape (n, {P}) (or ({P},) for one), got shape "
                             f"{np.shape(x)}; fix: pass one column per state dimension")
        if not np.all(np.isfinite(out)):
            row = int(np.flatnonzero(~np.all(np.isfinite(out), axis=1))[0])
            raise ValueError(f"x must be finite, got {out[row]} in row {row} (a NaN state is placed "
                             f"on a grid node silently); fix: pass finite states")
        return out

    def _sample(self, t, end: int) -> int:
        """t as an int decision sample: a whole multiple of hold in [0, end], else ValueError."""
        k = _whole(t)
        if k is None or k % self._h or not 0 <= k <= end:
            raise ValueError(f"t must be a whole multiple of hold={self._h} in [0, {end}], got {t!r}; "
                             f"fix: pass the sample index of a decision")
        return k

    def value(self, x, t=0) -> np.ndarray:
        """V_t interpolated at finite states x (n, P); t a whole multiple of hold, 0 <= t <= T."""
        self._check_solved()
        t = self._sample(t, self.horizon)
        x = self._states(x)
        return _interpolation_matrix(self._axes, x) @ self.V_[t // self._h]

    def act(self, x, t) -> np.ndarray:
        """The look-ahead command at finite states x (n, P) and decision sample t (a whole
        multiple of hold, 0 <= t < T): (n, Q)."""
        self._check_solved()
        return self._act(self._states(x), self._sample(t, self.horizon - self._h))

    def _act(self, x, t: int) -> np.ndarray:
        k = t // self._h
        n, A = x.shape[0], self._U.shape[0]
        Xn, c = self._held_step(*self._expand(x))
        v = _interpolation_matrix(self._axes, Xn) @ self.V_[k + 1]
        q = (c + self._gamma**self._h * v).reshape(n, A)
        return self._U[q.argmin(axis=1)]

    def controller(self) -> DPController:
        """A stateful callable x -> u that counts samples (call ``reset()`` per run)."""
        self._check_solved()
        return DPController(self)

    def rollout(self, x0, n_steps=None):
        """Run the look-ahead controller from x0 (n, P) on the true model.

        Returns a ``sims.Rollout`` (state, observation, action, cost, dt); the
        cost is j at the start of each sample, as in ``sims.rollout``.
        """
        self._check_solved()
        from sims.transitions import Rollout

        T = self.horizon if n_steps is None else _whole(n_steps)
        if T is None or T < 0:
            raise ValueError(f"n_steps must be a whole number in [0, horizon={self.horizon}], got "
                             f"{n_steps!r}; fix: pass an int (None = the horizon)")
        if T > self.horizon:
            raise ValueError(f"n_steps must be <= horizon={self.horizon}, got {T}")
        x = np.atleast_2d(np.asarray(x0, dtype=float))
        P = int(self.system.n_state)
        if x.ndim != 2 or x.shape[1] != P:
            raise ValueError(f"x0 must have shape (n, {P}) (or ({P},) for one run), got {np.shape(x0)}")
        if not np.all(np.isfinite(x)):
            run = int(np.flatnonzero(~np.all(np.isfinite(x), axis=1))[0])
            raise ValueError(f"x0 must be finite: run {run} starts at {x[run]}; fix: pass finite start "
                             f"states (a NaN start would give an all-NaN run and a NaN cost)")
        n = x.shape[0]
        states = np.empty((n, T + 1, P))
        actions = np.empty((n, T, self._U.shape[1]))
        costs = np.empty((n, T))
        states[:, 0] = x
        u = None
        for t in range(T):
            if t % self._h == 0:
                u = self._act(x, t)
            actions[:, t] = u
            costs[:, t] = self.system.cost(x, u)
            x = self.system.step(x, u)
            states[:, t + 1] = x
        observe = getattr(self.system, "observe", None)
        if observe is not None:
            obs = observe(states.reshape(n * (T + 1), P)).reshape(n, T + 1, -1)
        else:
            obs = states.copy()
        return Rollout(state=states, observation=obs, action=actions, cost=costs,
                       dt=float(self.system.dt))


class DPController:
    """x -> u with an internal sample counter, for loops that only pass the state."""

    def __init__(self, dp: FiniteHorizonDP):
        self.dp = dp
        self.t = 0
        self._u = None

    def reset(self) -> None:
        self.t = 0
        self._u = None

    def __call__(self, x) -> np.ndarray:
        if self.t >= self.dp.horizon:
            raise RuntimeError(f"the controller's horizon of {self.dp.horizon} samples is over; reset()")
        if self.t % self.dp._h == 0:
            self._u = self.dp.act(x, self.t)  # checks x: shape (n, P), finite
        self.t += 1
        return self._u


def solve_together(dps: Sequence[FiniteHorizonDP]) -> list[FiniteHorizonDP]:
    """``solve()`` of several problems that differ only in their terminal cost, at once.

    They must share the system object, the horizon, the axes, the actions, the discount and
    the hold (ValueError otherwise). The grid model (the simulation of every (node, action)
    pair and its interpolation matrix) is built once; the problems are backed up one after
    another block by block, so that the second reads the block from cache, each with the
    operations of its own ``solve()`` and so its bytes. Returns `dps`, each solved.
    """
    dps = list(dps)
    if not dps:
        return dps
    t0 = time.perf_counter()
    T, h, gamma, axes, U = dps[0]._validate()
    for other in dps[1:]:
        oT, oh, ogamma, oaxes, oU = other._validate()
        if (other.system is not dps[0].system or (oT, oh, ogamma, oaxes) != (T, h, gamma, axes)
                or not np.array_equal(oU, U)):
            raise ValueError("solve_together: the problems must differ only in terminal_cost (the same "
                             "system object, horizon, axes, actions, discount and hold); fix: solve "
                             "the others on their own")
    for dp in dps:
        dp._h, dp._gamma, dp._U, dp._axes = h, gamma, U, axes
    mesh = np.meshgrid(*[a.nodes for a in axes], indexing="ij")
    X = np.stack([m.reshape(-1) for m in mesh], axis=1)
    N, A, S = X.shape[0], U.shape[0], len(dps)
    nb = min(N, max(1, BLOCK_ROWS // A))  # nodes per block
    blocks, c = dps[0]._grid_model(X, nb)
    K = T // h
    V = np.zeros((S, K + 1, N))
    for s, dp in enumerate(dps):
        if dp.terminal_cost is not None:
            V[s, K] = _terminal_values(dp.terminal_cost, X)
    pol = np.empty((S, K, N), dtype=np.int32)
    g = gamma**h
    first = np.arange(nb) * A  # flat index of each node's first action in a block
    for k in range(K - 1, -1, -1):
        for n0, Pb in zip(range(0, N, nb), blocks, strict=True):
            # V_t(x) = min_u [ c(x, u) + gamma^h V_{t+h}(f^h(x, u)) ] at the block's nodes
            n1, m0 = min(N, n0 + nb), n0 * A
            for s in range(S):  # the problems one after another, the block still in cache
                q = Pb @ V[s, k + 1]
                if g != 1.0:  # 1.0 * q is q
                    np.multiply(g, q, out=q)
                np.add(c[m0:m0 + q.shape[0]], q, out=q)
                p = q.reshape(n1 - n0, A).argmin(axis=1)
                pol[s, k, n0:n1] = p
                np.take(q, first[:n1 - n0] + p, out=V[s, k, n0:n1])
    elapsed = time.perf_counter() - t0
    for s, dp in enumerate(dps):
        dp.nodes_, dp.V_, dp.policy_index_ = X, V[s], pol[s]
        dp.n_nodes_, dp.n_actions_ = N, A
        dp.solve_time_ = elapsed
    return dps


# ----------------------------------------------------------------------------
# The limit per task, with grid refinement
# ----------------------------------------------------------------------------


@dataclass(frozen=True)
class LimitTask:
    """How to compute the limit of one task: its system, horizon and grid levels.

    levels : callable (system, level) -> (axes, actions, hold); level 0 is the
        coarsest and each level refines the state grid, the action set and the
        decision period.
    min_levels : refine at least this many levels before testing the tolerance.
    """

    name: str
    horizon: int
    levels: Callable[[object, int], tuple[list[Axis], np.ndarray, int]]
    n_levels: int
    min_levels: int = 2


def _pendulum_levels(system, level: int):
    n_x = 50 * 2**level + 1  # 51, 101, 201, 401 nodes per state axis
    n_u = 10 * 2**level + 1  # 11, 21, 41, 81 torques in [-tau_max, tau_max]
    axes = [Axis.angle(n_x), Axis.linear(-PENDULUM_SPEED, PENDULUM_SPEED, n_x)]
    return axes, box_actions(system.u_min, system.u_max, n_u), 1


def _door_levels(system, level: int):
    b = system.bounds
    n_q = 50 * 2**level + 1  # 51, 101, 201 nodes per unit of hinge range 2pi/3
    n_q = int(round((n_q - 1) * (b.q_max - b.q_min) / (2 * np.pi / 3))) + 1
    n_v = 50 * 2**level + 1  # 51, 101, 201 speeds in [-5, 5] rad/s
    n_u = (11, 21, 21)[level]  # per force axis: 121, 441, 441 forces, corners included
    hold = (4, 2, 1)[level]  # samples per decision: 20, 10, 5 ms
    axes = [Axis.linear(b.q_min, b.q_max, n_q), Axis.linear(-DOOR_SPEED, DOOR_SPEED, n_v)]
    if system.n_state == 3:
        axes.append(Axis.discrete([0.0, 1.0]))  # the obstacle door's jam flag
    return axes, box_actions(system.u_min, system.u_max, n_u), hold


PENDULUM_SPEED = 8.0  # rad/s; the optimal runs stay below about 7
DOOR_SPEED = 5.0  # rad/s; the optimal runs stay below about 3.5

TASKS: dict[str, LimitTask] = {
    "pendulum": LimitTask("pendulum", 400, _pendulum_levels, 4, min_levels=3),
    **{
        f"door_{kind}": LimitTask(f"door_{kind}", 600, _door_levels, 3)
        for kind in ("pull", "push", "swing", "pull_closer", "push_obstacle")
    },
}


def door_success_terminal_cost(system, weight: float = 1e3, margin_q: float = 0.05,
                               margin_v: float = 0.5):
    """A smooth V_T that asks a door to end open and at rest, with margins.

    V_T(x) = weight * [ max(0, q_open + margin_q - |q|)^2
                        + max(0, |q'| - margin_v * rest_speed)^2 ]

    Zero on the success set shrunk by the margins (so that grid interpolation does
    not push the run over the thresholds of ``sims.metrics``). Not part of the metric.
    """
    import sims

    q_open, v_rest = sims.OPEN_ANGLE + margin_q, sims.REST_SPEED * margin_v

    def terminal_cost(x):
        q, v = x[:, 0], x[:, 1]
        return weight * (np.maximum(0.0, q_open - np.abs(q)) ** 2
                         + np.maximum(0.0, np.abs(v) - v_rest) ** 2)

    return terminal_cost


def _summarise(values: np.ndarray) -> tuple[float, float]:
    """Mean and sample s.d. (ddof 1, as every other "±" of the reports; 0 for one value)."""
    values = np.asarray(values, dtype=float)
    return float(np.mean(values)), float(np.std(values, ddof=1)) if values.size > 1 else 0.0


def _evaluate(system, dp: FiniteHorizonDP, x0: np.ndarray) -> dict:
    """Run the look-ahead controller from the test starts and score it with sims.metrics."""
    import sims

    t0 = time.perf_counter()
    roll = dp.rollout(x0)
    m = sims.metrics(system, roll)
    out = {"per_run": {k: np.asarray(v).tolist() for k, v in m.items()}}
    out["cost_mean"], out["cost_sd"] = _summarise(m["cost"])
    if "t_up" in m:
        out["t_up_mean"], out["t_up_sd"] = _summarise(m["t_up"])
    if "success" in m:
        out["success_rate"] = float(np.mean(m["success"]))
        opened = np.asarray(m["open_time"], dtype=float)
        opened = opened[np.isfinite(opened)]
        if opened.size:
            out["open_time_mean"], out["open_time_sd"] = _summarise(opened)
        else:
            out["open_time_mean"] = out["open_time_sd"] = None
        out["final_state"] = roll.state[:, -1].tolist()
    out["predicted_cost_mean"] = float(np.mean(dp.value(x0, 0)))
    out["max_abs_state"] = np.abs(roll.state).max(axis=(0, 1)).tolist()
    out["rollout_time_s"] = time.perf_counter() - t0
    return out


def limit_metrics(system_name: str, refine: bool = True, discount: float = 1.0, tol: float = 0.01,
                  level: int = 0, min_levels: int | None = None, require_success: bool = False,
                  verbose: bool = False) -> dict:
    """The DP limit of one task on its paper test starts, with grid refinement.

    Starting at ``level``, the grid, the action set and the decision period are
    refined one level at a time until the mean cost over the test starts changes by
    less than ``tol`` (relative) between two consecutive levels (after at least
    ``min_levels`` levels, default per task), or the last level is reached (then
    ``converged`` is False). With ``refine=False`` only ``level`` is computed.
    ``discount`` < 1 solves the discounted problem (gamma per sample) but still
    scores the undiscounted metric. ``require_success`` (doors) adds
    ``door_success_terminal_cost`` as V_T.

    Returns a dict with the metrics of the final level (``cost_mean``, ``cost_sd``
    over the test starts; pendulum ``t_up_mean``/``t_up_sd``; door
    ``success_rate``, ``open_time_mean``/``open_time_sd``), the ``grid`` used, the
    refinement ``history`` (one entry per level), ``converged`` and ``wall_time_s``.
    """
    return limits_together(system_name, [require_success], refine=refine, discount=discount, tol=tol,
                           level=level, min_levels=min_levels, verbose=verbose)[0]


def check_limit(system_name: str, refine: bool = True, discount: float = 1.0, tol: float = 0.01,
                level: int = 0, min_levels: int | None = None, require_success: bool = False) -> None:
    """Refuse the arguments of ``limit_metrics`` that cannot run, before any work: ValueError
    naming the value and the fix (what a budget's ``limits:`` are checked with, too)."""
    if system_name not in TASKS:
        raise ValueError(f"unknown task {system_name!r}; expected one of {sorted(TASKS)}")
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.number)) or not 0 < tol < 1:
        raise ValueError(f"tol must be in (0, 1), got {tol!r}; fix: pass the relative change between "
                         f"levels that ends the refinement, e.g. 0.01")
    task = TASKS[system_name]
    lv0 = _whole(level)
    if lv0 is None or not 0 <= lv0 < task.n_levels:
        raise ValueError(f"level must be a whole number in [0, {task.n_levels - 1}] for {system_name}, "
                         f"got {level!r}; fix: pass an int grid level (0 = the coarsest)")
    if min_levels is not None and _whole(min_levels) is None:
        raise ValueError(f"min_levels must be a whole number of levels, got {min_levels!r}; fix: pass an "
                         f"int (or null: the task's {task.min_levels})")
    if require_success and not system_name.startswith("door"):
        raise ValueError(f"require_success applies to the doors only, got {system_name!r}; fix: drop it, "
                         f"or give a door task ({', '.join(t for t in sorted(TASKS) if t.startswith('door'))})")
    _discount(discount)


def limits_together(system_name: str, require_success: Sequence[bool], refine: bool = True,
                    discount: float = 1.0, tol: float = 0.01, level: int = 0,
                    min_levels: int | None = None, verbose: bool = False) -> list[dict]:
    """``limit_metrics`` of one task for each of several ``require_success``, computed together.

    At every level, the limits still refining share one grid model (``solve_together``); each
    refines and stops on its own test, so each result is the
    one ``limit_metrics(system_name, require_success=r, ...)`` returns (its ``wall_time_s`` is
    the time of the whole computation).
    """
    import sims

    for r in require_success:
        check_limit(system_name, refine, discount, tol, level, min_levels, r)
    task, level = TASKS[system_name], _whole(level)
    require_success = [bool(r) for r in require_success]
    min_levels = task.min_levels if min_levels is None else int(min_levels)
    t_start = time.perf_counter()
    system = sims.make_system(system_name)
    x0 = system.test_starts()
    terminals = [door_success_terminal_cost(system) if r else None for r in require_success]
    histories: list[list[dict]] = [[] for _ in require_success]
    converged = [False] * len(require_success)
    active = list(range(len(require_success)))
    last = level + 1 if not refine else task.n_levels
    for lv in range(level, last):
        if not active:
            break
        axes, actions, hold = task.levels(system, lv)
        dps = solve_together([FiniteHorizonDP(system, task.horizon, axes, actions, discount=discount,
                                              hold=hold, terminal_cost=terminals[i]) for i in active])
        for i, dp in zip(list(active), dps, strict=True):
            history = histories[i]
            entry = {
                "level": lv,
                "grid": [a.size for a in axes],
                "axes": [_describe(a) for a in axes],
                "n_nodes": dp.n_nodes_,
                "n_actions": dp.n_actions_,
                "hold": hold,
                "solve_time_s": dp.solve_time_,
            }
            entry.update(_evaluate(system, dp, x0))
            if history:
                prev = history[-1]["cost_mean"]
                entry["rel_change"] = abs(entry["cost_mean"] - prev) / max(abs(prev), 1e-12)
            history.append(entry)
            if verbose:
                extra = (f"t_up {entry['t_up_mean']:.3f} s" if "t_up_mean" in entry
                         else f"success {entry['success_rate']:.0%}")
                print(f"{system_name} (gamma={discount}, success={require_success[i]}) level {lv}: "
                      f"grid {entry['grid']} x {entry['n_actions']} actions, hold {hold}: "
                      f"cost {entry['cost_mean']:.4f}, {extra}, "
                      f"change {entry.get('rel_change', float('nan')):.3%}, "
                      f"solve {entry['solve_time_s']:.1f} s", flush=True)
            if refine and len(history) >= max(min_levels, 2) and entry["rel_change"] < tol:
                converged[i] = True
                active.remove(i)
        del dps, dp
    wall = time.perf_counter() - t_start
    return [_limit_result(system_name, system, task, x0, discount, r, refine, tol, ok, history, wall)
            for r, ok, history in zip(require_success, converged, histories, strict=True)]


def _limit_result(system_name, system, task, x0, discount, require_success, refine, tol, converged,
                  history, wall) -> dict:
    final = dict(history[-1])
    result = {
        "task": system_name,
        "horizon_steps": task.horizon,
        "horizon_s": task.horizon * float(system.dt),
        "discount": float(discount),
        "require_success": bool(require_success),
        "n_test_starts": int(x0.shape[0]),
        "refined": bool(refine),
        "tol": tol,
        "converged": converged,
    }
    for key in ("cost_mean", "cost_sd", "t_up_mean", "t_up_sd", "success_rate",
                "open_time_mean", "open_time_sd", "per_run", "final_state", "grid", "axes",
                "n_actions", "hold", "max_abs_state"):
        if key in final:
            result[key] = final[key]
    result["history"] = [{k: v for k, v in h.items() if k not in ("per_run", "axes", "final_state")}
                         for h in history]
    result["wall_time_s"] = wall
    return result


def _describe(a: Axis) -> dict:
    if a.values is not None:
        return {"kind": "discrete", "values": list(a.values)}
    return {"kind": "periodic" if a.periodic else "linear", "lo": a.lo, "hi": a.hi, "n": a.n}
