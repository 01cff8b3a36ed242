"""Gymnasium adapter on Pendulum-v1: babbling shapes, cost = -reward, flags, policy runs."""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import pytest

from pipeline.data.dataset import read_dataset, write_dataset
from pipeline.data.gym_adapter import babble_env, env_metadata, run_policy


@pytest.fixture
def env():
    e = gym.make("Pendulum-v1")
    yield e
    e.close()


def test_babble_shapes_bounds_and_flags(env):
    data = babble_env(env, np.random.default_rng(0), n_episodes=2)
    n = len(data)
    assert n == 400  # Pendulum-v1 is cut by its 200-step time limit
    assert data.observation.shape == data.next_observation.shape == (n, 3)
    assert data.action.shape == (n, 1) and data.state.shape == (n, 0)
    assert data.observation.dtype == data.action.dtype == np.float64
    assert np.all(np.abs(data.action) <= 2.0)
    assert data.action.min() < -1.5 and data.action.max() > 1.5  # uniform over [-2, 2]
    np.testing.assert_array_equal(np.flatnonzero(data.truncated), [199, 399])
    assert not data.terminated.any()
    np.testing.assert_allclose(data.time[:3], [0.0, 0.05, 0.1])
    same = data.episode[1:] == data.episode[:-1]
    np.testing.assert_array_equal(data.next_observation[:-1][same], data.observation[1:][same])


def test_cost_is_minus_reward(env):
    data = babble_env(env, np.random.default_rng(1), n_episodes=1, n_steps=50)
    # replay the same commands from the same reset seed in a fresh environment
    seed = int(np.random.default_rng(1).integers(2**31))
    replay = gym.make("Pendulum-v1")
    obs, _ = replay.reset(seed=seed)
    np.testing.assert_array_equal(obs, data.observation[0])
    rewards = [replay.step(u.astype(np.float32))[1] for u in data.action]
    np.testing.assert_array_equal(data.cost, -np.asarray(rewards, dtype=np.float64))
    assert np.all(data.cost >= 0)  # Pendulum-v1 rewards are <= 0


def test_hold_and_step_limit(env):
    data = babble_env(env, np.random.default_rng(2), n_episodes=3, n_steps=30, hold=5)
    assert len(data) == 90 and data.truncated.sum() == 3
    for e in range(3):
        u = data.action[data.episode == e, 0].reshape(6, 5)
        assert np.all(u == u[:, :1])  # one command per block of 5 steps
        assert np.unique(u[:, 0]).size == 6


def test_reproducible_from_the_rng(env):
    a = babble_env(env, np.random.default_rng(3), n_episodes=1, n_steps=40)
    b = babble_env(env, np.random.default_rng(3), n_episodes=1, n_steps=40)
    for name in ("observation", "action", "cost", "next_observation"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_babble_writes_a_dataset(tmp_path, env):
    data = babble_env(env, np.random.default_rng(4), n_episodes=1, n_steps=20)
    path = write_dataset(tmp_path / "gym.parquet", data, env_metadata(env, seed=4))
    ds = read_dataset(path)
    assert ds.metadata["system"]["name"] == "gymnasium:Pendulum-v1"
    assert ds.metadata["sample_period"] == 0.05
    np.testing.assert_array_equal(ds.action_bounds[1], [2.0])
    y, u, y_next, j, terminal = ds.arrays()
    np.testing.assert_array_equal(j, data.cost)


def test_run_policy_returns_per_episode_costs(env):
    seen = []

    def zero(y):
        seen.append(y.shape)
        return np.zeros((1, 1))

    out = run_policy(env, zero, n_episodes=3, seed=10)
    assert set(seen) == {(1, 3)}
    assert out["returns"].shape == out["costs"].shape == (3,)
    np.testing.assert_array_equal(out["costs"], -out["returns"])
    np.testing.assert_array_equal(out["lengths"], [200, 200, 200])
    again = run_policy("Pendulum-v1", zero, n_episodes=3, seed=10)
    np.testing.assert_array_equal(out["returns"], again["returns"])


def test_run_policy_distinguishes_policies(env):
    # an energy-pumping / PD policy on (cos q, sin q, qdot) beats doing nothing
    def swing(y):
        c, s, qd = y[0]
        q = np.arctan2(s, c)
        energy = 0.5 * qd**2 + 10.0 * (c - 1.0)  # 0 at the top (g = 10, m = l = 1)
        u = -10.0 * q - 2.0 * qd if c > 0.9 else -0.5 * energy * np.sign(qd + 1e-9)
        return np.array([[np.clip(u, -2, 2)]])

    zero = run_policy(env, lambda y: np.zeros((1, 1)), n_episodes=4, seed=0)
    good = run_policy(env, swing, n_episodes=4, seed=0)
    assert good["costs"].mean() < zero["costs"].mean()


def test_run_policy_rejects_bad_commands(env):
    with pytest.raises(ValueError, match="policy must return 1 finite"):
        run_policy(env, lambda y: np.array([[np.nan]]), n_episodes=1, seed=0)


def test_discrete_action_space_is_rejected():
    with pytest.raises(TypeError, match="Box action space"):
        babble_env(gym.make("CartPole-v1"), np.random.default_rng(0), n_episodes=1)


def test_missing_gymnasium_gives_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium", None)
    with pytest.raises(ImportError, match=r"pip install 'lwlspi\[gym\]'"):
        babble_env("Pendulum-v1", np.random.default_rng(0), n_episodes=1)


class _Idle(gym.Env):
    """An environment that stays at 0: no time limit, never terminates, reward 0."""

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(self.observation_space.shape), {}

    def step(self, action):
        return np.zeros(self.observation_space.shape), 0.0, False, False, {}


class _Endless(_Idle):
    """Unbounded commands unless given a range."""
    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)

    def __init__(self, high=np.inf):
        self.action_space = gym.spaces.Box(-high, high, (1,), np.float64)


