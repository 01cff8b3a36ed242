"""Rollouts (shapes, clipping, control period, errors) and metrics on hand-built trajectories."""

import numpy as np
import pytest

import sims
from sims import Door, Pendulum, PendulumParams, PolicyError, Rollout


def test_shapes_and_consistency_with_step():
    p = Pendulum(sensor="cos_sin")
    x0 = p.test_starts()
    ro = sims.rollout(p, lambda y: -0.5 * y[:, 2:3], x0, 50)
    assert ro.state.shape == (10, 51, 2) and ro.observation.shape == (10, 51, 3)
    assert ro.action.shape == (10, 50, 1) and ro.cost.shape == (10, 50) and ro.dt == p.dt
    np.testing.assert_array_equal(ro.state[:, 0], x0)
    for t in range(50):
        np.testing.assert_array_equal(ro.state[:, t + 1], p.step(ro.state[:, t], ro.action[:, t]))
    np.testing.assert_array_equal(ro.observation, p.observe(ro.state))
    np.testing.assert_array_equal(ro.cost, p.cost(ro.state[:, :-1], ro.action))
    np.testing.assert_allclose(ro.action[..., 0], -0.5 * ro.state[:, :-1, 1])


def test_batch_equals_single_runs():
    door = Door("swing")
    policy = lambda y: 30.0 * np.tanh(np.stack((y[:, 3], -y[:, 1]), axis=1))  # noqa: E731
    x0 = np.array([[0.0, 0.0], [0.5, -1.0], [-1.0, 2.0]])
    batch = sims.rollout(door, policy, x0, 100)
    for i in range(3):
        single = sims.rollout(door, policy, x0[i], 100)
        np.testing.assert_array_equal(single.state[0], batch.state[i])


def test_commands_are_clipped_to_the_bounds():
    door = Door("push")
    ro = sims.rollout(door, lambda y: np.tile([1e3, -1e3], (len(y), 1)), door.test_starts(), 10)
    np.testing.assert_array_equal(ro.action, np.broadcast_to([25.0, -25.0], ro.action.shape))


def test_control_every_holds_the_command():
    calls = []

    def policy(y):
        calls.append(y.copy())
        return np.full((len(y), 1), float(len(calls)))

    p = Pendulum()
    ro = sims.rollout(p, policy, p.test_starts()[:2], 10, control_every=4)
    assert len(calls) == 3  # samples 0, 4, 8
    np.testing.assert_array_equal(ro.action[0, :, 0], [1, 1, 1, 1, 2, 2, 2, 2, 3, 3])
    np.testing.assert_array_equal(calls[1], ro.observation[:, 4])


def test_one_dimensional_command_is_accepted_for_one_actuator():
    p = Pendulum()
    ro = sims.rollout(p, lambda y: np.ones(len(y)), p.test_starts(), 3)
    np.testing.assert_array_equal(ro.action, 1.0)


@pytest.mark.parametrize(
    ("policy", "message"),
    [
        (lambda y: np.zeros((len(y), 2)), r"shape \(10, 1\).*got \(10, 2\)"),
        (lambda y: np.zeros(3), r"shape \(10, 1\).*got \(3,\)"),
        (lambda y: np.full((len(y), 1), np.nan), "non-finite"),
        (lambda y: "a", r"policy must return numbers .* got str 'a' at sample 0"),
        (lambda y: [[1.0], [1.0, 2.0]], r"policy must return numbers .* got list .* at sample 0"),
        (lambda y: {"u": 1}, r"policy must return numbers .* got dict"),
    ],
)
def test_bad_policy_output_is_rejected(policy, message):
    p = Pendulum()
    with pytest.raises(PolicyError, match=message):
        sims.rollout(p, policy, p.test_starts(), 5)


def test_huge_finite_commands_are_clipped_not_called_non_finite():
    # their sum overflows to inf; no command is non-finite
    p = Pendulum()
    ro = sims.rollout(p, lambda y: np.full((len(y), 1), 1e308), p.test_starts()[:3], 2)
    np.testing.assert_array_equal(ro.action, 5.0)


def test_nan_midway_names_the_sample_and_run():
    def policy(y):
        u = np.zeros((len(y), 2))
        if y[0, 0] != 1.0:  # the handle has moved: sample > 0
            u[1, 0] = np.inf
        return u + 10.0

    door = Door("push")
    with pytest.raises(PolicyError, match="run 1 at sample 1"):
        sims.rollout(door, policy, np.zeros((2, 2)), 5)


def test_bad_start_states():
    with pytest.raises(ValueError, match="x0"):
        sims.rollout(Pendulum(), lambda y: y[:, :1], np.zeros((2, 3)), 5)
    for bad in (np.nan, np.inf):  # gave an all-NaN run, a NaN cost and t_up 0, silently
        with pytest.raises(ValueError, match=r"x0 must be finite: run 1 starts at \["):
            sims.rollout(Pendulum(), lambda y: y[:, :1], np.array([[0.0, 0.0], [bad, 0.0]]), 5)
    with pytest.raises(ValueError, match="control_every"):
        sims.rollout(Pendulum(), lambda y: y[:, :1], np.zeros((2, 2)), 5, control_every=0)


# ----------------------------------------------------------------- metrics
def _rollout(q, v, cost, dt, n_act=1):
    q, v = np.atleast_2d(q).astype(float), np.atleast_2d(v).astype(float)
    n, T1 = q.shape
    return Rollout(
        state=np.stack((q, v), axis=-1),
        observation=np.zeros((n, T1, 2)),
        action=np.zeros((n, T1 - 1, n_act)),
        cost=np.asarray(cost, dtype=float).reshape(n, T1 - 1),
        dt=dt,
    )


