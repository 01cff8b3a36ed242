"""The LWLSPI estimator (Algorithm 1 of Howard & Nakamura, IROS 2013)."""

from __future__ import annotations

import json
import numbers
import os
import tempfile
import time
import warnings
import zipfile
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from . import __version__
from ._errors import (
    DataValueError,
    DimensionError,
    DivergenceError,
    DivergenceWarning,
    NotFittedError,
    caller_stacklevel,
)
from .chunked import (
    ChunkedLSTD,
    ChunkKernel,
    chunk_rows,
    chunk_threads,
    even_chunks,
    in_memory_bytes,
    parse_bytes,
)
from .estimator import Params
from .features import local_derivatives, n_features, quadratic_features, u_columns
from .files import atomic_write
from .improvement import box_minimise, clip_minimise
from .lstd import LSTDAccumulator, ScaledSystems, accumulate_einsum, td_bad_rows, td_errors
from .symmetry import check_mirror, mirror_image, mirror_transitions
from .weights import (
    allocate_centres,
    blended_products,
    in_blocks,
    leading_columns,
    normalised_weights,
    raw_activation,
    successor_rows,
    successor_weights,
)

__all__ = ["LWLSPI", "DataWeightWarning"]

_FORMAT = "lwlspi-model"

# The largest magnitude fit accepts in the data (and the command bounds): the features (15)
# are products of two values and A_k sums products of two features, so |value| <= 1e50 keeps
# every A_k entry below 1e200 times the total weight, far from float64's 1.8e308.
MAX_ABS_VALUE = 1e50


class DataWeightWarning(UserWarning):
    """A local model sees too little weight of data for its theta to be well determined, or a
    command takes one value in all the data fitted (nothing is known of its effect)."""


# ---------------------------------------------------------------------------------------
# validation helpers
# ---------------------------------------------------------------------------------------


def _as_float_array(name, value, ndim, fix="", limit=None, empty_ok=False, finite_ok=False):
    if np.iscomplexobj(value):
        raise ValueError(f"{name} must be real numbers, got complex values{fix or ': pass the real part (x.real) if that is what you mean'}")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric, got {value!r}{fix}") from exc
    if arr.ndim != ndim:
        shape = "(n_samples,)" if ndim == 1 else "(n_samples, n_dims)"
        hint = (" (use x.reshape(1, -1) for one sample, x.reshape(-1, 1) for samples of a single "
                "dimension)" if ndim == 2 and arr.ndim == 1 else "")
        raise DimensionError(
            f"{name} must be a {ndim}-d array of shape {shape}, got shape {arr.shape}{hint}"
        )
    if arr.size == 0 and not empty_ok:
        raise ValueError(f"{name} is empty (shape {arr.shape}): fit needs at least one transition")
    if not finite_ok and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise DataValueError(
            f"{name} contains NaN or inf (first at index {tuple(int(i) for i in bad)}, i.e. row "
            f"{int(bad[0])}, value {arr[tuple(bad)]}): remove or impute those samples"
        )
    if limit is not None and not np.all(np.abs(arr) <= limit):
        bad = np.argwhere(~(np.abs(arr) <= limit))[0]
        raise DataValueError(
            f"{name} has a value beyond +-{limit:g} (first at index {tuple(int(i) for i in bad)}, "
            f"i.e. row {int(bad[0])}, value {arr[tuple(bad)]:g}): its quadratic features (15) and "
            f"their sums A_k would overflow float64; rescale {name} (other units), or remove "
            f"those samples"
        )
    return arr


def _vector_param(name, value, length, positive=False):
    """A scalar or a 1-d array of the given length, broadcast to shape (length,)."""
    if value is None or isinstance(value, bool | np.bool_) or (
            isinstance(value, list | tuple) and any(v is None or isinstance(v, bool) for v in value)):
        raise ValueError(f"{name} must be a number or an array of numbers, got {value!r}")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number or an array of numbers, got {value!r}") from exc
    if arr.ndim == 0:
        arr = np.full(length, float(arr))
    elif arr.shape != (length,):
        raise DimensionError(
            f"{name} must be a scalar or have shape ({length},), got shape {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        fix = ("a positive width such as 0.125" if positive else
               "the finite limits of the command (a physical actuator's range)")
        raise ValueError(f"{name} must be finite, got {value!r}: pass {fix}")
    if positive and np.any(arr <= 0):
        raise ValueError(
            f"{name} must be > 0 (a Gaussian variance), got {value!r}: pass a positive width "
            f"such as 0.125"
        )
    return arr


def _check_fitted(model):
    if not hasattr(model, "theta_"):
        raise NotFittedError(
            "This LWLSPI instance is not fitted yet: call fit(y, u, y_next, j) before using it, "
            "or LWLSPI.load(path)"
        )


# ---------------------------------------------------------------------------------------
# the estimator
# ---------------------------------------------------------------------------------------


