"""Gymnasium adapter: babble from any environment with a Box action space, run a policy.

Gymnasium is an optional extra (``pip install 'lwlspi[gym]'``); it is imported only when
a function here is called.

    import gymnasium as gym, numpy as np
    from pipeline.data.gym_adapter import babble_env, env_metadata, run_policy
    from pipeline.data.dataset import write_dataset
    env = gym.make("Pendulum-v1")
    data = babble_env(env, np.random.default_rng(0), n_episodes=40, hold=1)
    write_dataset("datasets/gym_pendulum.parquet", data, env_metadata(env, seed=0))

Conventions: cost = -reward; Gymnasium's ``terminated`` and ``truncated`` are kept as they
are (a time-limit cut is truncated, not terminal); the observation is flattened with
``gymnasium.spaces.flatten`` to float64. No hidden state is exposed, so ``state`` has
width 0.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sims.transitions import Transitions


def _gymnasium():
    try:
        import gymnasium
    except ImportError as exc:
        raise ImportError("the Gymnasium adapter needs gymnasium, an optional extra; fix: "
                          "pip install 'lwlspi[gym]' (or pip install 'gymnasium>=1.0')") from exc
    return gymnasium


def _make(env):
    gym = _gymnasium()
    return gym.make(env) if isinstance(env, str) else env


def _box_bounds(env) -> tuple[np.ndarray, np.ndarray]:
    gym = _gymnasium()
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise TypeError(f"the Gymnasium adapter needs a Box action space (continuous commands), "
                        f"got {type(space).__name__}: {space}")
    low = np.asarray(space.low, dtype=np.float64).reshape(-1)
    high = np.asarray(space.high, dtype=np.float64).reshape(-1)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ValueError(f"the Gymnasium adapter needs finite action bounds (babbling draws the commands "
                         f"from them, a policy is clipped to them), got low={low}, high={high}; fix: give "
                         "the range the commands may take, e.g. gymnasium.wrappers.TransformAction(env, "
                         "lambda u: u, gymnasium.spaces.Box(LOW, HIGH, shape, numpy.float64))")
    return low, high


def _flatten(env, obs) -> np.ndarray:
    gym = _gymnasium()
    return np.asarray(gym.spaces.flatten(env.observation_space, obs), dtype=np.float64).reshape(-1)


def sample_period(env) -> float:
    """Seconds per environment step: ``env.unwrapped.dt`` if defined, else 1 / render_fps, else 1."""
    dt = getattr(env.unwrapped, "dt", None)
    if dt is not None:
        return float(dt)
    fps = (getattr(env, "metadata", None) or {}).get("render_fps")
    return 1.0 / float(fps) if fps else 1.0


def env_metadata(env, seed: int | None = None, hold: int = 1, **extra: Any) -> dict[str, Any]:
    """Dataset metadata (`pipeline.data.dataset.write_dataset`) for babbling data from `env`;
    hold : the babbling's hold (`babble_env`), so that control_period = hold x sample_period."""
    _counts(hold=hold)
    env = _make(env)
    low, high = _box_bounds(env)
    spec = getattr(env, "spec", None)
    name = spec.id if spec is not None else type(env.unwrapped).__name__
    kwargs = dict(spec.kwargs) if spec is not None else {}
    dt = sample_period(env)
    return {
        "system": {"name": f"gymnasium:{name}", "params": {k: v for k, v in kwargs.items()
                                                          if isinstance(v, (bool, int, float, str))}},
        "sample_period": dt,
        "control_period": hold * dt,
        "action_bounds": {"low": low.tolist(), "high": high.tolist()},
        "units": {"cost": {"name": "-reward", "unit": ""}},
        "seed": seed,
        "source": {"gymnasium": _gymnasium().__version__},
        **extra,
    }


def _counts(**values) -> None:
    """Each value a positive integer (not a bool), or None where its name ends in '_'."""
    for name, value in values.items():
        optional = name.endswith("_")
        if value is None and optional:
            continue
        if value is None or isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name.rstrip('_')} must be a positive integer{' or None' if optional else ''}, "
                             f"got {value!r}")


def _has_time_limit(env) -> bool:
    """Whether the environment ends its episodes itself after a number of steps (a TimeLimit)."""
    spec = getattr(env, "spec", None)
    if spec is not None and spec.max_episode_steps:
        return True
    e = env
    while e is not None:
        if type(e).__name__ == "TimeLimit":
            return True
        e = getattr(e, "env", None)
    return False


def _episode_cap(env, n, name: str):
    """`n`, or None when the environment has a time limit; otherwise an episode might never end."""
    if n is None and not _has_time_limit(env):
        raise ValueError(f"{name}=None runs each episode until the environment ends it, but "
                         f"{env} has no time limit (no TimeLimit wrapper, no spec.max_episode_steps), "
                         f"so an episode might never end; fix: pass {name}")
    return n


