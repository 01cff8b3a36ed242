"""Motor babbling: bookkeeping, action and start-state statistics, coverage, reproducibility, speed."""

from dataclasses import fields

import numpy as np
import pytest
from scipy import stats

import sims
from sims import Door, Pendulum


@pytest.fixture(scope="module")
def pendulum_data():
    return sims.babble(Pendulum(), np.random.default_rng(0), 20, 400)


def test_table_bookkeeping(pendulum_data):
    tr, p = pendulum_data, Pendulum()
    assert len(tr) == 8000
    np.testing.assert_array_equal(tr.episode, np.repeat(np.arange(20), 400))
    np.testing.assert_array_equal(tr.step, np.tile(np.arange(400), 20))
    np.testing.assert_allclose(tr.time, tr.step / 40.0)
    assert tr.truncated.sum() == 20 and np.all(tr.truncated[tr.step == 399])
    assert not tr.terminated.any()
    assert tr.episode.dtype == np.int64 and tr.truncated.dtype == bool
    # within an episode the next state is the following row's state, and each row is one step
    same = tr.episode[1:] == tr.episode[:-1]
    np.testing.assert_array_equal(tr.next_state[:-1][same], tr.state[1:][same])
    np.testing.assert_array_equal(tr.next_state, p.step(tr.state, tr.action))
    np.testing.assert_array_equal(tr.observation, p.observe(tr.state))
    np.testing.assert_array_equal(tr.next_observation, p.observe(tr.next_state))
    np.testing.assert_array_equal(tr.cost, p.cost(tr.state, tr.action))


def test_actions_are_uniform_in_the_bounds(pendulum_data):
    tau = pendulum_data.action[:, 0]
    assert tau.min() >= -5.0 and tau.max() <= 5.0
    assert stats.kstest(tau, stats.uniform(loc=-5.0, scale=10.0).cdf).pvalue > 1e-3
    door = sims.babble(Door("swing"), np.random.default_rng(1), 5, 600)
    for i in range(2):
        f = door.action[:, i]
        assert f.min() >= -25.0 and f.max() <= 25.0
        assert stats.kstest(f, stats.uniform(loc=-25.0, scale=50.0).cdf).pvalue > 1e-3
    assert abs(np.corrcoef(door.action.T)[0, 1]) < 0.1  # the two force components are independent


def test_start_states_are_the_papers():
    tr = sims.babble(Pendulum(), np.random.default_rng(2), 300, 2)
    q0, v0 = tr.state[tr.step == 0].T
    np.testing.assert_array_equal(v0, 0.0)  # from rest
    assert q0.min() >= -2 * np.pi and q0.max() <= 2 * np.pi
    assert stats.kstest(q0, stats.uniform(loc=-2 * np.pi, scale=4 * np.pi).cdf).pvalue > 1e-3
    for kind in sims.DOOR_KINDS:
        door = sims.babble(Door(kind), np.random.default_rng(3), 5, 3)
        np.testing.assert_array_equal(door.state[door.step == 0], 0.0)  # at rest, closed


def test_pendulum_babbling_covers_the_circle(pendulum_data):
    q = sims.wrap_angle(pendulum_data.state[:, 0])
    counts, _ = np.histogram(q, bins=8, range=(-np.pi, np.pi))
    assert counts.min() > 0.01 * q.size  # every 45-degree sector, upright included


def test_holding_commands_moves_the_door_further():
    # The paper's fresh command every 5 ms averages out: the door stays near closed (FINDINGS).
    # Holding each command for 10 samples lets it swing open in most data sets.
    door = Door("pull")
    opened = {1: 0, 10: 0}
    for seed in range(10):
        for hold in opened:
            q = sims.babble(door, np.random.default_rng(seed), 5, 600, hold=hold).state[:, 0]
            opened[hold] += bool(np.any(np.abs(q) >= np.pi / 2))
    assert opened[1] == 0 and opened[10] >= 5, opened


@pytest.mark.parametrize("hold", [1, 3, 7])
def test_hold_repeats_each_command(hold):
    tr = sims.babble(Door("push"), np.random.default_rng(5), 3, 20, hold=hold)
    a = tr.action.reshape(3, 20, 2)
    blocks = np.arange(20) // hold
    for e in range(3):
        for b in np.unique(blocks):
            block = a[e, blocks == b]
            np.testing.assert_array_equal(block, np.broadcast_to(block[0], block.shape))
        starts = np.flatnonzero(np.diff(blocks)) + 1
        assert np.all(np.any(a[e, starts] != a[e, starts - 1], axis=1))


@pytest.mark.parametrize("system", [Pendulum(), Door("push_obstacle")], ids=["pendulum", "door"])
def test_same_seed_gives_identical_bytes(system):
    a = sims.babble(system, np.random.default_rng(6), 4, 50, hold=2)
    b = sims.babble(system, np.random.default_rng(6), 4, 50, hold=2)
    c = sims.babble(system, np.random.default_rng(7), 4, 50, hold=2)
    for f in fields(a):
        assert getattr(a, f.name).tobytes() == getattr(b, f.name).tobytes(), f.name
    assert a.action.tobytes() != c.action.tobytes()


def test_episodes_are_independent_of_the_batch():
    # simulating in parallel must give the same physics as one episode at a time
    p = Pendulum()
    tr = sims.babble(p, np.random.default_rng(8), 3, 100)
    for e in range(3):
        rows = tr.episode == e
        x = tr.state[rows][:1]
        for t in range(100):
            x = p.step(x, tr.action[rows][t : t + 1])
        np.testing.assert_array_equal(x[0], tr.next_state[rows][-1])


def test_a_hold_past_the_episode_is_the_episode():
    """hold = 1e8 made an array of 1e8 samples per episode before cutting it (MemoryError);
    any hold >= n_steps gives the bytes of hold = n_steps."""
    import sims

    door = sims.make_system("door_push")
    ref = sims.babble(door, np.random.default_rng(0), 2, 50, hold=50)
    for hold in (51, 10**8):
        got = sims.babble(door, np.random.default_rng(0), 2, 50, hold=hold)
        assert got.action.tobytes() == ref.action.tobytes() and got.state.tobytes() == ref.state.tobytes()


def test_bad_arguments():
    with pytest.raises(ValueError, match="hold"):
        sims.babble(Pendulum(), np.random.default_rng(0), 2, 10, hold=0)
    with pytest.raises(TypeError, match="Generator"):
        sims.babble(Pendulum(), 0, 2, 10)
