"""Fitted Q Iteration with extremely randomised trees (Ernst, Geurts & Wehenkel 2005, JMLR 6).

The model-free, non-parametric peer of LWLSPI: the Q-function is a forest of Extra-Trees
on the joint input (y, u), refitted from scratch at every iteration to the one-step
Bellman backup of the previous forest, and the greedy command is the minimiser over a
finite action grid. Costs are minimised, so Q is a cost-to-go:

    Q_0 = 0
    Q_k = regress( (y_n, u_n) -> j_n + gamma (1 - terminal_n) min_{a in A} Q_{k-1}(ybar_n, a) )
    pi(y) = argmin_{a in A} Q_K(y, a)

A is the product over the Q action dimensions of ``n_actions`` evenly spaced values
from u_min to u_max, both bounds included. Training inputs are the recorded commands
u_n (continuous, not snapped to A); A is used only in the min and the argmin.

    model = FQI(gamma=0.95, u_min=-5, u_max=5, n_actions=11, n_iter=100, random_state=0)
    model.fit(y, u, y_next, j, terminal)   # -> self: n_iter_, converged_, history_, estimator_
    model.policy(y)                        # (n, R) -> (n, Q), rows of action_grid_

Ernst's standard Extra-Trees (Sec. 4.3 and the experiments of Sec. 5 of the paper):
M = 50 trees, K = the number of inputs (``max_features=1.0``: every input gets a random
cut point at each node, and the best by variance reduction is kept), n_min = 2
(``min_samples_split=2``: nodes are split until pure or a single sample). No bootstrap.
These are scikit-learn's ExtraTreesRegressor defaults except M, which scikit-learn sets
to 100.

Stopping: Ernst ran a fixed number of iterations N, chosen from the bound
gamma^N / (1 - gamma) on the error of the truncated horizon. So does this class:
``converged_`` is False unless ``tol`` is set and the largest change of Q on the data,
max_n |Q_k(y_n, u_n) - Q_{k-1}(y_n, u_n)|, falls below it, which ends the iteration early.
Extra-Trees are re-randomised at every iteration, so that change does not go to zero;
with ``tol=None`` (the default) all ``n_iter`` iterations run.

Determinism: the forest of iteration k is seeded from
``numpy.random.SeedSequence(random_state).generate_state(n_iter)[k - 1]``, and the forest
mean is accumulated tree by tree in a fixed order, so the same ``random_state`` gives the
same bytes for any ``n_jobs``.

Cost: each iteration is one forest fit on N rows and one batched prediction on
N (1 + |A|) rows (the data, for the change in Q, and every (ybar_n, a), for the next
target); the last iteration predicts on the N data rows only. Inputs are converted once
to float32, the type scikit-learn's trees split on, so nothing is converted per call.
Only the last forest is kept (a forest of fully grown trees on 8000 rows is tens of MB).

scikit-learn is imported when a model is fitted (it is pinned in requirements.lock and
the ``test`` extra, not a core dependency of the library).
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
from lwlspi import NotFittedError
from lwlspi.estimator import Params

__all__ = ["FQI", "action_grid"]

# scikit-learn's trees split on float32: a larger |y|, |u| would become inf
_F32_MAX = float(np.finfo(np.float32).max)
_F32_WHY = ("FQI's trees split on float32, which cannot hold it; rescale that column (other units) "
            "or remove those samples")


def _extra_trees():
    try:
        from sklearn.ensemble import ExtraTreesRegressor
    except ImportError as exc:
        raise ImportError("baselines.fqi needs scikit-learn; fix: pip install -r requirements.lock "
                          "(or pip install 'scikit-learn>=1.5')") from exc
    return ExtraTreesRegressor


def action_grid(u_min, u_max, n_actions) -> np.ndarray:
    """The product grid A: (Q,), (Q,), int or (Q,) ints >= 2 -> (prod n_actions, Q).

    Each axis is ``numpy.linspace(u_min_i, u_max_i, n_i)``, so both bounds are on it; rows
    are in C order (the last action dimension varies fastest).
    """
    u_min, u_max = np.atleast_1d(np.asarray(u_min, dtype=float)), np.atleast_1d(np.asarray(u_max, dtype=float))
    n = np.broadcast_to(np.asarray(n_actions), u_min.shape)
    axes = [np.linspace(lo, hi, int(k)) for lo, hi, k in zip(u_min, u_max, n, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, u_min.shape[0])


class FQI(Params):
    """Fitted Q Iteration with Extra-Trees and a discretised command.

    Parameters
    ----------
    gamma : float in [0, 1)
        Discount factor per sample.
    u_min, u_max : float or array of shape (Q,)
        Command bounds; the action grid spans them.
    n_actions : int >= 2 or sequence of Q ints >= 2
        Grid points per action dimension (the grid is their product when Q > 1).
    n_iter : int >= 1
        Number of FQI iterations N (Q_1 is the regression of the immediate cost).
    n_estimators : int >= 1
        Trees per forest (Ernst's M = 50).
    min_samples_split : int >= 2
        Ernst's n_min: a node with fewer samples is a leaf (2: fully grown trees).
    max_features : float in (0, 1], int >= 1, "sqrt" or "log2"
        Ernst's K, as scikit-learn's ``max_features`` (1.0: all R + Q inputs).
    tol : float > 0 or None
        Stop early when max_n |Q_k - Q_{k-1}| on the data is below tol (see the module
        docstring); None runs all ``n_iter`` iterations and leaves ``converged_`` False.
    n_jobs : int != 0 or None
        Threads for the forest fit and the prediction (joblib's convention: None is 1, -1
        every core). Results do not depend on it.
    random_state : int >= 0 or None
        Seed of the per-iteration seeds; None draws fresh entropy (not reproducible). A
        numpy Generator is refused: pass ``int(rng.integers(2**32))``.
    """

    def __init__(self, gamma=0.95, u_min=-1.0, u_max=1.0, n_actions=11, n_iter=50,
                 n_estimators=50, min_samples_split=2, max_features=1.0, tol=None,
                 n_jobs=None, random_state=None):
        self.gamma = gamma
        self.u_min = u_min
        self.u_max = u_max
        self.n_actions = n_actions
        self.n_iter = n_iter
        self.n_estimators = n_estimators
        self.min_samples_split = min_samples_split
        self.max_features = max_features
        self.tol = tol
        self.n_jobs = n_jobs
        self.random_state = random_state

    # -- validation --------------------------------------------------------------------

    def _validate(self, Q, R=None):
        g = self.gamma
        if not (isinstance(g, numbers.Real) and not isinstance(g, bool) and 0 <= g < 1):
            raise ValueError(f"gamma must be in [0, 1), got {g!r}")
        for name, lo in (("n_iter", 1), ("n_estimators", 1), ("min_samples_split", 2)):
            v = getattr(self, name)
            if not (isinstance(v, numbers.Integral) and not isinstance(v, bool) and v >= lo):
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        if self.tol is not None and not (isinstance(self.tol, numbers.Real)
                                         and not isinstance(self.tol, (bool, np.bool_)) and self.tol > 0):
            raise ValueError(f"tol must be a number > 0 or None, got {self.tol!r} (not a bool); fix: pass a "
                             f"float such as 1e-3, or None to run all n_iter iterations")
        mf = self.max_features
        is_real = isinstance(mf, numbers.Real) and not isinstance(mf, bool)
        is_int = is_real and isinstance(mf, numbers.Integral)
        if not (mf is None or (isinstance(mf, str) and mf in ("sqrt", "log2"))
                or (is_int and mf >= 1 and (R is None or mf <= R + Q))
                or (is_real and not is_int and 0 < mf <= 1)):
            inputs = "the number of inputs" if R is None else f"R + Q = {R + Q} inputs"
            raise ValueError(f"max_features must be a float in (0, 1] (a fraction of the inputs), an "
                             f"integer in [1, {inputs}], 'sqrt' or 'log2', got {mf!r}")
        nj = self.n_jobs
        if not (nj is None or (isinstance(nj, numbers.Integral) and not isinstance(nj, bool) and nj != 0)):
            raise ValueError(f"n_jobs must be None, a positive number of threads or a negative integer "
                             f"(joblib's convention: -1 is every core), got {nj!r}; fix: n_jobs=1 or None")
        rs = self.random_state
        if not (rs is None or (isinstance(rs, numbers.Integral) and not isinstance(rs, bool) and rs >= 0)):
            raise ValueError(f"random_state must be an integer >= 0 or None, got {rs!r}; fix: pass a seed "
                             f"such as random_state=0 (from a numpy Generator rng: "
                             f"random_state=int(rng.integers(2**32)))")
        n_a = np.asarray(self.n_actions)
        if n_a.ndim > 1 or (n_a.ndim == 1 and n_a.shape[0] != Q) or not np.issubdtype(n_a.dtype, np.integer) \
                or np.any(n_a < 2):
            raise ValueError(f"n_actions must be one integer >= 2 or {Q} integers >= 2 (both bounds "
                             f"are on the grid), got {self.n_actions!r}")
        u_min, u_max = broadcast_bounds(self.u_min, self.u_max, Q)
        if not (np.all(np.isfinite(u_min)) and np.all(np.isfinite(u_max)) and np.all(u_min < u_max)):
            raise ValueError(f"u_min must be < u_max and both finite, got {u_min} and {u_max}")
        return u_min, u_max

    _PARAMS = ("gamma", "u_min", "u_max", "n_actions", "n_iter", "n_estimators",
               "min_samples_split", "max_features", "tol", "n_jobs", "random_state")

    def check_params(self, n_obs: int, n_act: int) -> FQI:
        """Validate the hyper-parameters for data with n_obs observation and n_act action
        dimensions, as `fit` does first (ValueError naming the bad value); returns self.

        Also checks that scikit-learn can be imported, so a caller can refuse early.
        """
        self._validate(int(n_act), int(n_obs))
        _extra_trees()
        return self

    # -- the regression ----------------------------------------------------------------

    def _forest(self, seed):
        return _extra_trees()(n_estimators=self.n_estimators, min_samples_split=self.min_samples_split,
                              max_features=self.max_features, bootstrap=False, n_jobs=self.n_jobs,
                              random_state=int(seed))

    def _predict(self, forest, X32) -> np.ndarray:
        """Forest mean Q(X): (n, R+Q) float32 -> (n,), summed tree by tree in a fixed order."""
        trees = forest.estimators_
        if self.n_jobs in (None, 1):
            preds = (t.predict(X32, check_input=False) for t in trees)
        else:
            from joblib import Parallel, delayed

            preds = Parallel(n_jobs=self.n_jobs, prefer="threads")(
                delayed(t.predict)(X32, check_input=False) for t in trees)
        out = np.zeros(X32.shape[0])
        for p in preds:
            out += p
        out /= len(trees)
        return out

    # -- fit ---------------------------------------------------------------------------

    def fit(self, y, u, y_next, j, terminal=None):
        """FQI on transitions. y (N, R), u (N, Q), y_next (N, R), j (N,), terminal (N,) bool.

        A terminal transition's target is its cost j_n alone (no bootstrap); terminal is a flag,
        bool or 0/1 (anything else is refused). Raises before any work: DimensionError for a
        shape, ValueError for no transitions, DataValueError for a NaN or inf in y, u, y_next
        or j, or a |y|, |u| beyond float32 (what the trees split on). Returns self;
        estimator_ (the last forest), action_grid_ (|A|, Q), n_iter_, converged_, history_
        (per iteration: iteration, seconds, q_change_max, q_change_rms, the change of Q on
        the data against the previous iteration; iteration 1 is compared with Q_0 = 0).
        """
        y, u, y_next, j = fit_arrays(y, u, y_next, j, terminal, _F32_MAX, _F32_WHY)
        N, R = y.shape
        Q = u.shape[1]
        live = np.ones(N) if terminal is None else ~np.asarray(terminal, dtype=bool)
        self.u_min_, self.u_max_ = self._validate(Q, R)
        self.n_obs_, self.n_act_ = R, Q
        A = action_grid(self.u_min_, self.u_max_, self.n_actions)
        self.action_grid_ = A
        n_a = A.shape[0]

        # ---- inputs, built once: the data rows, then every (ybar_n, a), n-major
        X = np.concatenate([y, u], axis=1).astype(np.float32)
        X_next = np.concatenate([np.repeat(y_next, n_a, axis=0), np.tile(A, (N, 1))],
                                axis=1).astype(np.float32)
        X_all = np.ascontiguousarray(np.concatenate([X, X_next]))
        boot = self.gamma * live  # gamma (1 - terminal_n)
        seeds = np.random.SeedSequence(self.random_state).generate_state(self.n_iter)

        history, q_old, target, converged = [], np.zeros(N), j, False
        for k in range(1, self.n_iter + 1):
            t0 = time.perf_counter()
            forest = self._forest(seeds[k - 1]).fit(X, target)  # Q_k = regress(target_k)
            last = k == self.n_iter
            q_all = self._predict(forest, X if last else X_all)
            q = q_all[:N]
            change = q - q_old
            q_max = float(np.max(np.abs(change)))
            converged = self.tol is not None and q_max < self.tol
            if not (last or converged):
                v_next = q_all[N:].reshape(N, n_a).min(axis=1)  # min_a Q_k(ybar_n, a)
                target = j + boot * v_next
            history.append({"iteration": k, "seconds": time.perf_counter() - t0,
                            "q_change_max": q_max, "q_change_rms": float(np.sqrt(np.mean(change**2)))})
            q_old = q
            if converged:
                break
        self.estimator_ = forest
        self.n_iter_ = len(history)
        self.converged_ = bool(converged)
        self.history_ = history
        return self

    # -- policy ------------------------------------------------------------------------

    def _check(self, y):
        if not hasattr(self, "estimator_"):
            raise NotFittedError("This FQI instance is not fitted yet: call fit(y, u, y_next, j)")
        return check_observations("y", y, self.n_obs_, _F32_MAX, _F32_WHY)

    def q_grid(self, y) -> np.ndarray:
        """Q(y_i, a) for every grid action: (n, R) -> (n, |A|), columns as action_grid_."""
        y = self._check(y)
        n, n_a = y.shape[0], self.action_grid_.shape[0]
        X = np.concatenate([np.repeat(y, n_a, axis=0), np.tile(self.action_grid_, (n, 1))], axis=1)
        return self._predict(self.estimator_, np.ascontiguousarray(X, dtype=np.float32)).reshape(n, n_a)

    def policy(self, y) -> np.ndarray:
        """The greedy policy argmin_{a in A} Q(y, a): (n, R) -> (n, Q), rows of action_grid_.

        Ties go to the first grid row (numpy.argmin). A NaN or inf in y is refused
        (DataValueError): the trees would route it to some leaf and answer a grid action.
        """
        q = self.q_grid(y)
        return self.action_grid_[np.argmin(q, axis=1)]

    def q_value(self, y, u) -> np.ndarray:
        """Q(y, u) at any command (not only grid actions): (n, R), (n, Q) -> (n,)."""
        y = self._check(y)
        u = check_commands(u, y.shape[0], self.n_act_, _F32_MAX, _F32_WHY)
        X = np.ascontiguousarray(np.concatenate([y, u], axis=1), dtype=np.float32)
        return self._predict(self.estimator_, X)