def babble_env(env, rng: np.random.Generator, n_episodes: int, n_steps: int | None = None,
               hold: int = 1) -> Transitions:
    """Motor babbling in a Gymnasium environment: uniform random commands, held `hold` steps.

    env : a gymnasium.Env with a bounded Box action space, or its id ("Pendulum-v1")
    rng : numpy.random.Generator; it draws the commands and the seed of each reset
    n_episodes : number of episodes
    n_steps : at most this many steps per episode (an episode cut here is truncated);
        None runs each episode until the environment terminates or truncates it
    hold : each command u ~ U[low, high] is held for this many steps (an integer Box action
        space: u uniform over the integers low, low + 1, ..., high, both bounds included)

    Returns sims.Transitions with cost = -reward and the flags as Gymnasium reports them.
    """
    env = _make(env)
    low, high = _box_bounds(env)
    _counts(n_episodes=n_episodes, n_steps_=n_steps, hold=hold)
    n_steps = _episode_cap(env, n_steps, "n_steps")
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    dt = sample_period(env)
    shape = env.action_space.shape
    # an integer Box draws integers, each of low..high equally likely (a float draw cast to the
    # dtype would truncate towards 0: never high, and 0 twice as often)
    integer = _integer_actions(env)
    if integer:
        low, high = (np.asarray(b).reshape(-1).astype(np.int64) for b in (env.action_space.low,
                                                                          env.action_space.high))
    cols: dict[str, list] = {k: [] for k in ("episode", "step", "observation", "action", "cost",
                                             "next_observation", "terminated", "truncated")}
    for e in range(int(n_episodes)):
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        y = _flatten(env, obs)
        t = 0
        while True:
            if t % hold == 0:
                u = rng.integers(low, high, endpoint=True) if integer else rng.uniform(low, high)
            sent = u.reshape(shape).astype(env.action_space.dtype)  # what the env applies
            obs, reward, terminated, truncated, _ = env.step(sent)
            y_next = _flatten(env, obs)
            cut = n_steps is not None and t + 1 >= n_steps
            for key, value in (("episode", e), ("step", t), ("observation", y), ("action", sent.astype(np.float64).reshape(-1)),
                               ("cost", -float(reward)), ("next_observation", y_next),
                               ("terminated", bool(terminated)),
                               ("truncated", bool(truncated or (cut and not terminated)))):
                cols[key].append(value)
            y, t = y_next, t + 1
            if terminated or truncated or cut:
                break
    n = len(cols["episode"])
    step = np.asarray(cols["step"], dtype=np.int64)
    return Transitions(
        episode=np.asarray(cols["episode"], dtype=np.int64), step=step, time=step * dt,
        state=np.empty((n, 0)), observation=np.asarray(cols["observation"], dtype=np.float64),
        action=np.asarray(cols["action"], dtype=np.float64).reshape(n, -1),
        cost=np.asarray(cols["cost"], dtype=np.float64), next_state=np.empty((n, 0)),
        next_observation=np.asarray(cols["next_observation"], dtype=np.float64),
        terminated=np.asarray(cols["terminated"], dtype=bool),
        truncated=np.asarray(cols["truncated"], dtype=bool),
    )


def _integer_actions(env) -> bool:
    """Whether the env's Box takes integers (its commands are drawn, and sent, as integers)."""
    return bool(np.issubdtype(env.action_space.dtype, np.integer))


def run_policy(env, policy: Callable[[np.ndarray], np.ndarray], n_episodes: int, seed: int,
               max_steps: int | None = None) -> dict[str, np.ndarray]:
    """Run `policy` for `n_episodes` episodes; episode i is reset with seed ``seed + i``.

    policy : any callable y -> u; it gets one flattened observation batched as (1, R)
        and returns (1, Q) (or anything of Q entries); the command is clipped to the bounds
        (and, for an integer Box, rounded to the nearest integer)
    max_steps : stop an episode after this many steps (None: until the env ends it)

    Returns {"returns": sum of rewards, "costs": sum of costs (= -returns),
    "lengths": steps, "terminated": bool}, each an ndarray of shape (n_episodes,).
    """
    env = _make(env)
    low, high = _box_bounds(env)
    _counts(n_episodes=n_episodes, max_steps_=max_steps)
    max_steps = _episode_cap(env, max_steps, "max_steps")
    shape, integer = env.action_space.shape, _integer_actions(env)
    returns, lengths, ended = [], [], []
    for i in range(int(n_episodes)):
        obs, _ = env.reset(seed=int(seed) + i)
        total, t, terminated = 0.0, 0, False
        while True:
            u = np.asarray(policy(_flatten(env, obs)[None, :]), dtype=np.float64).reshape(-1)
            if u.size != low.size or not np.all(np.isfinite(u)):
                raise ValueError(f"policy must return {low.size} finite command entries for an "
                                 f"observation of shape (1, R), got {u!r} at step {t} of episode {i}")
            u = np.clip(u, low, high)
            if integer:  # the nearest integer, not truncated towards 0
                u = np.rint(u)
            obs, reward, terminated, truncated, _ = env.step(u.reshape(shape).astype(env.action_space.dtype))
            total += float(reward)
            t += 1
            if terminated or truncated or (max_steps is not None and t >= max_steps):
                break
        returns.append(total)
        lengths.append(t)
        ended.append(bool(terminated))
    returns = np.asarray(returns)
    return {"returns": returns, "costs": -returns, "lengths": np.asarray(lengths, dtype=np.int64),
            "terminated": np.asarray(ended, dtype=bool)}
