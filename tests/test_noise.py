"""Noise injection: Gaussian noise on y and j, commands exact, each reading corrupted once."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.data.dataset import transitions_to_frame
from pipeline.data.noise import add_noise, noise_std
from sims.transitions import Transitions


def _random_walk(seed=0, n_episodes=4, n_steps=500, n_obs=3) -> Transitions:
    """Episodes whose next_observation[t] is observation[t+1], with different scales per dim."""
    rng = np.random.default_rng(seed)
    scale = np.array([1.0, 10.0, 0.1])[:n_obs]
    parts = []
    for e in range(n_episodes):
        readings = np.cumsum(rng.normal(size=(n_steps + 1, n_obs)), axis=0) * scale
        states = np.concatenate([readings, readings[:, :1] ** 2], axis=1)
        parts.append(dict(
            episode=np.full(n_steps, e), step=np.arange(n_steps), time=np.arange(n_steps) * 0.1,
            state=states[:-1], observation=readings[:-1], action=rng.uniform(-1, 1, (n_steps, 1)),
            cost=rng.normal(3.0, 2.0, n_steps), next_state=states[1:], next_observation=readings[1:],
            terminated=np.zeros(n_steps, bool), truncated=np.arange(n_steps) == n_steps - 1,
        ))
    return Transitions(**{k: np.concatenate([p[k] for p in parts]) for k in parts[0]})


def test_next_observation_is_the_next_noisy_observation():
    clean = _random_walk()
    noisy = add_noise(clean, 0.3, np.random.default_rng(1))
    same_episode = clean.episode[1:] == clean.episode[:-1]
    np.testing.assert_array_equal(noisy.next_observation[:-1][same_episode],
                                  noisy.observation[1:][same_episode])
    assert not np.allclose(noisy.observation, clean.observation)


def test_commands_and_diagnostics_stay_exact():
    clean = _random_walk()
    noisy = add_noise(clean, 0.5, np.random.default_rng(2))
    for name in ("action", "state", "next_state", "episode", "step", "time", "terminated", "truncated"):
        np.testing.assert_array_equal(getattr(noisy, name), getattr(clean, name))
    assert not np.array_equal(noisy.cost, clean.cost)


@pytest.mark.parametrize("level", [0.01, 0.2, 1.0])
def test_noise_variance_ratio_is_level(level):
    clean = _random_walk(n_episodes=8, n_steps=1000)
    noisy = add_noise(clean, level, np.random.default_rng(3))
    e_y = noisy.observation - clean.observation
    e_j = noisy.cost - clean.cost
    ratio_y = e_y.var(axis=0) / clean.observation.var(axis=0)
    ratio_j = e_j.var() / clean.cost.var()
    # 8000 draws: the sample variance of a Gaussian has relative s.d. sqrt(2/8000) = 1.6 %
    np.testing.assert_allclose(ratio_y, level, rtol=0.08)
    np.testing.assert_allclose(ratio_j, level, rtol=0.08)
    np.testing.assert_allclose(e_y.mean(axis=0) / np.sqrt(level * clean.observation.var(axis=0)),
                               0.0, atol=0.05)  # zero mean
    sigma_y, sigma_j = noise_std(clean, level)
    np.testing.assert_allclose(sigma_y ** 2, level * clean.observation.var(axis=0))
    assert sigma_j ** 2 == pytest.approx(level * clean.cost.var())


def test_each_reading_is_corrupted_once_with_independent_draws():
    clean = _random_walk(n_episodes=1, n_steps=4000, n_obs=1)
    e = add_noise(clean, 1.0, np.random.default_rng(4)).observation[:, 0] - clean.observation[:, 0]
    assert abs(np.corrcoef(e[:-1], e[1:])[0, 1]) < 0.05  # consecutive readings are independent


def test_level_zero_returns_identical_data():
    clean = _random_walk()
    rng = np.random.default_rng(5)
    state = rng.bit_generator.state
    noisy = add_noise(clean, 0.0, rng)
    for name in Transitions.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(noisy, name), getattr(clean, name))
    assert rng.bit_generator.state == state


def test_reproducible_from_the_rng():
    clean = _random_walk()
    a = add_noise(clean, 0.1, np.random.default_rng(6))
    b = add_noise(clean, 0.1, np.random.default_rng(6))
    c = add_noise(clean, 0.1, np.random.default_rng(7))
    assert a.observation.tobytes() == b.observation.tobytes() and a.cost.tobytes() == b.cost.tobytes()
    assert not np.array_equal(a.observation, c.observation)


def test_unlinked_next_observation_gets_its_own_draw():
    clean = _random_walk(n_episodes=2, n_steps=50)
    y_next = clean.next_observation.copy()
    y_next[10] += 1.0  # a gap in a log: this reading is not the next row's observation
    noisy = add_noise(clean.replace(next_observation=y_next), 0.2, np.random.default_rng(8))
    assert not np.array_equal(noisy.next_observation[10], noisy.observation[11])
    np.testing.assert_array_equal(noisy.next_observation[11], noisy.observation[12])
    # across the episode boundary the last next_observation is a reading of its own
    assert not np.array_equal(noisy.next_observation[49], noisy.observation[50])


def test_works_on_a_polars_frame():
    clean = _random_walk(n_episodes=1, n_steps=20)
    frame = add_noise(transitions_to_frame(clean), 0.1, np.random.default_rng(9))
    direct = add_noise(clean, 0.1, np.random.default_rng(9))
    np.testing.assert_array_equal(frame["observation"].to_numpy(), direct.observation)


def test_noise_std_takes_the_frame_that_add_noise_takes():
    """noise_std(frame) was an AttributeError ('DataFrame' object has no attribute 'observation')."""
    clean = _random_walk(n_episodes=2, n_steps=20)
    sigma_y, sigma_j = noise_std(transitions_to_frame(clean), 0.1)
    expected_y, expected_j = noise_std(clean, 0.1)
    np.testing.assert_array_equal(sigma_y, expected_y)
    assert sigma_j == expected_j
    with pytest.raises(TypeError, match="noise_std needs a sims.Transitions or a polars DataFrame"):
        noise_std({"observation": clean.observation}, 0.1)


@pytest.mark.parametrize("level", [-0.1, float("nan"), "high"])
def test_bad_level_is_rejected(level):
    with pytest.raises(ValueError, match="noise level must be"):
        add_noise(_random_walk(n_episodes=1, n_steps=5), level, np.random.default_rng(0))


def test_rng_must_be_a_generator():
    with pytest.raises(TypeError, match="numpy.random.Generator"):
        add_noise(_random_walk(n_episodes=1, n_steps=5), 0.1, 0)
