"""Motor babbling (Sec. IV): uniform-random commands from the paper's start states."""

from __future__ import annotations

import numpy as np

from sims.transitions import Transitions


def babble(system, rng: np.random.Generator, n_episodes: int, n_steps: int, hold: int = 1) -> Transitions:
    """Record `n_episodes` babbling episodes of `n_steps` samples each.

    All episodes are simulated in parallel as one batch. Start states come from
    ``system.babble_start(rng, n_episodes)``; then every command is drawn at once,
    u ~ U[u_min, u_max] of shape (n_episodes, ceil(n_steps / hold), Q), and each is held
    for `hold` consecutive samples (hold=1 is the paper's "a new command every sample").

    Parameters
    ----------
    system : a `sims` system (Pendulum, Door, ...)
    rng : numpy.random.Generator, the only source of randomness
    n_episodes, n_steps : int >= 1
    hold : int >= 1, samples each command is held

    Returns
    -------
    Transitions with N = n_episodes * n_steps rows, episodes in order; `truncated` is True
    at each episode's last row, `terminated` is all False (these systems have no terminal
    states).
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    for name, value in (("n_episodes", n_episodes), ("n_steps", n_steps), ("hold", hold)):
        if int(value) != value or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value}")
    n_episodes, n_steps, hold = int(n_episodes), int(n_steps), int(hold)

    x = np.asarray(system.babble_start(rng, n_episodes), dtype=np.float64)
    n_blocks = -(-n_steps // hold)
    u_min, u_max = system.u_min, system.u_max
    commands = rng.uniform(u_min, u_max, size=(n_episodes, n_blocks, u_min.shape[0]))
    actions = np.repeat(commands, min(hold, n_steps), axis=1)[:, :n_steps]  # (E, T, Q); a hold past the end is the end

    states = np.empty((n_episodes, n_steps + 1, system.n_state))
    states[:, 0] = x
    for t in range(n_steps):
        x = system.step(x, actions[:, t])
        states[:, t + 1] = x

    # Observations and costs of the whole table in one vectorised call each.
    P, Q = system.n_state, u_min.shape[0]
    state = states[:, :-1].reshape(-1, P)
    next_state = states[:, 1:].reshape(-1, P)
    action = actions.reshape(-1, Q)
    step = np.tile(np.arange(n_steps, dtype=np.int64), n_episodes)
    return Transitions(
        episode=np.repeat(np.arange(n_episodes, dtype=np.int64), n_steps),
        step=step,
        time=step * system.dt,
        state=state,
        observation=system.observe(state),
        action=action,
        cost=system.cost(state, action),
        next_state=next_state,
        next_observation=system.observe(next_state),
        terminated=np.zeros(n_episodes * n_steps, dtype=bool),
        truncated=step == n_steps - 1,
    )
