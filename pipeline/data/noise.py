"""Sensor noise as in Sec. IV-A of the paper: zero-mean Gaussian noise on y and j.

"The state y_n and cost j_n measurements are corrupted with zero-mean additive Gaussian
noise with variance proportional to the scale of the data"; the commands u_n are exact,
since the controller sent them. The paper does not say what "proportional to the scale"
means; here it is

    level : noise variance / variance of the clean data, per dimension.

That is, observation dimension i gets noise of variance ``level * Var(y[:, i])`` and the
cost gets noise of variance ``level * Var(j)``, where Var is the population variance
(ddof = 0) over all rows of the clean ``observation`` column (resp. ``cost`` column).
``level = 0.1`` is a signal-to-noise variance ratio of 10. A dimension that is constant
in the clean data gets no noise.

Each reading is corrupted once. Within an episode, ``next_observation`` of step t is the
same sensor reading as ``observation`` of step t+1, so both get the same noise: the
per-episode sequence of readings y_0 .. y_T is corrupted and then sliced into
(observation, next_observation). Where a recorded ``next_observation`` does not equal the
next row's ``observation`` (the end of an episode, or a log with gaps), it is a reading
of its own and gets its own noise draw. ``state`` / ``next_state`` (diagnostics) stay clean.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from sims.transitions import Transitions


def check_level(level) -> float:
    """The noise level as a float >= 0 and finite; ValueError naming the fix otherwise."""
    try:
        level = float(level)
    except (TypeError, ValueError):
        raise ValueError(f"noise level must be a number >= 0, got {level!r}") from None
    if not np.isfinite(level) or level < 0:
        raise ValueError(f"noise level must be a finite number >= 0 (noise variance / data "
                         f"variance), got {level}")
    return level


def noise_std(transitions, level: float) -> tuple[np.ndarray, float]:
    """Standard deviations of the noise at `level`: ((R,) for the observation, scalar for j).

    transitions : sims.Transitions or a polars DataFrame with the dataset columns (as for
        `add_noise`)

    sigma_y,i = sqrt(level * Var(y[:, i])),   sigma_j = sqrt(level * Var(j)).
    """
    if isinstance(transitions, pl.DataFrame):
        from pipeline.data.dataset import frame_to_transitions

        return noise_std(frame_to_transitions(transitions), level)
    if not isinstance(transitions, Transitions):
        raise TypeError(f"noise_std needs a sims.Transitions or a polars DataFrame, got "
                        f"{type(transitions).__name__}")
    level = check_level(level)
    y = np.asarray(transitions.observation, dtype=np.float64)
    j = np.asarray(transitions.cost, dtype=np.float64)
    if len(transitions) == 0:
        return np.zeros(y.shape[1]), 0.0
    return np.sqrt(level * y.var(axis=0)), float(np.sqrt(level * j.var()))


def reading_positions(transitions: Transitions) -> tuple[np.ndarray, np.ndarray, int]:
    """Index of each row's y_n and y_n+1 in the sequence of distinct sensor readings.

    Row t's next_observation is the same reading as row t+1's observation when both rows
    are in one episode and the values are equal ("linked"); otherwise it is a reading of
    its own, placed right after y_t. Returns (pos_obs, pos_next, n_readings).
    """
    y = np.asarray(transitions.observation)
    y_next = np.asarray(transitions.next_observation)
    episode = np.asarray(transitions.episode)
    n = y.shape[0]
    linked = np.zeros(n, dtype=bool)
    if n > 1:
        linked[:-1] = (episode[1:] == episode[:-1]) & np.all(y_next[:-1] == y[1:], axis=1)
    extra = (~linked).astype(np.int64)
    pos_obs = np.arange(n) + np.concatenate([[0], np.cumsum(extra)[:-1]]) if n else np.zeros(0, np.int64)
    pos_next = pos_obs + 1
    return pos_obs, pos_next, int(n + extra.sum())


NOISE_ON = ("y", "j")  # what may be corrupted: the observations y, the cost j


def check_on(on) -> tuple[str, ...]:
    """`on` as a sorted tuple of NOISE_ON names (at least one)."""
    names = [on] if isinstance(on, str) else list(on)
    bad = [n for n in names if n not in NOISE_ON]
    if bad or not names:
        raise ValueError(f"noise on must be a non-empty list of {NOISE_ON}, got {on!r} (e.g. noise.on=[y])")
    return tuple(sorted(set(names)))


def add_noise(transitions, level: float, rng: np.random.Generator, on=NOISE_ON):
    """Corrupt observations and cost with zero-mean Gaussian noise; commands stay exact.

    transitions : sims.Transitions or a polars DataFrame with the dataset columns
    level : float >= 0, noise variance as a fraction of each dimension's clean variance
    rng : numpy.random.Generator, the only source of randomness
    on : which of "y" (observations) and "j" (cost) get noise (default both). The draws are
        the same whatever `on` says (y's first, then j's): noise on y alone is exactly the
        y part of the noise on both, so the readings are paired by seed.

    Returns the same type as given. ``level = 0`` returns the data unchanged (and draws
    nothing). Each distinct reading is corrupted once, so within an episode the noisy
    ``next_observation[t]`` equals the noisy ``observation[t + 1]``.
    """
    if isinstance(transitions, pl.DataFrame):
        from pipeline.data.dataset import frame_to_transitions, transitions_to_frame

        return transitions_to_frame(add_noise(frame_to_transitions(transitions), level, rng, on))
    if not isinstance(transitions, Transitions):
        raise TypeError(f"add_noise needs a sims.Transitions or a polars DataFrame, got "
                        f"{type(transitions).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator (np.random.default_rng(seed)), got "
                        f"{type(rng).__name__}")
    level = check_level(level)
    on = check_on(on)
    if level == 0.0:
        return transitions
    sigma_y, sigma_j = noise_std(transitions, level)
    y = np.asarray(transitions.observation, dtype=np.float64)
    pos_obs, pos_next, n_readings = reading_positions(transitions)
    # y~_m = y_m + e_m,  e_m ~ N(0, diag(sigma_y^2)), one draw per distinct reading m
    e = rng.standard_normal((n_readings, y.shape[1])) * sigma_y
    # j~_n = j_n + e_n,  e_n ~ N(0, sigma_j^2), one draw per transition
    e_j = rng.standard_normal(len(transitions)) * sigma_j
    noisy = {}
    if "y" in on:
        noisy["observation"] = y + e[pos_obs]
        noisy["next_observation"] = np.asarray(transitions.next_observation, dtype=np.float64) + e[pos_next]
    if "j" in on:
        noisy["cost"] = np.asarray(transitions.cost, dtype=np.float64) + e_j
    return transitions.replace(**noisy)
