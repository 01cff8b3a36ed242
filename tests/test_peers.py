"""baselines.peers without d3rlpy: the transition table -> d3rlpy episodes is exact.

d3rlpy's transition picker (2.8.1, BasicTransitionPicker) reads an episode's transition i
as (obs[i], act[i], rew[i], obs[i+1]), and for the last row of a terminated episode the
next observation is zero with terminal 1; a timeout episode has size - 1 transitions.
`d3rlpy_transitions` below replays exactly that rule, so these tests check that d3rlpy
sees our N transitions, in order, and nothing else. The training itself runs only in
.venv-peers (make peers-venv).
"""

import importlib.util
import subprocess
import sys

import numpy as np
import pytest

import sims
from baselines.peers import dataset_arrays, train_peer


def d3rlpy_transitions(arrays):
    """Transitions as d3rlpy's picker reads them: y, a, r, y_next, terminal."""
    ends = np.flatnonzero((arrays["terminals"] > 0) | (arrays["timeouts"] > 0)) + 1
    assert ends[-1] == len(arrays["rewards"]), "the last row must end an episode"
    out, start = [], 0
    for stop in ends:
        obs, act, rew = (arrays[k][start:stop] for k in ("observations", "actions", "rewards"))
        terminated = arrays["terminals"][stop - 1] > 0
        for i in range(stop - start if terminated else stop - start - 1):
            last = terminated and i == stop - start - 1
            out.append((obs[i], act[i], rew[i], np.zeros_like(obs[i]) if last else obs[i + 1], last))
        start = stop
    y, a, r, y_next, t = (np.array(c) for c in zip(*out, strict=True))
    return y, a, r, y_next, t


def check_exact(data, u_min, u_max):
    y, a, r, y_next, t = d3rlpy_transitions(dataset_arrays(data, u_min, u_max))
    f32 = np.float32
    assert len(r) == len(data)
    np.testing.assert_array_equal(y, data.observation.astype(f32))
    np.testing.assert_array_equal(r, (-data.cost).astype(f32))
    np.testing.assert_array_equal(t, data.terminated)
    live = ~data.terminated
    np.testing.assert_array_equal(y_next[live], data.next_observation[live].astype(f32))
    u_back = u_min + (a.astype(float) + 1) / 2 * (u_max - u_min)
    np.testing.assert_allclose(u_back, data.action, atol=1e-5 * np.max(u_max - u_min))


def test_babbling_episodes_map_exactly():
    env = sims.make_system("pendulum")
    data = sims.babble(env, np.random.default_rng(0), 3, 50)
    arrays = dataset_arrays(data, env.u_min, env.u_max)
    assert len(arrays["rewards"]) == len(data) + 3  # one final y_next row per episode
    assert np.all(np.abs(arrays["actions"]) <= 1)
    check_exact(data, env.u_min, env.u_max)


def test_terminal_and_broken_runs_map_exactly():
    env = sims.make_system("pendulum")
    data = sims.babble(env, np.random.default_rng(1), 2, 30)
    term = data.terminated.copy()
    term[[9, 40]] = True  # a terminal in the middle of each episode: the next row starts a run
    noisy = data.next_observation.copy()
    noisy[20] += 1e-3  # y_next no longer equals the next y: the run must break there
    check_exact(data.replace(terminated=term, next_observation=noisy), env.u_min, env.u_max)


def test_two_dimensional_commands_are_scaled_per_dimension():
    rng = np.random.default_rng(2)
    door = sims.make_system("door_pull")
    data = sims.babble(door, rng, 2, 20)
    check_exact(data, door.u_min, door.u_max)
    lo_hi = dataset_arrays(data.replace(action=np.stack([door.u_min, door.u_max] * 20)),
                           door.u_min, door.u_max)["actions"]
    assert np.array_equal(lo_hi[:2], [[-1, -1], [1, 1]])


def test_import_is_lazy_and_the_missing_venv_is_named():
    code = "import sys, baselines.peers; print('torch' in sys.modules or 'd3rlpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    if importlib.util.find_spec("d3rlpy") is not None:
        pytest.skip("d3rlpy is installed here (a peers venv): the missing-d3rlpy message cannot be checked")
    env = sims.make_system("pendulum")
    data = sims.babble(env, np.random.default_rng(0), 1, 10)
    with pytest.raises(ImportError, match="make peers-venv"):
        train_peer("td3+bc", data, env.u_min, env.u_max, n_steps=2, eval_every=1)


# ---------------------------------------------------------------------------------------
# in .venv-peers only (make peers-venv): against d3rlpy itself
# ---------------------------------------------------------------------------------------


def test_replay_matches_d3rlpys_own_picker():
    d3rlpy = pytest.importorskip("d3rlpy", reason="needs d3rlpy: run in .venv-peers (make peers-venv)")
    from baselines.peers import _mdp_dataset

    env = sims.make_system("pendulum")
    data = sims.babble(env, np.random.default_rng(3), 2, 30)
    term = data.terminated.copy()
    term[12] = True
    arrays = dataset_arrays(data.replace(terminated=term), env.u_min, env.u_max)
    picker = d3rlpy.dataset.BasicTransitionPicker()
    theirs = [(t.observation, t.action, t.reward[0], t.next_observation, bool(t.terminal))
              for ep in _mdp_dataset(d3rlpy, arrays).episodes
              for t in (picker(ep, i) for i in range(ep.transition_count))]
    for a, b in zip(zip(*theirs, strict=True), d3rlpy_transitions(arrays), strict=True):
        assert np.array_equal(np.array(a).reshape(b.shape), b)


@pytest.mark.parametrize("name", ["td3+bc", "iql"])
def test_a_few_steps_train_a_bounded_reproducible_policy(name):
    pytest.importorskip("d3rlpy", reason="needs d3rlpy: run in .venv-peers (make peers-venv)")
    env = sims.make_system("pendulum")
    data = sims.babble(env, np.random.default_rng(4), 2, 200)
    y = np.random.default_rng(5).normal(0, 5, (64, 2))

    def run():
        r = train_peer(name, data, env.u_min, env.u_max, n_steps=6, eval_every=3, seed=0, n_threads=1,
                       evaluate=lambda policy: {"u_mean": float(policy(y).mean())})
        return r, r.policy(y)

    (r1, u1), (_, u2) = run(), run()
    assert [c["step"] for c in r1.curve] == [3, 6] and r1.dataset_transitions == len(data)
    assert u1.shape == (64, 1) and np.all((u1 >= env.u_min) & (u1 <= env.u_max))
    assert np.array_equal(u1, u2)
