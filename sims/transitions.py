"""Containers for recorded interaction: babbling transitions and policy rollouts.

Both are plain dataclasses of numpy arrays, so that `sims` stays numpy-only; the
Parquet and MCAP formats that store them live in `pipeline`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class Transitions:
    """Flat transition table, one row per sample, episodes in order.

    episode, step : ndarray of shape (N,), int64
    time : ndarray of shape (N,), seconds at the start of the sample
    state, next_state : ndarray of shape (N, P), the hidden true state (diagnostics only)
    observation, next_observation : ndarray of shape (N, R)
    action : ndarray of shape (N, Q)
    cost : ndarray of shape (N,), the instantaneous cost j of the transition
    terminated : ndarray of shape (N,), bool; the transition ends in a terminal state
    truncated : ndarray of shape (N,), bool; the episode was cut by a time limit after it
    """

    episode: np.ndarray
    step: np.ndarray
    time: np.ndarray
    state: np.ndarray
    observation: np.ndarray
    action: np.ndarray
    cost: np.ndarray
    next_state: np.ndarray
    next_observation: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray

    def __len__(self) -> int:
        return int(self.episode.shape[0])

    def replace(self, **changes: np.ndarray) -> Transitions:
        """A copy with some columns replaced (e.g. noisy observations)."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        values.update(changes)
        return Transitions(**values)


@dataclass(frozen=True)
class Rollout:
    """Trajectories of a policy from n start states over T samples.

    state : ndarray of shape (n, T+1, P)
    observation : ndarray of shape (n, T+1, R)
    action : ndarray of shape (n, T, Q)
    cost : ndarray of shape (n, T)
    dt : float, the sample period in seconds
    """

    state: np.ndarray
    observation: np.ndarray
    action: np.ndarray
    cost: np.ndarray
    dt: float