def test_an_env_without_a_time_limit_needs_a_step_cap():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="has no time limit .*fix: pass n_steps"):
        babble_env(_Endless(1.0), rng, 1)
    with pytest.raises(ValueError, match="has no time limit .*fix: pass max_steps"):
        run_policy(_Endless(1.0), lambda y: np.zeros((1, 1)), 1, 0)
    assert len(babble_env(_Endless(1.0), rng, 2, n_steps=5)) == 10  # capped, it runs
    assert run_policy(_Endless(1.0), lambda y: np.zeros((1, 1)), 2, 0, max_steps=4)["lengths"].tolist() == [4, 4]


@pytest.mark.parametrize("bad", [{"n_episodes": 0}, {"n_episodes": True}, {"max_steps": 0}, {"max_steps": -3}])
def test_run_policy_refuses_counts_that_are_not_positive_integers(bad):
    kw = {"n_episodes": 1, "max_steps": 5, **bad}
    with pytest.raises(ValueError, match="must be a positive integer"):
        run_policy(_Endless(1.0), lambda y: np.zeros((1, 1)), kw["n_episodes"], 0, max_steps=kw["max_steps"])


def test_unbounded_commands_get_advice_that_works():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="TransformAction") as info:
        babble_env(_Endless(), rng, 1, n_steps=3)
    assert "ClipAction" not in str(info.value)
    fixed = gym.wrappers.TransformAction(_Endless(), lambda u: u, gym.spaces.Box(-2.0, 2.0, (1,), np.float64))
    assert np.abs(babble_env(fixed, rng, 1, n_steps=50).action).max() <= 2.0


class _Counter(_Idle):
    """An integer Box action space: two commands in -1..2 and a constant 0 (low == high)."""
    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
    action_space = gym.spaces.Box(np.array([-1, -1, 0]), np.array([2, 2, 0]), (3,), np.int64)


def test_an_integer_action_space_draws_each_integer_of_low_to_high_equally_often():
    """A float draw cast to int64 truncated towards 0: 2 never came, 0 twice as often as 1."""
    data = babble_env(_Counter(), np.random.default_rng(0), 4, n_steps=1000)
    u = data.action
    assert np.array_equal(u, np.round(u)) and np.all(u[:, 2] == 0)
    for d in (0, 1):
        values, counts = np.unique(u[:, d], return_counts=True)
        assert values.tolist() == [-1.0, 0.0, 1.0, 2.0]
        np.testing.assert_allclose(counts / len(u), 0.25, atol=0.03)  # 4000 draws: sd 0.007
    # the integers are the generator's own draws, one (low, high) call per command
    rng = np.random.default_rng(0)
    rng.integers(2**31)  # the first reset's seed
    np.testing.assert_array_equal(u[0], rng.integers([-1, -1, 0], [2, 2, 0], endpoint=True))


def test_run_policy_sends_an_integer_action_space_the_nearest_integer():
    """A policy's 1.7 on an integer Box is 2 (the dtype cast truncated it to 1), -0.6 is -1."""
    sent = []

    class Recording(_Counter):
        def step(self, action):
            sent.append(np.array(action))
            return np.zeros(1), 0.0, False, False, {}

    run_policy(Recording(), lambda y: np.array([[1.7, -0.6, 0.4]]), n_episodes=1, seed=0, max_steps=2)
    assert [a.tolist() for a in sent] == [[2, -1, 0], [2, -1, 0]]


def test_a_float_action_space_still_draws_uniform_floats(env):
    """The draw of a float Box is unchanged: the first command is rng.uniform(low, high)."""
    data = babble_env(env, np.random.default_rng(5), n_episodes=1, n_steps=3)
    rng = np.random.default_rng(5)
    rng.integers(2**31)
    np.testing.assert_array_equal(data.action[0], rng.uniform([-2.0], [2.0]).astype(np.float32))