class LWLSPI(Params):
    """Locally Weighted Least Squares Policy Iteration.

    Parameters
    ----------
    sigma2 : float or array of shape (R,)
        Width of the Gaussian weighting functions w_k(y) = exp(-sum_r (y_r - c_kr)^2 / (2 sigma2_r)).
    w_min : float in (0, 1)
        Allocation threshold: a new centre is placed at a datum where no existing model's
        raw activation w_k exceeds w_min.
    gamma : float in [0, 1)
        Discount factor.
    u_min, u_max : float or array of shape (Q,)
        Command bounds; the policy is always inside [u_min, u_max].
    max_iter : int >= 1
        Maximum number of policy-evaluation steps.
    tol : float >= 0
        Stop when max_k ||theta_k - theta_k_old|| / ||theta_k_old|| < tol.
    ridge : float >= 0
        Relative ridge: ridge * diag(Phi^T W_k Phi) is added to A_k (see ``lstd.ScaledSystems``).
    policy_improvement : {"box", "clip"}
        "box": exact minimiser of the blended quadratic over the box; "clip": literal (18), clipped.
    initial_policy : None or callable
        pi_0; None is the paper's pi_0(y) = 0 (clipped into the box). A callable maps an
        (n, R) array to an (n, Q) array; its output is clipped into the box.

    Documented switches (defaults follow the paper's literal reading)
    -----------------------------------------------------------------
    normalise_weights : bool, default True
        Weight the TD errors of model k by the normalised hat w_k in (13) (True) or by the
        raw activation w_k (False). Predictions (12) and (18) always use hat w.
    min_weight : float or None, default None
        Warn (DataWeightWarning) when a model's total data weight sum_n w_kn s_n is below
        this; None means M, the number of parameters of a local model.
    singular : {"lstsq", "solve"}, default "lstsq"
        "lstsq": rank-revealing minimum-norm SVD solve of every A_k (stable with exactly
        dependent features); "solve": LU solve, SVD fallback only where LU fails.
    rcond : float, default 1e-10
        Relative singular-value cutoff of the SVD solve (on the Jacobi-scaled A_k).
    centres : None or array of shape (K, R)
        Use these centres instead of the allocation.
    accumulation : {"matmul", "einsum"}, default "matmul"
        How A_k is formed: dense matrix products with the policy-independent part computed
        once, or a straightforward einsum over all of (Phi - gamma Phibar) every iteration.
        Algebraically identical; "einsum" is the slow reference.
    stop_on_cycle : bool, default False
        Stop the iteration when a cycle of theta is detected (it is recorded either way).

    Switches beyond the paper (docs/beyond.md; the defaults are the paper's algorithm)
    ---------------------------------------------------------------------------------
    damping : float in [0, 1), default 0.0
        Averaged policy updates. Iteration i evaluates the greedy policy of bar theta_{i-1}
        and sets bar theta_i = (1 - damping) theta_i + damping bar theta_{i-1}, where theta_i is
        the LSTD solution (14); the policy (18) is always the greedy policy of bar theta.
        0 is Algorithm 1 exactly. Convergence keeps its meaning: the undamped update,
        max_k ||theta_i,k - bar theta_i-1,k|| / ||bar theta_i-1,k||, is below tol.
    select_iterate : {"last", "heldout", "train"}, default "last"
        Which iterate the fitted model keeps (theta_, policy). "last": the final one (the
        paper). "heldout": the one with the smallest RMS Bellman optimality residual
        Q(y, u) - j - gamma min_u' Q(ybar, u') on held-out transitions, which are then
        not used to fit (see holdout_fraction). "train": the same residual on all the
        fitting data (no data held out). ``selected_iteration_`` records the choice.
    holdout_fraction : float in (0, 0.5], default 0.2
        With select_iterate="heldout": the share of transitions held out, taken as
        every round(1/holdout_fraction)-th block of 40 consecutive transitions (blocks
        spread the held-out data over all episodes; no random numbers).
    evaluation : {"local", "blended"}, default "local"
        "local": each local model's LSTD (14) uses its own quadratic at the successor, as in
        Algorithm 1. "blended": the TD target of every local model uses the blended model
        (12) at the successor, j_n + gamma sum_l hat w_l(ybar_n) theta_l . phibar_n, with the
        previous iterate's theta (one fitted-Q sweep per iteration: theta_k =
        (Phi^T W_k Phi)^-1 Phi^T W_k target). Values then propagate between local models, so
        a long horizon (gamma near 1) can be learnt; it needs more iterations (max_iter in
        the hundreds). A fixed point of this update is a fixed point of policy iteration
        with the blended TD target.
    obs_scale : {None, "std"}, default None
        None: y is used as given (the paper). "std": every observation dimension is
        standardised, (y - mean) / s.d. over the fitting data, before anything else, so
        sigma2 (and centres, if given) are in units of the data spread: a scalar sigma2
        then means the per-dimension width sigma2 * Var(y_r). The policy applies the same
        map (``obs_shift_``, ``obs_scale_``).
    mirror : None or a pair (S_y, S_u) of sign lists (+1/-1), default None
        A reflection symmetry of the system that the caller knows (lwlspi.symmetry): fit on
        the data and their mirror images (S_y y, S_u u) -> S_y y_next with the same cost, 2N
        transitions (about twice the time per iteration). None: the data as given (the paper).
        Pendulum with y = (cos q, sin q, qdot): ([1, -1, -1], [-1]). Also in fit_chunks and
        fit_dask (each pass reads the chunks, then their images).

    Numerical safety (docs/lwlspi.md, "Divergence")
    ------------------------------------------------
    on_divergence : {"fallback", "raise"}, default "fallback"
        What fit does when A_k, b_k, theta or the TD error of an iteration is not finite
        (the fitted-Q sweep of evaluation="blended" can grow geometrically until it
        overflows). "fallback": stop, keep the iterates before it (the last finite one is
        the model), converged_ = False, a DivergenceWarning naming the iteration and the
        models, and history_[-1]["diverged"] = {"iteration", "quantity", "models"}.
        "raise": a DivergenceError with the same information. Either way, if the first
        iterate is already not finite, DivergenceError.

    Memory and cores (docs/lwlspi.md, "Memory and cores")
    ------------------------------------------------------
    max_memory : None, int or str such as "2GB", default "2GB"
        Working-memory budget of fit (the input arrays not counted). When the in-memory pass
        (three (N, K) weight arrays) fits, it is used: the result is then bit-identical to
        max_memory=None. Otherwise the statistics are accumulated over chunks of rows sized
        from the budget; the weights are kept between passes for the chunks that half the
        budget holds and recomputed for the others; results agree with the in-memory pass to
        rounding. None: always in memory.
    n_jobs : int >= 1 or -1, default 1
        Threads over chunks (chunked path only; BLAS at one thread each). -1: all cores.
        The partial sums are added in chunk order, so every n_jobs gives the same bytes.
        With threads, glibc's malloc arenas are limited to one for the process (unless
        MALLOC_ARENA_MAX is set): docs/lwlspi.md, "One malloc arena".
    spill_dir : "auto", None or an existing folder, default "auto"
        Chunked path only: the weights of the chunks that the memory cache does not hold are
        written once to an unnamed temporary file in this folder (16 N K bytes; removed when
        the fit ends) and read back at every pass, instead of being recomputed. The same
        bytes as without; faster while the operating system's page cache holds the file
        (Linux and BSD: os.pwritev). "auto": the system's temp folder (TMPDIR), where it is
        on a disk (not tmpfs) and the file takes at most half its free space; otherwise, and
        with None, the weights are recomputed at every pass. Not saved, like n_jobs.
    """

    def __init__(
        self,
        sigma2=0.125,
        w_min=0.03,
        gamma=0.85,
        u_min=-1.0,
        u_max=1.0,
        max_iter=20,
        tol=1e-6,
        ridge=1e-8,
        policy_improvement="box",
        initial_policy=None,
        *,
        normalise_weights=True,
        min_weight=None,
        singular="lstsq",
        rcond=1e-10,
        centres=None,
        accumulation="matmul",
        stop_on_cycle=False,
        damping=0.0,
        select_iterate="last",
        holdout_fraction=0.2,
        obs_scale=None,
        evaluation="local",
        on_divergence="fallback",
        max_memory="2GB",
        n_jobs=1,
        mirror=None,
        spill_dir="auto",
    ):
        self.sigma2 = sigma2
        self.w_min = w_min
        self.gamma = gamma
        self.u_min = u_min
        self.u_max = u_max
        self.max_iter = max_iter
        self.tol = tol
        self.ridge = ridge
        self.policy_improvement = policy_improvement
        self.initial_policy = initial_policy
        self.normalise_weights = normalise_weights
        self.min_weight = min_weight
        self.singular = singular
        self.rcond = rcond
        self.centres = centres
        self.accumulation = accumulation
        self.stop_on_cycle = stop_on_cycle
        self.damping = damping
        self.select_iterate = select_iterate
        self.holdout_fraction = holdout_fraction
        self.obs_scale = obs_scale
        self.evaluation = evaluation
        self.on_divergence = on_divergence
        self.max_memory = max_memory
        self.n_jobs = n_jobs
        self.mirror = mirror
        self.spill_dir = spill_dir

    _PARAMS = (
        "sigma2", "w_min", "gamma", "u_min", "u_max", "max_iter", "tol", "ridge",
        "policy_improvement", "initial_policy", "normalise_weights", "min_weight", "singular",
        "rcond", "centres", "accumulation", "stop_on_cycle", "damping", "select_iterate",
        "holdout_fraction", "obs_scale", "evaluation", "on_divergence",
        "max_memory", "n_jobs", "mirror", "spill_dir",
    )  # fmt: skip
    # switches added after models were saved: left out of the file at their default (None), so
    # a default fit writes the same bytes as before they existed
    _SAVED_ONLY_IF_SET = ("mirror",)
    _REPR_SKIP = ("centres",)  # an array

    def check_params(self, n_obs: int, n_act: int) -> LWLSPI:
        """Validate the hyper-parameters for data with n_obs observation and n_act action
        dimensions, as `fit` does first; raises ValueError naming the bad value and the fix.

        For callers that want to refuse a bad setting before they collect or load any data.
        Returns self.
        """
        for name, v in (("n_obs", n_obs), ("n_act", n_act)):
            if not (isinstance(v, numbers.Integral) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"{name} must be an integer >= 1 (a number of dimensions), got {v!r}")
        self._validate_params(int(n_obs), int(n_act))
        return self

    # -- validation --------------------------------------------------------------------

    def _validate_params(self, R, Q):
        def scalar(name, lo, hi, lo_open, hi_open, fix):
            v = getattr(self, name)
            ok = isinstance(v, numbers.Real) and not isinstance(v, bool) and np.isfinite(v)
            if ok:
                ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
            if not ok:
                lb = "(" if lo_open else "["
                rb = ")" if hi_open else "]"
                raise ValueError(f"{name} must be in {lb}{lo}, {hi}{rb}, got {v!r}: {fix}")
            return float(v)

        scalar("gamma", 0, 1, False, True, "use a discount factor such as 0.85 or 0.99")
        scalar("w_min", 0, 1, True, True, "use an activation threshold such as 0.03")
        scalar("tol", 0, np.inf, False, True, "use a small non-negative tolerance such as 1e-6")
        scalar("ridge", 0, np.inf, False, True, "use a small non-negative ridge such as 1e-8")
        scalar("rcond", 0, 1, True, True, "use a small relative cutoff such as 1e-10")
        if not (isinstance(self.max_iter, numbers.Integral) and not isinstance(self.max_iter, bool)
                and self.max_iter >= 1):
            raise ValueError(f"max_iter must be an integer >= 1, got {self.max_iter!r}: use e.g. 20")
        if self.policy_improvement not in ("box", "clip"):
            raise ValueError(
                f"policy_improvement must be 'box' or 'clip', got {self.policy_improvement!r}"
            )
        if self.singular not in ("lstsq", "solve"):
            raise ValueError(f"singular must be 'lstsq' or 'solve', got {self.singular!r}")
        if self.accumulation not in ("matmul", "einsum"):
            raise ValueError(f"accumulation must be 'matmul' or 'einsum', got {self.accumulation!r}")
        scalar("damping", 0, 1, False, True, "use 0 (the paper) or an averaging weight such as 0.5")
        if self.select_iterate not in ("last", "heldout", "train"):
            raise ValueError(
                f"select_iterate must be 'last', 'heldout' or 'train', got {self.select_iterate!r}"
            )
        scalar("holdout_fraction", 0, 0.5, True, False, "use a share of the data such as 0.2")
        if self.evaluation not in ("local", "blended"):
            raise ValueError(f"evaluation must be 'local' or 'blended', got {self.evaluation!r}")
        if self.obs_scale not in (None, "std"):
            raise ValueError(f"obs_scale must be None or 'std', got {self.obs_scale!r}")
        if not isinstance(self.normalise_weights, bool | np.bool_):
            raise ValueError(f"normalise_weights must be True or False, got {self.normalise_weights!r}")
        if self.on_divergence not in ("fallback", "raise"):
            raise ValueError(
                f"on_divergence must be 'fallback' or 'raise', got {self.on_divergence!r}"
            )
        parse_bytes(self.max_memory)
        if not (isinstance(self.n_jobs, numbers.Integral) and not isinstance(self.n_jobs, bool)
                and (self.n_jobs >= 1 or self.n_jobs == -1)):
            raise ValueError(f"n_jobs must be an integer >= 1 or -1 (all cores), got {self.n_jobs!r}")
        if self.spill_dir is not None and not (isinstance(self.spill_dir, str) and self.spill_dir == "auto"):
            if not (isinstance(self.spill_dir, str | os.PathLike) and os.path.isdir(self.spill_dir)):
                raise ValueError(f"spill_dir must be 'auto', None or an existing folder, got "
                                 f"{self.spill_dir!r}: create it first, or pass 'auto' (the temp "
                                 f"folder) or None to recompute the weights at every pass")
            if not hasattr(os, "pwritev"):
                raise ValueError("spill_dir needs os.pwritev (Linux, BSD), which this system lacks: pass "
                                 "spill_dir=None")
            try:  # the fit creates its file there only after the allocation: fail now, not then
                tempfile.TemporaryFile(dir=self.spill_dir).close()
            except OSError as e:
                raise ValueError(f"spill_dir {str(self.spill_dir)!r}: cannot create a file there "
                                 f"({e.strerror}): pass a writable folder, or None to recompute "
                                 f"the weights at every pass") from None
        if not isinstance(self.stop_on_cycle, bool | np.bool_):
            raise ValueError(f"stop_on_cycle must be True or False, got {self.stop_on_cycle!r}")
        if self.min_weight is not None:
            scalar("min_weight", 0, np.inf, False, True, "use None (= M) or a non-negative weight")
        if self.initial_policy is not None and not callable(self.initial_policy):
            raise ValueError(
                f"initial_policy must be None (pi_0 = 0) or a callable y -> u, got "
                f"{self.initial_policy!r}"
            )
        check_mirror(self.mirror, R, Q)
        sigma2 = _vector_param("sigma2", self.sigma2, R, positive=True)
        u_min = _vector_param("u_min", self.u_min, Q)
        u_max = _vector_param("u_max", self.u_max, Q)
        for name, bound in (("u_min", u_min), ("u_max", u_max)):
            if np.any(np.abs(bound) > MAX_ABS_VALUE):
                raise ValueError(
                    f"{name} must be within +-{MAX_ABS_VALUE:g} (the features of larger commands "
                    f"overflow), got {bound.tolist()}: use the actuator's real limits"
                )
        if np.any(u_min >= u_max):
            i = int(np.flatnonzero(u_min >= u_max)[0])
            raise ValueError(
                f"u_min must be < u_max in every dimension, got u_min[{i}]={u_min[i]} >= "
                f"u_max[{i}]={u_max[i]}: swap or widen the bounds"
            )
        return sigma2, u_min, u_max

    def _validate_data(self, y, u, y_next, j, terminal, sample_weight, require_positive=True):
        lim = MAX_ABS_VALUE
        y = _as_float_array("y", y, 2, limit=lim)
        u = _as_float_array("u", u, 2, limit=lim)
        y_next = _as_float_array("y_next", y_next, 2, limit=lim)
        j = _as_float_array("j", j, 1, limit=lim)
        N, R = y.shape
        for name, arr, shape in (("u", u, (N, u.shape[1])), ("y_next", y_next, (N, R)), ("j", j, (N,))):
            if arr.shape != shape:
                raise DimensionError(
                    f"{name} must have shape {shape} to match y of shape {y.shape}, got {arr.shape}"
                )
        if terminal is None:
            terminal = np.zeros(N, dtype=bool)
        else:
            terminal = np.asarray(terminal)
            if terminal.shape != (N,):
                raise DimensionError(f"terminal must have shape ({N},), got {terminal.shape}")
            if terminal.dtype != bool:
                bad = ~np.isin(terminal, (0, 1))
                if bad.any():
                    i = int(np.flatnonzero(bad)[0])
                    raise ValueError(f"terminal must be boolean (or 0/1), got {terminal[i].item()!r} at row {i}: "
                                     f"pass True where the transition ends the episode, else False")
                terminal = terminal.astype(bool)
        if sample_weight is None:
            sample_weight = np.ones(N)
        else:
            sample_weight = _as_float_array("sample_weight", sample_weight, 1, limit=MAX_ABS_VALUE)
            if sample_weight.shape != (N,):
                raise DimensionError(
                    f"sample_weight must have shape ({N},), got {sample_weight.shape}"
                )
            if np.any(sample_weight < 0):
                i = int(np.flatnonzero(sample_weight < 0)[0])
                raise ValueError(f"sample_weight must be >= 0, got {sample_weight[i]} at row {i}: pass 0 "
                                 f"to leave a transition out")
            if require_positive and not np.any(sample_weight > 0):
                raise ValueError("sample_weight must have at least one positive entry, got all 0: "
                                 "give the transitions to fit a positive weight")
        return y, u, y_next, j, terminal, sample_weight

    def _check_obs(self, name, y):
        y = _as_float_array(name, y, 2, empty_ok=True)  # no rows: an empty answer
        if y.shape[1] != self.n_obs_:
            raise DimensionError(
                f"{name} must have {self.n_obs_} columns (the observation size seen in fit), got "
                f"shape {y.shape}"
            )
        return y

    # -- fit: Algorithm 1 ----------------------------------------------------------------

    def fit(self, y, u, y_next, j, terminal=None, sample_weight=None):
        """Run Algorithm 1 on transition data.

        y : ndarray of shape (N, R); u : (N, Q); y_next : (N, R); j : (N,);
        terminal : None or bool array of shape (N,) (a terminal transition has no successor
        term); sample_weight : None or non-negative array of shape (N,) multiplying the weights.
        Returns self.
        """
        if self.mirror is not None:  # beyond the paper: the data and their mirror images (symmetry.py)
            arrays = self._validate_data(y, u, y_next, j, terminal, sample_weight)
            signs = check_mirror(self.mirror, arrays[0].shape[1], arrays[1].shape[1])
            y, u, y_next, j, terminal, sample_weight = mirror_transitions(*arrays, *signs)
        with self._refit():
            data = self._prepare(y, u, y_next, j, terminal, sample_weight)
            self._warn_constant_commands(command_range(data.u, data.s))
            centres = self._allocate(data)                   # Sec. IV-A: the local models
            self._set_model(data, centres)
            lstd = self._lstd(data, centres)                  # weights (13), Alg. 1 line 1
            self._run(lstd, data.M)
        return self

    def fit_chunks(self, source):
        """Algorithm 1 on transitions read chunk by chunk from a source, never all at once.

        source : a callable returning an iterable of chunks, or a re-iterable (e.g. a list);
        a chunk is (y, u, y_next, j), (y, u, y_next, j, terminal) or (y, u, y_next, j,
        terminal, sample_weight) with the shapes of ``fit`` (terminal, sample_weight may be
        None). The source is read once to check and count (twice with obs_scale="std"),
        once for the allocation, once for the setup, once for the first iteration and then
        once per iteration, and once more for select_iterate != "last"; with mirror, each
        pass reads it twice (the chunks, then their mirror images: the rows of ``fit``). Rows
        are numbered in source order (held-out blocks, allocation order). Always the chunked path (max_memory sizes the chunks; None: the
        source's chunks as they are): the result equals ``fit`` on the concatenated arrays
        to rounding. Returns self.
        """
        self._check_streamed("fit_chunks")
        with self._refit():
            data = _Stream(self, source).scan()
            self._warn_constant_commands(data.u_range)
            budget = parse_bytes(self.max_memory)
            centres = self._allocate_stream(data)
            self._set_model(data, centres)
            K = centres.shape[0]
            rows = self._chunk_rows or (chunk_rows(budget, K, data.M) if budget else data.N)
            self._run(self._chunked(data, centres, rows, budget), data.M)
        return self

    def _check_streamed(self, name) -> None:
        """Refuse what a fit over chunks cannot do: the einsum reference runs on arrays in memory."""
        if self.accumulation == "einsum":
            raise ValueError(f"accumulation='einsum' is the in-memory reference of fit(); {name} "
                             f"accumulates chunk by chunk (matmul): use accumulation='matmul', or "
                             f"fit() on the arrays")

    @contextmanager
    def _refit(self):
        """A fit replaces the fitted state whole or not at all: one that raises (bad data, a
        DivergenceError, a source that changed) leaves the earlier fit, or none, as it was."""
        def fitted():
            return {k: v for k, v in vars(self).items() if k.endswith("_") or k == "_initial_policy_lost"}

        before = fitted()
        try:
            yield
        except BaseException:
            for k in fitted():
                delattr(self, k)
            vars(self).update(before)
            raise

    def _run(self, lstd, M) -> None:
        """Alg. 1 lines 2-10 on a pass over the data, then the choice of iterate; lstd closed after."""
        try:
            self._warn_low_weight(lstd.total_weight, M)
            history = self._iterate(lstd)                         # Alg. 1 lines 2-10
            self._select(history, lstd)
        finally:
            lstd.close()

    def _allocate_stream(self, data) -> np.ndarray:
        """Sec. IV-A over a stream: the one pass in order, carrying the centres from chunk to chunk."""
        if self.centres is not None:
            return self._given_centres(data.n_obs)
        centres = np.empty((0, data.n_obs))
        for _, _, c in data.chunks(data.N):
            centres = allocate_centres(c.y[c.s > 0], 1.0 / data.sigma2, self.w_min, centres=centres)
        return centres

    def _prepare(self, y, u, y_next, j, terminal, sample_weight) -> Transitions:
        """Validated data in the model's units (obs_scale) with the held-out rows' weight set to 0."""
        y, u, y_next, j, terminal, s = self._validate_data(y, u, y_next, j, terminal, sample_weight)
        N, R = y.shape
        Q = u.shape[1]
        sigma2, u_min, u_max = self._validate_params(R, Q)
        # ---- beyond the paper: observation scaling and held-out transitions (off by default)
        shift, scale = np.zeros(R), np.ones(R)
        if self.obs_scale == "std":
            shift, scale = _standardisation(y, s)
            y = (y - shift) / scale
            y_next = (y_next - shift) / scale
        heldout = None
        if self.select_iterate == "heldout":
            heldout = _holdout_mask(N, self.holdout_fraction) & (s > 0)
            if heldout.all() or not heldout.any():
                raise ValueError(
                    f"holdout_fraction={self.holdout_fraction} leaves no data to fit or none to "
                    f"hold out with N={N} transitions: use select_iterate='train' or more data"
                )
            s = np.where(heldout, 0.0, s)
        return Transitions(y=y, u=u, y_next=y_next, j=j, live=(~terminal).astype(float), s=s,
                     heldout=heldout, sigma2=sigma2, u_min=u_min, u_max=u_max,
                     obs_shift=shift, obs_scale=scale)

    def _given_centres(self, R) -> np.ndarray:
        """The centres given to the constructor, checked: (K, R), K >= 1, finite."""
        fix = ": pass centres=None to allocate them from the data, or an array of shape (K, R)"
        centres = _as_float_array("centres", self.centres, 2, fix=fix, empty_ok=True, finite_ok=True).copy()
        if centres.shape[0] == 0 or centres.shape[1] != R:
            raise DimensionError(f"centres must have shape (K, {R}) with K >= 1, got {centres.shape}{fix}")
        if not np.all(np.isfinite(centres)):
            raise ValueError(f"centres contains NaN or inf (first in row "
                             f"{int(np.argwhere(~np.isfinite(centres))[0, 0])}){fix}")
        return centres

    def _allocate(self, data) -> np.ndarray:
        """Sec. IV-A: the centres, one pass over the data with positive weight, in order (K, R)."""
        R = data.y.shape[1]
        if self.centres is not None:
            return self._given_centres(R)
        return allocate_centres(data.y[data.s > 0], 1.0 / data.sigma2, self.w_min)

    def _set_model(self, data, centres) -> None:
        """The fitted state that the policy needs (the weights, the bounds, the units)."""
        self.n_obs_, self.n_act_ = data.n_obs, data.n_act
        self.obs_shift_, self.obs_scale_ = data.obs_shift, data.obs_scale
        self.centres_ = centres
        self.sigma2_ = data.sigma2
        self.u_min_, self.u_max_ = data.u_min, data.u_max
        self._initial_policy_lost = False

    _chunk_rows = None  # tests set rows per chunk here to force the chunked path

    def _lstd(self, data, centres):
        """The pass over the data: in memory if it fits max_memory (or einsum), else in chunks."""
        N, K, M = data.y.shape[0], centres.shape[0], data.M
        budget = parse_bytes(self.max_memory)
        rows = self._chunk_rows
        if rows is None and (budget is None or self.accumulation == "einsum"
                             or in_memory_bytes(N, K, M) <= budget):
            return _InMemoryLSTD(self, data, centres)
        return self._chunked(data, centres, rows or even_chunks(N, chunk_rows(budget, K, M)), budget)

    def _chunked(self, data, centres, rows, budget) -> ChunkedLSTD:
        """The chunked pass: `rows` per chunk, n_jobs threads, half the budget for kept weights."""
        n_jobs = (os.cpu_count() or 1) if self.n_jobs == -1 else self.n_jobs
        n_jobs = chunk_threads(budget, int(rows), centres.shape[0], data.M, n_jobs)
        return ChunkedLSTD(self, data, centres, int(rows), n_jobs,
                           cache_bytes=0 if budget is None else budget // 2, spill_dir=self.spill_dir)

    def _warn_constant_commands(self, ranges) -> None:
        """DataWeightWarning for command dimensions that take one value in all the data fitted:
        the data then say nothing of that command's effect, and the policy there is whatever
        the minimiser makes of rounding (a bound, or 0 with "clip")."""
        if ranges is None:
            return
        lo, hi = ranges
        same = np.flatnonzero(lo == hi)
        if same.size:
            warnings.warn(
                f"u[:, {same.tolist()}] takes one value in every transition fitted "
                f"({lo[same].tolist()}): the data say nothing of that command's effect, so the policy "
                f"for it is arbitrary; fit on data that vary the command (babbling)",
                DataWeightWarning,
                stacklevel=caller_stacklevel(),
            )

    def _warn_low_weight(self, total, M) -> None:
        """DataWeightWarning for the models whose data weight sum_n w_kn s_n is below min_weight."""
        min_weight = float(M if self.min_weight is None else self.min_weight)
        low = np.flatnonzero(total < min_weight)
        if low.size:
            warnings.warn(
                f"{low.size} of {total.size} local models have a total data weight below min_weight="
                f"{min_weight:g} (smallest {total.min():.3g}, models {low[:10].tolist()}"
                f"{'...' if low.size > 10 else ''}): their theta is poorly determined; use more "
                f"data, a larger sigma2 or a larger w_min",
                DataWeightWarning,
                stacklevel=caller_stacklevel(),
            )

    def _iterate(self, lstd) -> list[dict]:
        """Alg. 1 lines 2-10: evaluate (13)-(14), improve (18), until the stopping rule holds."""
        lstd.start()                                                   # line 2: pi_0
        history: list[dict] = []
        thetas = np.empty((self.max_iter,) + lstd.theta_shape)
        norms = np.empty((self.max_iter, lstd.theta_shape[0]))  # ||theta_k|| of every iterate
        theta_old = None
        systems = None  # the scaled systems of the last A; evaluation="blended" keeps one A
        self.converged_, self.cycle_ = False, None
        for it in range(1, self.max_iter + 1):
            t_start = time.perf_counter()
            with np.errstate(over="ignore", invalid="ignore"):  # non-finite values are caught below
                A, b = lstd.statistics(theta_old)                      # lines 4-6
                bad = _nonfinite_models(A=A, b_k=b)
                if bad is None:
                    if systems is None or systems.A is not A:
                        systems = ScaledSystems(A, lstd.diag_phi, self.ridge, self.rcond, self.singular)
                    theta, n_def = systems.solve(b)                    # line 7, (14)
                    bad = _nonfinite_models(theta=theta)
            if bad is not None:
                self._diverged(history, it, *bad)
                break
            thetas[it - 1], norms[it - 1] = theta, _norms(theta)
            theta_pol = self._averaged(theta, theta_old)
            rel = _relative_change(theta, theta_old)  # the undamped update against the policy's theta
            stop = rel < self.tol
            record = {"iteration": it, "relative_change": rel, "td_rms": 0.0, "theta": theta_pol,
                      "n_rank_deficient": n_def, "cycle": None, "seconds": 0.0}
            if not stop and it > 2:
                record["cycle"] = _cycle(theta, norms[it - 1], thetas[: it - 2], norms[: it - 2],
                                         self.tol, it)
                if record["cycle"] is not None:
                    self.cycle_ = self.cycle_ or dict(record["cycle"], detected_at=it)
                    stop = self.stop_on_cycle
            improve = not stop and it < self.max_iter
            with np.errstate(over="ignore", invalid="ignore"):
                record["td_rms"] = lstd.improve(theta, theta_pol, improve)  # TD error (6); line 9
            if not np.isfinite(record["td_rms"]):
                self._diverged(history, it, "td_rms", lstd.td_models())
                break
            history.append(record)
            theta_old = theta_pol
            self.converged_ = rel < self.tol
            record["seconds"] = time.perf_counter() - t_start  # wall time of this iteration
            if stop:
                break
        return history

    def _diverged(self, history, it, quantity, models) -> None:
        """Iteration it is not finite: raise, or keep the iterates before it (on_divergence)."""
        models = [int(k) for k in models]
        shown = f"{models[:10]}{'...' if len(models) > 10 else ''}"
        what = (f"iteration {it}: {quantity} is not finite (NaN or inf) for {len(models)} "
                f"local model(s) {shown}")
        fix = ("a smaller gamma, a larger ridge, evaluation='local', fewer local models (a "
               "larger sigma2), or select_iterate='train'")
        self.converged_ = False
        if self.on_divergence == "raise" or not history:
            kept = "no finite iterate to keep" if not history else "on_divergence='raise'"
            raise DivergenceError(f"LWLSPI diverged at {what} ({kept}): try {fix}", it, quantity,
                                  models)
        history[-1]["diverged"] = {"iteration": it, "quantity": quantity, "models": models}
        warnings.warn(
            f"LWLSPI diverged at {what}: the model keeps iterate {it - 1}, the last finite one, "
            f"and converged_ is False; try {fix}, or on_divergence='raise'",
            DivergenceWarning,
            stacklevel=caller_stacklevel(),
        )

    def _averaged(self, theta, theta_old):
        """The policy's theta: bar theta = (1 - damping) theta + damping bar theta_old (damping 0: theta)."""
        if theta_old is None or not self.damping:
            return theta
        return (1.0 - self.damping) * theta + self.damping * theta_old

    def _select(self, history, lstd) -> None:
        """The iterate the model keeps (select_iterate): the last, or the smallest Bellman residual."""
        self.n_iter_ = len(history)
        self.history_ = history
        self.selected_iteration_ = len(history)
        if self.select_iterate != "last":
            res = lstd.bellman_residuals([h["theta"] for h in history])
            for h, r in zip(history, res, strict=True):
                h["bellman_residual"] = r
            self.selected_iteration_ = int(np.argmin(res)) + 1
        self.theta_ = history[self.selected_iteration_ - 1]["theta"]

    # -- policy ------------------------------------------------------------------------

    def _initial_at(self, y_next):
        """pi_0 at successors given in the model's units: the callable sees observations as given."""
        if self.obs_scale == "std" and self.initial_policy is not None:
            y_next = y_next * self.obs_scale_ + self.obs_shift_
        return self._initial_actions(y_next)

    def _initial_actions(self, y):
        n, Q = y.shape[0], self.n_act_
        if getattr(self, "_initial_policy_lost", False):
            raise ValueError(
                "policy_at(0) is not available: the model was saved with a callable "
                "initial_policy, which cannot be stored in the .npz file; call the original "
                "callable yourself, or refit"
            )
        if self.initial_policy is None:
            u0 = np.zeros((n, Q))  # pi_0(y) = 0
        else:
            u0 = np.asarray(self.initial_policy(y), dtype=float)
            if u0.shape == (n,) and Q == 1:
                u0 = u0[:, None]
            if u0.shape != (n, Q):
                raise DimensionError(
                    f"initial_policy must map y of shape {y.shape} to u of shape ({n}, {Q}), "
                    f"got {u0.shape}"
                )
            if not np.all(np.isfinite(u0)):
                raise ValueError("initial_policy returned NaN or inf")
        return np.clip(u0, self.u_min_, self.u_max_)

    def _derivative_table(self, theta):
        """The per-model quantities blended by (16)-(18), side by side: (K, Q*Q + Q*R + Q)."""
        K = theta.shape[0]
        L_u, L_y, l_1 = local_derivatives(theta, self.n_obs_, self.n_act_)
        return np.concatenate([L_u.reshape(K, -1), L_y.reshape(K, -1), l_1], axis=1)

    def _greedy_from_blend(self, blended, y):
        """(18) the improved policy at y (n, R) from sum_k hat w_k [L^u_k, L^y_k, l^1_k] (n, .)."""
        return self._minimise(*self._blended_quadratic(blended, y))

    def _blended_quadratic(self, blended, y):
        """H (n, Q, Q) and g (n, Q) of the blended model's quadratic in u at y (improvement.py)."""
        n = y.shape[0]
        R, Q = self.n_obs_, self.n_act_
        H = blended[:, : Q * Q].reshape(n, Q, Q)  # sum_k hat w_k L^u_k
        G = blended[:, Q * Q : Q * Q + Q * R].reshape(n, Q, R)
        g = np.einsum("nqr,nr->nq", G, y) + blended[:, Q * Q + Q * R :]  # sum_k hat w_k (L^y_k y + l^1_k)
        return H, g

    def _minimise(self, H, g):
        """The command (18) for the quadratics (H, g): box minimiser, or clipped (18)."""
        if self.policy_improvement == "box":
            return box_minimise(H, g, self.u_min_, self.u_max_)
        return clip_minimise(H, g, self.u_min_, self.u_max_)

    def _greedy(self, theta, Wt, y, table=None):
        """(18) the improved policy at y (n, R) given hat w (n, K): box minimiser or clipped (18).

        table : the ``_derivative_table(theta)``, when the caller keeps it between queries.
        """
        if table is None:
            table = self._derivative_table(theta)
        return self._greedy_from_blend(Wt @ table, y)

    def _command(self, theta, Wt, y, table=None):
        """``_greedy`` for the user: where the blended model overflows (its quadratic or u not
        finite), pi_0 = 0 clipped into the box, with a DivergenceWarning. Never NaN (nor an
        error of the minimiser) for finite y; the other rows are minimised as ``_greedy`` does."""
        if table is None:
            table = self._derivative_table(theta)
        u, bad = self._commands_from_blend(Wt @ table, y)
        return self._fallback(u, bad)

    def _commands_from_blend(self, blended, y):
        """The commands of (18) from the blended table at y, and the rows whose quadratic or
        command is not finite (for ``_fallback``). Row by row: the rows of several policies of
        this model, stacked, give each policy's commands (``policies_at``)."""
        with np.errstate(over="ignore", invalid="ignore"):
            H, g = self._blended_quadratic(blended, y)
            bad = ~(np.all(np.isfinite(H), axis=(1, 2)) & np.all(np.isfinite(g), axis=1))
            if not bad.any():
                u = self._minimise(H, g)
            else:  # the minimisers work row by row: the others' commands are those of _greedy
                u = np.empty_like(g)
                u[~bad] = self._minimise(H[~bad], g[~bad])
        return u, bad | ~np.all(np.isfinite(u), axis=1)

    def _fallback(self, u, bad):
        """u with the rows `bad` (a blended model that overflows) set to pi_0 = 0 clipped into
        the box, with a DivergenceWarning."""
        if bad.any():
            u[bad] = np.clip(0.0, self.u_min_, self.u_max_)
            warnings.warn(
                f"the blended model is not finite at {int(bad.sum())} of {bad.size} states (first "
                f"row {int(np.flatnonzero(bad)[0])}): the command there is 0 clipped into "
                f"[u_min, u_max]; such states are far outside the data, or theta is huge "
                f"(see converged_ and history_)",
                DivergenceWarning,
                stacklevel=caller_stacklevel(),
            )
        return u

    def _scaled(self, y):
        """The observation in the model's units: (y - obs_shift_) / obs_scale_ (identity by default)."""
        if getattr(self, "obs_scale", None) is None:
            return y
        return (y - self.obs_shift_) / self.obs_scale_

    def weights(self, y) -> np.ndarray:
        """hat w_k(y), the normalised weights of (12): (n, R) -> (n, K)."""
        _check_fitted(self)
        y = self._scaled(self._check_obs("y", y))
        return normalised_weights(y, self.centres_, 1.0 / self.sigma2_)

    def policy(self, y) -> np.ndarray:
        """The learnt policy: y of shape (n, R) -> u of shape (n, Q), inside [u_min, u_max]."""
        _check_fitted(self)
        y = self._scaled(self._check_obs("y", y))
        return self._command(self.theta_, self._policy_weights(y), y, self._policy_table_now())

    def _policy_table_now(self):
        """The derivative table of theta_, made once per theta_ (what ``policy`` blends)."""
        cached = getattr(self, "_policy_table", None)
        if cached is None or cached[0] is not self.theta_:
            cached = self._policy_table = (self.theta_, self._derivative_table(self.theta_))
        return cached[1]

    def _policy_weights(self, y):
        """hat w at y (in the model's units) for a policy: far outside the data the exponents
        may overflow, and ``_command`` answers there (pi_0 clipped, with a warning)."""
        with np.errstate(over="ignore", invalid="ignore"):
            return normalised_weights(y, self.centres_, 1.0 / self.sigma2_)

    def q_value(self, y, u) -> np.ndarray:
        """(12) tilde Q(y, u) = sum_k hat w_k(y) theta_k . phi(y, u): (n, R), (n, Q) -> (n,)."""
        _check_fitted(self)
        y = self._scaled(self._check_obs("y", y))
        u = _as_float_array("u", u, 2, empty_ok=True)
        if u.shape != (y.shape[0], self.n_act_):
            raise DimensionError(f"u must have shape ({y.shape[0]}, {self.n_act_}), got {u.shape}")
        Wt = normalised_weights(y, self.centres_, 1.0 / self.sigma2_)
        return np.einsum("nk,nk->n", Wt, quadratic_features(y, u) @ self.theta_.T)

    def local_derivatives(self):
        """(31) L^u (K, Q, Q), L^y (K, Q, R), l^1 (K, Q) of the fitted local models."""
        _check_fitted(self)
        return local_derivatives(self.theta_, self.n_obs_, self.n_act_)

    def policy_at(self, i: int) -> Callable[[np.ndarray], np.ndarray]:
        """The policy after iteration i (0 = the initial policy): a callable y (n, R) -> u (n, Q)."""
        self._check_iteration(i)
        if i == 0:

            def pi0(y):
                return self._initial_actions(self._check_obs("y", y))

            return pi0
        theta = self.history_[i - 1]["theta"]
        table = self._derivative_table(theta)

        def pi(y):
            y = self._scaled(self._check_obs("y", y))
            return self._command(theta, self._policy_weights(y), y, table)

        return pi

    def _check_iteration(self, i) -> None:
        """i names a policy of this fit (0 .. n_iter_), and pi_0 is still known if i = 0."""
        _check_fitted(self)
        if not (isinstance(i, numbers.Integral) and 0 <= i <= self.n_iter_):
            raise ValueError(f"i must be an integer in [0, {self.n_iter_}] (n_iter_), got {i!r}")
        if i == 0 and self._initial_policy_lost:
            self._initial_actions(np.zeros((0, self.n_obs_)))  # raises the explanation

    def policies_at(self, iterations) -> Callable[[np.ndarray], np.ndarray]:
        """The policies after several iterations at once (Fig. 3c evaluates every one): a callable
        y of shape (m, n, R) -> u of shape (m, n, Q) with u[k] = policy_at(iterations[k])(y[k]),
        bit for bit. The weights of all m n rows are computed in one call and the commands in one
        minimisation (every policy of a model shares its centres and box), so a rollout of all m
        policies side by side makes the numpy calls of one."""
        its = list(iterations)
        for i in its:
            self._check_iteration(i)  # as policy_at: 2.7 or "2" is refused, not rounded
        its = [int(i) for i in its]
        tables = {i: self._derivative_table(self.history_[i - 1]["theta"]) for i in set(its) if i > 0}
        learnt = [k for k, i in enumerate(its) if i > 0]

        def pi(y):
            y = np.asarray(y, dtype=float)
            if y.ndim != 3 or y.shape[0] != len(its):
                raise DimensionError(f"policies_at({its}) expects y of shape ({len(its)}, n, R), one block "
                                     f"of observations per iteration, got shape {y.shape}")
            m, n = y.shape[:2]
            checked = self._check_obs("y", y.reshape(m * n, -1))
            ys = self._scaled(checked).reshape(m, n, -1)
            u = np.empty((m, n, self.n_act_))
            for k, i in enumerate(its):
                if i == 0:
                    u[k] = self._initial_actions(checked[k * n:(k + 1) * n])
            if learnt:
                rows = ys[learnt].reshape(len(learnt) * n, -1)
                W = self._policy_weights(rows).reshape(len(learnt), n, -1)
                blended = np.concatenate([W[b] @ tables[its[k]] for b, k in enumerate(learnt)])
                commands, bad = self._commands_from_blend(blended, rows)
                u[learnt] = self._fallback(commands, bad).reshape(len(learnt), n, -1)
            return u

        return pi

    # -- persistence -------------------------------------------------------------------

    def save(self, path) -> None:
        """Write the fitted model to one .npz file (plain arrays and a JSON header; no pickle).

        The same fit gives the same bytes: the per-iteration wall times in ``history_`` are
        not saved (they are NaN after ``load``), nor are ``n_jobs`` and ``spill_dir`` (how a
        fit ran, not what it gives; their defaults after ``load``); everything that
        predicts is, bit for bit.
        """
        _check_fitted(self)
        params = {k: _jsonable(v) for k, v in self.get_params().items() if k not in ("initial_policy", "n_jobs", "spill_dir")
                  and not (k in self._SAVED_ONLY_IF_SET and v is None)}
        if self.initial_policy is not None or self._initial_policy_lost:
            initial = "callable"
        else:
            initial = "zeros"
        header = {
            "format": _FORMAT,
            "version": __version__,
            "params": params,
            "initial_policy": initial,
            "n_obs": self.n_obs_,
            "n_act": self.n_act_,
            "n_iter": self.n_iter_,
            "converged": bool(self.converged_),
            "cycle": self.cycle_,
            "history_cycle": [h["cycle"] for h in self.history_],
            "history_n_rank_deficient": [h["n_rank_deficient"] for h in self.history_],
            "history_diverged": [h.get("diverged") for h in self.history_],
            "selected_iteration": self.selected_iteration_,
        }
        arrays = {
            "header": np.str_(json.dumps(header)),
            "centres": self.centres_,
            "theta": self.theta_,
            "sigma2": self.sigma2_,
            "u_min": self.u_min_,
            "u_max": self.u_max_,
            "history_theta": np.stack([h["theta"] for h in self.history_]),
            "history_relative_change": np.array([h["relative_change"] for h in self.history_]),
            "history_td_rms": np.array([h["td_rms"] for h in self.history_]),
            "obs_shift": self.obs_shift_,
            "obs_scale": self.obs_scale_,
        }
        # whole or not at all: a failed write (disk full, a size limit) leaves an earlier file as it was
        atomic_write(path, lambda f: np.savez(f, **arrays))

    @classmethod
    def load(cls, path) -> LWLSPI:
        """Read a model written by ``save``. The loaded model predicts bit for bit the same."""
        not_ours = f"{path} is not an LWLSPI model file (one written by LWLSPI.save)"
        try:
            data = np.load(path, allow_pickle=False)
        except (FileNotFoundError, IsADirectoryError, PermissionError):
            raise
        except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:  # ValueError: numpy's
            raise ValueError(f"{not_ours}: numpy cannot read it as .npz") from exc  # "pickled data"
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError(f"{not_ours}: it holds one array, not a model's .npz")
        with data:
            if "header" not in data.files:
                raise ValueError(f"{not_ours}: it has no 'header' entry")
            try:
                header = json.loads(str(data["header"]))
            except (ValueError, zipfile.BadZipFile) as exc:
                raise ValueError(f"{not_ours}: its header cannot be read ({exc})") from exc
            if not isinstance(header, dict) or header.get("format") != _FORMAT:
                found = header.get("format") if isinstance(header, dict) else type(header).__name__
                raise ValueError(f"{not_ours}: format {found!r}")
            arrays = {k: data[k] for k in data.files if k != "header"}
        _check_saved(header, arrays, f"{path} is a damaged LWLSPI model file")
        model = cls(**header["params"], initial_policy=None)
        model.n_obs_, model.n_act_ = header["n_obs"], header["n_act"]
        model.centres_ = arrays["centres"]
        model.theta_ = arrays["theta"]
        model.sigma2_ = arrays["sigma2"]
        model.u_min_, model.u_max_ = arrays["u_min"], arrays["u_max"]
        model.n_iter_ = header["n_iter"]
        model.selected_iteration_ = header.get("selected_iteration", header["n_iter"])
        R = header["n_obs"]
        model.obs_shift_ = arrays.get("obs_shift", np.zeros(R))
        model.obs_scale_ = arrays.get("obs_scale", np.ones(R))
        model.converged_ = header["converged"]
        model.cycle_ = header["cycle"]
        model._initial_policy_lost = header["initial_policy"] == "callable"
        model.history_ = [
            {
                "iteration": i + 1,
                "relative_change": float(arrays["history_relative_change"][i]),
                "td_rms": float(arrays["history_td_rms"][i]),
                "theta": arrays["history_theta"][i],
                "n_rank_deficient": header["history_n_rank_deficient"][i],
                "cycle": header["history_cycle"][i],
                "seconds": float("nan"),  # wall times are not saved: the file is deterministic
            }
            for i in range(model.n_iter_)
        ]
        for h, diverged in zip(model.history_, header.get("history_diverged", []), strict=False):
            if diverged is not None:
                h["diverged"] = diverged
        return model


# ---------------------------------------------------------------------------------------
# the data side of Algorithm 1: everything that is a sum or a map over the transitions
# ---------------------------------------------------------------------------------------


def policies_side_by_side(models) -> Callable[[np.ndarray], np.ndarray]:
    """The policies of several fitted models at once: a callable y of shape (m, n, R) -> u of
    shape (m, n, Q) with u[k] = models[k].policy(y[k]), bit for bit (a rollout of many trials'
    policies in one loop). Each model's weights and blended quadratic are its own; the commands
    of the models that share the minimiser and the box are computed in one minimisation."""
    models = list(models)
    for m in models:
        _check_fitted(m)
    if len({m.n_act_ for m in models}) > 1:
        raise DimensionError(f"policies_side_by_side needs models of one command width, got Q = "
                             f"{[m.n_act_ for m in models]}: pass the models of one system")
    tables = [m._policy_table_now() for m in models]
    groups: dict[tuple, list[int]] = {}  # models whose rows one minimisation can take
    for k, m in enumerate(models):
        key = (m.n_obs_, m.n_act_, m.policy_improvement, np.asarray(m.u_min_, float).tobytes(),
               np.asarray(m.u_max_, float).tobytes())
        groups.setdefault(key, []).append(k)

    def pi(y):
        y = np.asarray(y, dtype=float)
        if y.ndim != 3 or y.shape[0] != len(models):
            raise DimensionError(f"policies_side_by_side of {len(models)} models expects y of shape "
                                 f"({len(models)}, n, R), one block of observations per model, got shape {y.shape}")
        u = np.empty(y.shape[:2] + (models[0].n_act_ if models else 0,))
        for ks in groups.values():
            ys, blended = [], []
            for k in ks:
                m = models[k]
                yk = m._scaled(m._check_obs("y", y[k]))
                blended.append(m._policy_weights(yk) @ tables[k])
                ys.append(yk)
            commands, bad = models[ks[0]]._commands_from_blend(np.concatenate(blended), np.concatenate(ys))
            n = y.shape[1]
            for b, k in enumerate(ks):
                u[k] = models[k]._fallback(commands[b * n:(b + 1) * n], bad[b * n:(b + 1) * n])
        return u

    return pi


@dataclass
class Transitions:
    """The transitions as fit uses them: y, y_next in the model's units (obs_scale applied).

    y, y_next : (N, R); u : (N, Q); j : (N,); live : (N,), 1.0 where the transition has a
    successor, 0.0 where it is terminal; s : (N,) sample weights, 0 on held-out rows;
    heldout : None or (N,) bool.
    """

    y: np.ndarray
    u: np.ndarray
    y_next: np.ndarray
    j: np.ndarray
    live: np.ndarray
    s: np.ndarray
    heldout: np.ndarray | None
    sigma2: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    obs_shift: np.ndarray
    obs_scale: np.ndarray
    cache: Any = None  # the chunked pass keeps a chunk's weights here (a dict, or on the spill file)

    @property
    def M(self) -> int:
        return n_features(self.y.shape[1], self.u.shape[1])

    @property
    def N(self) -> int:
        return self.y.shape[0]

    @property
    def n_obs(self) -> int:
        return self.y.shape[1]

    @property
    def n_act(self) -> int:
        return self.u.shape[1]

    def rows(self, a, e) -> Transitions:
        """Rows a:e (views, no copies)."""
        return replace(self, y=self.y[a:e], u=self.u[a:e], y_next=self.y_next[a:e], j=self.j[a:e],
                       live=self.live[a:e], s=self.s[a:e],
                       heldout=None if self.heldout is None else self.heldout[a:e], cache=None)

    def chunks(self, rows):
        """(a, e, rows a:e) for consecutive chunks of at most `rows` rows."""
        for a in range(0, self.N, rows):
            e = min(a + rows, self.N)
            yield a, e, self.rows(a, e)


def read_chunk(model, chunk, name, where, skip_empty=False):
    """One chunk of a stream (fit_chunks) or one shard (fit_dask) validated as ``fit`` takes its
    arrays: (y, u, y_next, j[, terminal[, sample_weight]]), or a callable that returns them.
    Errors are prefixed with `where` (the count of items with `name`); with `skip_empty`, a
    chunk of no rows gives None. Returns (y, u, y_next, j, terminal, sample_weight)."""
    chunk = tuple(chunk() if callable(chunk) else chunk)
    if not 4 <= len(chunk) <= 6:
        raise DimensionError(f"{name}: expected (y, u, y_next, j[, terminal[, sample_weight]]), got "
                             f"{len(chunk)} items")
    chunk = chunk + (None,) * (6 - len(chunk))
    if skip_empty and np.shape(chunk[0])[:1] == (0,):
        return None
    try:
        return model._validate_data(*chunk, require_positive=False)
    except ValueError as exc:
        raise type(exc)(f"{where}: {exc}") from exc


def command_range(u, s):
    """The smallest and largest command of each dimension over the rows of positive weight:
    ((Q,), (Q,)), or None if no row has a positive weight."""
    pos = s > 0
    return (u[pos].min(axis=0), u[pos].max(axis=0)) if pos.any() else None


def merged_range(ranges):
    """The `command_range` of the concatenated chunks, from theirs (None: no row of positive weight)."""
    ranges = [r for r in ranges if r is not None]
    if not ranges:
        return None
    return np.min([r[0] for r in ranges], axis=0), np.max([r[1] for r in ranges], axis=0)


def chunk_moments(y, s) -> tuple:
    """One chunk's part of obs_scale="std" (first pass): the sum and the count of its rows of
    positive weight, their weighted sum, and the sum, smallest and largest of their weights."""
    pos = s > 0
    if not pos.any():
        return 0.0, 0, 0.0, 0.0, np.inf, -np.inf
    sp = s[pos]
    return y[pos].sum(axis=0), int(pos.sum()), sp @ y[pos], sp.sum(), sp.min(), sp.max()


def streamed_mean(parts) -> tuple[np.ndarray, bool, float]:
    """The mean of the chunks' `chunk_moments`, added in chunk order, as _standardisation takes
    it: weighted unless every positive weight is equal (then the plain mean of those rows).
    Returns (mean, equal, the divisor of the second pass's sum)."""
    equal = min(p[4] for p in parts) == max(p[5] for p in parts)
    if equal:
        count = sum(p[1] for p in parts)
        return sum(p[0] for p in parts) / count, True, count
    ssum = sum(p[3] for p in parts)
    return sum(p[2] for p in parts) / ssum, False, ssum


def chunk_square_deviations(y, s, mean, equal) -> np.ndarray:
    """One chunk's part of obs_scale="std" (second pass): its (weighted unless `equal`) sum of
    squared deviations from `mean` over the rows of positive weight."""
    pos = s > 0
    dev = (y[pos] - mean) ** 2
    return dev.sum(axis=0) if equal else s[pos] @ dev


class _Stream:
    """Transitions from a re-iterable source of chunks, validated and scaled as they are read.

    source : a callable returning an iterable of chunks, or an iterable that can be iterated
    again (a list, a dataset object); a chunk is (y, u, y_next, j), (..., terminal) or
    (..., terminal, sample_weight), arrays as ``fit`` takes them (terminal and sample_weight
    may be None). The first pass (``scan``) counts the rows, checks every chunk and, with
    obs_scale="std", computes the mean and s.d. (a second pass, for the s.d.).
    """

    def __init__(self, model, source):
        if not callable(source) and not hasattr(source, "__iter__"):
            raise TypeError(f"fit_chunks needs a list of chunks (y, u, y_next, j[, terminal[, "
                            f"sample_weight]]) or a function returning an iterator of them, got "
                            f"{type(source).__name__}")
        if not callable(source) and iter(source) is source:
            raise TypeError(
                "fit_chunks needs a source it can read several times (once per pass): pass a "
                "list of chunks, or a function that returns a fresh iterator, not a generator"
            )
        self.model, self.source = model, source

    def _raw(self):
        """(offset, validated chunk arrays) for every chunk of the source, in order; with mirror,
        then the mirror image of every chunk, in order (a second read of the source): the rows
        of ``fit``'s mirror_transitions."""
        a, signs = 0, None
        for image in (False, True) if self.model.mirror is not None else (False,):
            for i, chunk in enumerate(self.source() if callable(self.source) else self.source):
                arrays = read_chunk(self.model, chunk, f"chunk {i}", f"chunk {i} (rows from {a})",
                                    skip_empty=True)  # chunks may have any length, 0 included
                if arrays is None:
                    continue
                if self.model.mirror is not None and signs is None:  # checked on the first chunk
                    signs = check_mirror(self.model.mirror, arrays[0].shape[1], arrays[1].shape[1])
                if image:
                    arrays = mirror_image(*arrays, *signs)
                y, u, y_next, j, terminal, s = arrays
                dims = getattr(self, "n_obs", None), getattr(self, "n_act", None)
                if dims[0] is not None and (y.shape[1], u.shape[1]) != dims:  # a later pass
                    self._changed(f"chunks of {y.shape[1]} and {u.shape[1]} columns (chunk {i})",
                                  f"{dims[0]} and {dims[1]}")
                if a + y.shape[0] > getattr(self, "N", np.inf):
                    self._changed(f"more than {self.N}")
                yield a, (y, u, y_next, j, terminal, s)
                a += y.shape[0]
        if getattr(self, "N", a) != a:  # a later pass: the rows counted by scan
            self._changed(a)

    def _changed(self, got, first=None):
        got, first = (f"{got} rows", f"{self.N}") if first is None else (got, first)
        raise ValueError(
            f"the source gave {got} on this pass and {first} on the first: fit_chunks reads "
            "it once per pass, so it must give the same chunks every time (a list of chunks, or a "
            "function that re-reads the same files)"
        )

    def scan(self):
        """First pass: sizes, parameters, standardisation and the held-out share."""
        model = self.model
        n, dims, parts, ranges, n_held, n_pos = 0, None, [], [], 0, 0
        for a, (y, u, _, _, _, s) in self._raw():
            if dims is None:
                dims = (y.shape[1], u.shape[1])
            elif (y.shape[1], u.shape[1]) != dims:
                raise DimensionError(
                    f"chunk at rows from {a}: y and u must have {dims[0]} and {dims[1]} columns as "
                    f"in the first chunk, got {y.shape[1]} and {u.shape[1]}"
                )
            parts.append(chunk_moments(y, s))
            ranges.append(command_range(u, s))
            if model.select_iterate == "heldout":
                pos = s > 0
                n_held += int((holdout_rows(a, a + y.shape[0], model.holdout_fraction) & pos).sum())
                n_pos += int(pos.sum())
            n += y.shape[0]
        if dims is None:
            raise ValueError("the source gave no chunks: fit needs at least one transition")
        if sum(p[1] for p in parts) == 0:
            raise ValueError("sample_weight must have at least one positive entry over all chunks")
        self.N, (self.n_obs, self.n_act) = n, dims
        self.M = n_features(*dims)
        self.sigma2, self.u_min, self.u_max = model._validate_params(*dims)
        self.u_range = merged_range(ranges)
        self.obs_shift, self.obs_scale = np.zeros(dims[0]), np.ones(dims[0])
        if model.obs_scale == "std":  # as _standardisation: weighted unless the weights are equal
            mean, equal, divisor = streamed_mean(parts)
            dev = sum(chunk_square_deviations(y, s, mean, equal) for _, (y, *_, s) in self._raw())
            sd = np.sqrt(dev / divisor)
            self.obs_shift, self.obs_scale = mean, np.where(sd > 0, sd, 1.0)
        if model.select_iterate == "heldout" and (n_held == 0 or n_held == n_pos):
            raise ValueError(
                f"holdout_fraction={model.holdout_fraction} leaves no data to fit or none to "
                f"hold out with N={n} transitions: use select_iterate='train' or more data"
            )
        return self

    def chunks(self, rows):
        """(a, e, chunk Transitions) in the model's units, the source's chunks split to at most `rows`."""
        model = self.model
        for a, (y, u, y_next, j, terminal, s) in self._raw():
            heldout = None
            if model.select_iterate == "heldout":
                heldout = holdout_rows(a, a + y.shape[0], model.holdout_fraction) & (s > 0)
                s = np.where(heldout, 0.0, s)
            d = Transitions(y=(y - self.obs_shift) / self.obs_scale, u=u,
                      y_next=(y_next - self.obs_shift) / self.obs_scale, j=j,
                      live=(~terminal).astype(float), s=s, heldout=heldout, sigma2=self.sigma2,
                      u_min=self.u_min, u_max=self.u_max, obs_shift=self.obs_shift,
                      obs_scale=self.obs_scale)
            for b, e, c in d.chunks(rows):
                yield a + b, a + e, c


class _InMemoryLSTD:
    """The statistics of (13)-(14) in one pass over all N transitions, weights kept in memory.

    Holds the data weights W (K, N) (hat w or w, times s), the successor weights hat w
    (N, K), hat w at the data (N, K) and the policy-independent part of every A_k.
    ``statistics`` gives A_k, b_k for the current policy (Alg. 1 lines 4-6); ``improve``
    gives the TD error (6) of the new theta and the improved policy (18) at the successors.
    """

    def __init__(self, model, data: Transitions, centres: np.ndarray):
        self.model, self.data = model, data
        y, u, y_next, j, live, s = data.y, data.u, data.y_next, data.j, data.live, data.s
        inv_sigma2 = 1.0 / data.sigma2
        N, R = y.shape
        Q = u.shape[1]
        self.theta_shape = (centres.shape[0], data.M)
        # ---- weights: data W (K, N) for (13), successor hat w (N, K) for the policy
        self.W_pred = in_blocks(normalised_weights, y, centres, inv_sigma2)  # hat w at y (TD error)
        if model.normalise_weights:
            W = self.W_pred.T
        else:
            W = in_blocks(raw_activation, y, centres, inv_sigma2).T
        self.W = W = np.ascontiguousarray(W * s[None, :])
        self.total_weight = W.sum(axis=1)  # sum_n w_kn s_n, for the DataWeightWarning
        self.shared = successor_rows(y, y_next)  # the rows of W_next that are W_pred's next row
        self.W_next = successor_weights(normalised_weights, y, y_next, self.W_pred, centres, inv_sigma2,
                                        shared=self.shared)
        self._next_blend = None  # (theta, W_next @ theta) of the last improve, for a blended sweep
        # ---- Alg. 1 line 1: phi_n; statistics that do not depend on the policy
        self.Phi = Phi = quadratic_features(y, u)
        self.u_cols = u_cols = u_columns(R, Q)
        if model.accumulation == "matmul":
            self.acc = LSTDAccumulator(W, Phi, quadratic_features(y_next, np.zeros((N, Q))), u_cols, live, j)
            self.diag_phi = np.einsum("kii->ki", self.acc.A_phi)
        else:
            self.acc = None
            self.diag_phi = np.einsum("kn,ni,ni->ki", W, Phi, Phi)

    def start(self) -> None:
        """Alg. 1 line 2: the initial policy pi_0 at the successors."""
        self.u_next = self.model._initial_at(self.data.y_next)

    def statistics(self, theta_old):
        """Alg. 1 lines 4-6: A_k (K, M, M) and b_k (K, M) for the policy at the successors.

        theta_old : the policy's previous theta (K, M) or None; used by evaluation="blended".
        """
        model, d = self.model, self.data
        self.Phi_next = Phi_next = quadratic_features(d.y_next, self.u_next)  # line 4
        if model.evaluation == "blended":  # fitted-Q sweep on the blended successor value
            q_next = 0.0
            if theta_old is not None:
                q_next = np.einsum("nm,nm->n", Phi_next, self._blended_at_next(theta_old))
            A = self.acc.A_phi if self.acc is not None else np.einsum("kn,ni,nj->kij", self.W, self.Phi, self.Phi)
            b = self.W @ (self.Phi * (d.j + model.gamma * d.live * q_next)[:, None])
        elif self.acc is not None:  # line 6
            A, b = self.acc.statistics(Phi_next[:, self.u_cols], model.gamma)
        else:
            A, b = accumulate_einsum(self.W, self.Phi, Phi_next, d.live, d.j, model.gamma)
        return A, b

    def _blended_at_next(self, theta_old):
        """sum_k hat w_k(ybar_n) theta_old_k (N, M): from the last ``improve`` when it had this theta."""
        kept = self._next_blend
        if kept is not None and kept[0] is theta_old:
            return kept[1]
        return self.W_next @ theta_old

    def improve(self, theta, theta_pol, improve: bool) -> float:
        """The TD error (6) of theta under the evaluated policy; if improve, line 9: (18) of theta_pol.

        In episode data one product at the data, sum_k hat w_k(y_n) [theta_k | table_k], serves
        both: its first M columns are the TD error's Q at the data, and its rows i + 1 the blended
        model at the successors ybar_n that are the next datum (``blended_products``). Returns
        the RMS TD error.
        """
        model, d = self.model, self.data
        M = theta.shape[1]
        blended_next, theta_at = blended_products(self.W_pred, self.W_next, theta,
                                                  model._derivative_table(theta_pol), self.shared)
        self._td_args = (theta, blended_next[:, :M])
        # sum_k hat w_k(ybar) theta_k: the next blended sweep's successor value when the policy's
        # theta is this theta (no damping), kept instead of computed again
        self._next_blend = None
        if model.evaluation == "blended" and improve and theta_pol is theta:
            self._next_blend = (theta, leading_columns(blended_next, self.W_next, theta))
        td = _td_rms(theta, self.Phi, self.Phi_next, self.W_pred, blended_next[:, :M], d.j, d.live,
                     model.gamma, d.s, theta_at)
        if improve:
            self.u_next = model._greedy_from_blend(blended_next[:, M:], d.y_next)  # line 9, at ybar_n
        return td

    def close(self) -> None:
        """Nothing to release (the chunked pass removes its spill file here)."""

    def td_models(self) -> np.ndarray:
        """After a non-finite TD error: the models nearest (largest hat w) to the bad samples."""
        d = self.data
        theta, theta_next = self._td_args
        with np.errstate(over="ignore", invalid="ignore"):
            delta = td_errors(theta, self.Phi, self.Phi_next, self.W_pred, theta_next, d.j, d.live,
                               self.model.gamma)
            bad = td_bad_rows(d.s * delta * delta)
        return np.unique(np.argmax(self.W_pred[bad], axis=1))

    def bellman_residuals(self, thetas) -> list[float]:
        """The selection score of every theta on the held-out rows (or on all rows with weight):
        the chunked pass's ``ChunkKernel.bellman_squares``, with all the data as one chunk and
        this pass's hat w at y and at the successors (not computed again)."""
        model, d = self.model, self.data
        kernel = ChunkKernel(model, model.centres_, d.n_obs, d.n_act)
        tables = [model._derivative_table(t) for t in thetas]
        ssq, count = kernel.bellman_squares(d, thetas, tables, (self.W_pred, self.W_next))
        return [float(v) for v in np.sqrt(ssq / count)]


# ---------------------------------------------------------------------------------------
# small numpy helpers
# ---------------------------------------------------------------------------------------


_SAVED_HEADER = ("params", "n_obs", "n_act", "n_iter", "converged", "cycle", "initial_policy",
                 "history_cycle", "history_n_rank_deficient")


def _check_saved(header, arrays, damaged) -> None:
    """What ``load`` reads from a model file is there and of consistent shapes (ValueError)."""
    missing = [k for k in _SAVED_HEADER if k not in header]
    missing += [k for k in ("centres", "theta", "sigma2", "u_min", "u_max", "history_theta",
                            "history_relative_change", "history_td_rms") if k not in arrays]
    if missing:
        raise ValueError(f"{damaged}: it has no {missing[0]!r}; save the model again")
    R, Q, n = header["n_obs"], header["n_act"], header["n_iter"]
    if not all(isinstance(v, int) and v >= 1 for v in (R, Q, n)):
        raise ValueError(f"{damaged}: n_obs, n_act and n_iter must be integers >= 1, got {R!r}, {Q!r}, {n!r}")
    K = arrays["centres"].shape[0] if arrays["centres"].ndim == 2 else -1
    want = {"centres": (K, R), "theta": (K, n_features(R, Q)), "sigma2": (R,), "u_min": (Q,),
            "u_max": (Q,), "history_theta": (n, K, n_features(R, Q)),
            "history_relative_change": (n,), "history_td_rms": (n,), "obs_shift": (R,), "obs_scale": (R,)}
    for k, shape in want.items():
        if k in arrays and arrays[k].shape != shape:
            raise ValueError(f"{damaged}: {k!r} has shape {arrays[k].shape}, expected {shape} "
                             f"(n_obs={R}, n_act={Q}, n_iter={n})")
    if (header["params"] or {}).get("obs_scale") == "std" and not {"obs_shift", "obs_scale"} <= set(arrays):
        raise ValueError(f"{damaged}: a model fitted with obs_scale='std' needs 'obs_shift' and "
                         "'obs_scale'; save the model again")
    if len(header["history_cycle"]) != n or len(header["history_n_rank_deficient"]) != n:
        raise ValueError(f"{damaged}: its history does not have n_iter={n} entries")


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    return v


def _standardisation(y, s) -> tuple[np.ndarray, np.ndarray]:
    """Mean and s.d. of every column of y weighted by s (s.d. 0 -> 1): an integer weight counts
    as that many copies of its row. Equal positive weights (the usual case: all 1, or 0/1)
    take the plain mean and s.d. of the rows with positive weight."""
    pos = s > 0
    yy, w = y[pos], s[pos]
    if w.min() == w.max():
        shift, scale = yy.mean(axis=0), yy.std(axis=0)
    else:
        shift = (w @ yy) / w.sum()
        scale = np.sqrt((w @ (yy - shift) ** 2) / w.sum())
    return shift, np.where(scale > 0, scale, 1.0)


def _holdout_mask(N, fraction, block=40) -> np.ndarray:
    """Held-out rows: every round(1/fraction)-th block of `block` consecutive rows (the last of each period)."""
    return holdout_rows(0, N, fraction, block)


def holdout_rows(a, e, fraction, block=40) -> np.ndarray:
    """The held-out rows among the global rows a:e (see ``_holdout_mask``)."""
    period = max(2, int(round(1.0 / fraction)))
    return (np.arange(a, e) // block) % period == period - 1


def _norms(x) -> np.ndarray:
    """||x|| along the last axis; where the plain sum of squares overflows, computed scaled."""
    with np.errstate(over="ignore", invalid="ignore"):
        n = np.linalg.norm(x, axis=-1)
        redo = ~np.isfinite(n)
        if redo.any() and (redo := redo & np.all(np.isfinite(x), axis=-1)).any():
            xs = x[redo]
            top = np.max(np.abs(xs), axis=-1, keepdims=True)
            n[redo] = top[..., 0] * np.linalg.norm(xs / top, axis=-1)
    return n


def _relative_changes(theta, thetas, den=None) -> np.ndarray:
    """max_k ||theta_k - past_k|| / ||past_k|| against each past iterate: (K, M), (T, K, M) -> (T,).

    den : (T, K), ``_norms(thetas)`` if already known. 0/0 counts as 0 and x/0 as inf; a
    non-finite theta gives NaN (never "no change").
    """
    with np.errstate(over="ignore", invalid="ignore"):
        num = _norms(theta[None] - thetas)
        den = _norms(thetas) if den is None else den
        r = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.where(num > 0, np.inf, 0.0))
    r = np.where(np.isnan(num) | np.isnan(den), np.nan, r)
    return r.max(axis=1, initial=0.0)


_CYCLE_MODELS = 16  # models per block of the cycle bound


def _cycle(theta, here, past, past_norms, tol, it) -> dict | None:
    """A cycle: theta equals (relative change < tol) an earlier iterate past[i] (iteration i + 1).

    here : (K,), ``_norms(theta)``; past_norms : (T, K), ``_norms(past)``. By the triangle inequality the relative change of
    model k is at least | ||theta_k|| - ||past_k|| | / ||past_k||. An iterate whose bound is
    above tol by far more than the rounding of the norms cannot match; only the others are
    compared in full. The same matches as comparing against every past iterate, in O(T K)
    instead of O(T K M) for the iterates the bound rules out. The bound is taken
    _CYCLE_MODELS models at a time, each block only for the iterates no block before ruled
    out: in a long run most iterates are ruled out by the first block.
    """
    maybe = np.arange(past_norms.shape[0])
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(0, past_norms.shape[1], _CYCLE_MODELS):
            pn, h = past_norms[maybe, k : k + _CYCLE_MODELS], here[None, k : k + _CYCLE_MODELS]
            inv = np.where(pn > 0, 1.0 / np.where(pn > 0, pn, 1.0), 0.0)
            bound = np.where(pn > 0, np.abs(h - pn) * inv, np.where(h > 0, np.inf, 0.0))
            slack = 1e-12 * theta.shape[1] * (1.0 + h * inv)  # far above the norms' rounding
            maybe = maybe[~np.any(bound - slack > tol * (1.0 + 1e-6), axis=1)]
            if not maybe.size:
                return None
    match = maybe[_relative_changes(theta, past[maybe], past_norms[maybe]) < tol]
    if not match.size:
        return None
    first = int(match[0]) + 1
    return {"repeats_iteration": first, "period": it - first}


def _nonfinite_models(**arrays) -> tuple[str, np.ndarray] | None:
    """The first of the named (K, ...) arrays with a non-finite entry, and the models k where it is."""
    for name, arr in arrays.items():
        bad = ~np.all(np.isfinite(arr.reshape(arr.shape[0], -1)), axis=1)
        if bad.any():
            return ("A_k" if name == "A" else name), np.flatnonzero(bad)
    return None


def _relative_change(theta, theta_old) -> float:
    """max_k ||theta_k - theta_k_old|| / ||theta_k_old|| (inf at the first iteration)."""
    if theta_old is None:
        return float("inf")
    return float(_relative_changes(theta, theta_old[None])[0])


def _td_rms(theta, Phi, Phi_next, Wt, theta_next, j, live, gamma, s, theta_at=None) -> float:
    """RMS (sample-weighted) of the TD error (6), see ``lstd.td_errors``."""
    delta = td_errors(theta, Phi, Phi_next, Wt, theta_next, j, live, gamma, theta_at)
    return float(np.sqrt(np.sum(s * delta * delta) / np.sum(s)))