def test_pendulum_metrics_on_a_hand_built_trajectory():
    # upright: |wrap(q)| < pi/4 at samples 0..T-1; the final state is not a sample
    q = [[0.0, 2 * np.pi + 0.1, np.pi / 4, -np.pi / 4 + 1e-3, np.pi, 4 * np.pi - 0.2, 0.0]]
    ro = _rollout(q, np.zeros((1, 7)), [[1.0, -2.0, 0.5, 0.5, 3.0, -1.0]], dt=0.5)
    m = sims.metrics(Pendulum(), ro)
    assert m["t_up"][0] == pytest.approx(0.5 * 4)  # samples 0, 1, 3, 5
    assert m["cost"][0] == pytest.approx(0.5 * 2.0)


def test_pendulum_t_up_on_the_raw_angle_counts_only_the_upright_position_at_zero():
    # the same trajectory: raw |q| < pi/4 only at samples 0 and 3 (2 pi + 0.1 and 4 pi - 0.2 are not)
    q = [[0.0, 2 * np.pi + 0.1, np.pi / 4, -np.pi / 4 + 1e-3, np.pi, 4 * np.pi - 0.2, 0.0]]
    ro = _rollout(q, np.zeros((1, 7)), [[1.0, -2.0, 0.5, 0.5, 3.0, -1.0]], dt=0.5)
    raw = sims.metrics(Pendulum(PendulumParams(t_up_angle="raw")), ro)
    assert raw["t_up"][0] == pytest.approx(0.5 * 2)
    assert raw["cost"][0] == pytest.approx(0.5 * 2.0)  # the cost does not depend on the reading
    with pytest.raises(ValueError, match="t_up_angle must be one of"):
        PendulumParams(t_up_angle="unwrapped")


def test_door_metrics_on_hand_built_trajectories():
    dt = 0.1
    q = np.array(
        [
            [0.0, 1.0, 1.6, 1.7, 1.7],  # opens at sample 2, at rest at the end
            [0.0, -0.5, -1.0, -1.2, -1.3],  # never opens
            [0.0, 1.0, 1.6, 1.7, 1.8],  # open but still moving at the end
            [0.0, -1.0, -1.5, -2.0, -np.pi / 2],  # pull side, ends exactly at -pi/2 almost at rest
        ]
    )
    v = np.zeros_like(q)
    v[2, -1], v[3, -1] = 0.1, -0.049
    ro = _rollout(q, v, np.arange(16.0).reshape(4, 4), dt, n_act=2)
    m = sims.metrics(Door("swing"), ro)
    np.testing.assert_array_equal(m["success"], [True, False, False, True])
    np.testing.assert_allclose(m["open_time"], [0.2, np.nan, 0.2, 0.3])
    np.testing.assert_allclose(m["cost"], dt * np.arange(16.0).reshape(4, 4).sum(axis=1))
    assert m["success"].dtype == bool


def test_metrics_of_real_runs_agree_with_the_definitions():
    door = Door("pull")
    ro = sims.rollout(door, lambda y: np.tile([0.0, -10.0], (len(y), 1)), door.test_starts(), 600)
    m = sims.metrics(door, ro)
    assert m["cost"][0] == pytest.approx(ro.cost.sum() * door.dt)
    q = ro.state[0, :, 0]
    assert m["open_time"][0] == pytest.approx(np.argmax(np.abs(q) >= np.pi / 2) * door.dt)


def test_metrics_reject_unknown_systems():
    with pytest.raises(TypeError, match="Pendulum and Door"):
        sims.metrics(object(), _rollout([[0.0, 0.0]], [[0.0, 0.0]], [[0.0]], 0.1))


def test_metrics_refuse_a_rollout_of_another_system():
    # a pendulum run (P = 2, Q = 1) scored as the push door (P = 2, Q = 2) gave door metrics
    pend = Pendulum()
    ro = sims.rollout(pend, lambda y: np.zeros((len(y), 1)), pend.test_starts(), 4)
    with pytest.raises(ValueError, match=r"rollout does not belong to door_push: .* action \(10, 4, 1\), "
                                         r"but door_push has P = 2 state and Q = 2 command"):
        sims.metrics(sims.make_system("door_push"), ro)
    door = sims.make_system("door_push")
    ro = sims.rollout(door, lambda y: np.zeros((len(y), 2)), door.test_starts(), 4)
    with pytest.raises(ValueError, match="rollout does not belong to pendulum"):
        sims.metrics(pend, ro)
    with pytest.raises(ValueError, match=r"door_push_obstacle has P = 3 state"):
        sims.metrics(sims.make_system("door_push_obstacle"), ro)
    assert set(sims.metrics(door, ro)) == {"cost", "success", "open_time"}


def test_metrics_refuse_rollout_arrays_that_disagree():
    ro = _rollout([[0.0, 0.1, 0.2]], np.zeros((1, 3)), [[1.0, 2.0]], 0.1)
    short = Rollout(state=ro.state, observation=ro.observation, action=ro.action, cost=ro.cost[:, :1],
                    dt=ro.dt)
    with pytest.raises(ValueError, match=r"cost \(1, 2\), got \(1, 2, 1\) and \(1, 1\)"):
        sims.metrics(Pendulum(), short)
