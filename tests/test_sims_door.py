"""Doors (Sec. IV-B): closer, stops with restitution, jam, J^T u, observations, gap, cost."""

import numpy as np
import pytest

import sims
from sims import DOOR_KINDS, Door, DoorParams, door_phase_bounds


def _coast(door, x, n_steps, u=None):
    """States (n_steps + 1, n, P) under a held force (zero by default)."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    u = np.zeros((x.shape[0], 2)) if u is None else np.broadcast_to(u, (x.shape[0], 2))
    xs = [x]
    for _ in range(n_steps):
        xs.append(door.step(xs[-1], u))
    return np.array(xs)


def test_closer_returns_released_door_to_rest_at_zero():
    door = Door("pull_closer")
    xs = _coast(door, [-1.0, 0.0], 20 * 200)  # 20 s
    assert np.all(xs[..., 0] <= 0.0)
    np.testing.assert_allclose(xs[-1, 0], [0.0, 0.0], atol=1e-3)
    # without the closer the same door only feels friction and stays where it was released
    xs_free = _coast(Door("pull"), [-1.0, 0.0], 20 * 200)
    np.testing.assert_allclose(xs_free[-1, 0], [-1.0, 0.0], atol=1e-9)


@pytest.mark.parametrize(
    ("kind", "x0", "stop"),
    [
        ("push", [0.5, -2.0], 0.0),  # into the frame
        ("pull", [-0.5, 2.0], 0.0),
        ("push", [1.5, 3.0], 2 * np.pi / 3),  # into the hinge limit
        ("swing", [-1.5, -3.0], -2 * np.pi / 3),
        ("push_obstacle", [1.9, 1.0, 1.0], 2 * np.pi / 3),  # already jammed
    ],
)
@pytest.mark.parametrize("c_r", [0.1, 0.5])
def test_restitution_at_the_stops(kind, x0, stop, c_r):
    door = Door(kind, DoorParams(restitution=c_r))
    xs = _coast(door, x0, 400)[:, 0]
    q, v = xs[:, 0], xs[:, 1]
    lo, hi = door.bounds.q_min, door.bounds.q_max
    assert np.all((q >= lo) & (q <= hi))
    t = int(np.flatnonzero(np.sign(v) != np.sign(v[0]))[0])  # first sample after the impact
    # A coasting door obeys I v' = -b v, so dv/dq = -b / I: the speed on reaching the stop is exact.
    b = door.params.friction * (door.params.jam_factor if kind == "push_obstacle" else 1.0)
    v_hit = x0[1] - b / door.params.hinge_inertia * (stop - x0[0])
    assert v[t] == pytest.approx(-c_r * v_hit, rel=2e-3)


def test_swing_door_passes_through_closed_freely():
    xs = _coast(Door("swing"), [0.3, -1.0], 200)[:, 0]
    assert xs[:, 0].min() < -0.3
    assert np.all(xs[:, 1] < 0.0)  # no impact at q = 0


@pytest.mark.parametrize("kind", DOOR_KINDS)
def test_q_never_leaves_the_stops_under_babbling(kind):
    door = Door(kind)
    tr = sims.babble(door, np.random.default_rng(0), 5, 600, hold=20)
    q = np.concatenate((tr.state[:, 0], tr.next_state[:, 0]))
    assert np.all((q >= door.bounds.q_min) & (q <= door.bounds.q_max))


def test_jam_latches_with_40x_friction():
    door = Door("push_obstacle")
    p = door.params
    xs = _coast(door, [np.pi / 3 - 0.05, 1.0, 0.0], 100)[:, 0]
    q, v, jam = xs[:, 0], xs[:, 1], xs[:, 2]
    first = int(np.argmax(q >= np.pi / 3))
    assert first > 0
    assert np.all(jam[:first] == 0.0) and np.all(jam[first:] == 1.0)
    # coasting: v(t + dt) = v(t) exp(-b dt / I); the decay rate tells the friction
    rate = -np.log(v[1:] / v[:-1]) / door.dt * p.hinge_inertia
    np.testing.assert_allclose(rate[: first - 1], p.friction, rtol=1e-6)
    np.testing.assert_allclose(rate[first + 1 :], 40 * p.friction, rtol=1e-6)
    # driven back below pi/3 (torque -25 (sin q + cos q) < 0 on the push door) it stays jammed
    back = _coast(door, xs[-1], 400, u=[25.0, -25.0])[:, 0]
    assert back[-1, 0] < np.pi / 3 - 0.2 and np.all(back[:, 2] == 1.0)
    # the plain push door is not slowed at pi/3
    plain = _coast(Door("push"), [np.pi / 3 - 0.05, 1.0], 100)[:, 0]
    np.testing.assert_allclose(-np.log(plain[1:, 1] / plain[:-1, 1]) / door.dt * p.hinge_inertia, p.friction, rtol=1e-6)


@pytest.mark.parametrize("params", [DoorParams(), DoorParams(handle_radius=0.8, hinge_position=(0.3, -0.2))])
def test_JTu_is_the_torque_of_the_force_at_the_handle(params):
    # Virtual work: tau dq = u . dr, with r read from the observation. The simulator's torque is
    # read off its own motion from rest, q(h) = q + tau h^2 / (2 I) + O(h^3), without friction.
    rng = np.random.default_rng(4)
    n, eps, h = 50, 1e-6, 1e-4
    q = rng.uniform(-2.0, 2.0, n)
    u = rng.uniform(-25, 25, (n, 2))
    door = Door("swing", DoorParams(**{**params.__dict__, "friction": 0.0, "dt": h, "substeps": 1}))
    r = lambda q: door.observe(np.stack((q, np.zeros_like(q)), axis=1))[:, :2]  # noqa: E731
    tau_virtual = np.sum(u * (r(q + eps) - r(q - eps)), axis=1) / (2 * eps)
    tau_JT = np.sum(door.jacobian(q) * u, axis=1)
    np.testing.assert_allclose(tau_JT, tau_virtual, rtol=1e-6, atol=1e-6)
    q_next = door.step(np.stack((q, np.zeros(n)), axis=1), u)[:, 0]
    tau_sim = 2 * door.params.hinge_inertia * (q_next - q) / h**2
    np.testing.assert_allclose(tau_sim, tau_virtual, rtol=1e-3, atol=1e-3)


def test_pull_and_push_directions_are_physical():
    # The robot stands at -y: pulling (force -y) opens the pull door towards it, pushing (+y) the push door.
    for kind, f_y, sign in (("pull", -10.0, -1), ("push", 10.0, 1)):
        door = Door(kind)
        x = _coast(door, np.zeros(2), 100, u=[0.0, f_y])[-1, 0]
        assert sign * x[0] > 0.1
        assert sign * door.observe(x[None])[0, 1] > 0.0  # handle moved to the robot's side (pull) or away
        x_wrong = _coast(door, np.zeros(2), 100, u=[0.0, -f_y])[-1, 0]
        np.testing.assert_array_equal(x_wrong, 0.0)  # held shut against the frame


def test_rdot_is_the_derivative_of_r():
    door = Door("swing")
    rng = np.random.default_rng(5)
    u = np.repeat(rng.uniform(-25, 25, (20, 2)), 10, axis=0)  # each force held 10 samples, 1 s
    x = [np.zeros((1, 2))]
    for t in range(200):
        x.append(door.step(x[-1], u[t][None]))
    x = np.concatenate(x)
    assert np.abs(x[:, 0]).max() < door.bounds.q_max  # no impact, so r is smooth
    y = door.observe(x)
    fd = (y[2:, :2] - y[:-2, :2]) / (2 * door.dt)  # central difference at samples 1..199
    smooth = np.all(u[1:200] == u[:199], axis=1)  # r'' is continuous across samples t-1, t
    scale = np.abs(y[:, 2:]).max()
    assert scale > 0.1
    np.testing.assert_allclose(fd[smooth], y[1:-1, 2:][smooth], atol=1e-4 * scale)
    np.testing.assert_allclose(np.linalg.norm(y[:, :2], axis=1), door.params.handle_arm, atol=1e-12)


def test_gap_and_cost_are_eq_21():
    w = 1.0
    q = np.array([0.0, np.pi / 2, 2 * np.pi / 3, -np.pi / 2])
    np.testing.assert_allclose(sims.door.gap(q, w, "capped"), [0.0, 1.0, 1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(sims.door.gap(q, w, "chord"), [0.0, np.sqrt(2), np.sqrt(3), np.sqrt(2)], atol=1e-12)
    np.testing.assert_allclose(sims.door.gap(q, w, "sin"), [0.0, 1.0, np.sqrt(3) / 2, 1.0], atol=1e-12)
    # the default gap has zero slope at the closed door
    assert sims.door.gap(np.array([1e-4]), w)[0] < 1e-8
    door = Door("push")
    x = np.array([[np.pi / 2, 2.0]])
    u = np.array([[3.0, 4.0]])
    y = door.observe(x)
    expected = -1.0 + 5e-3 * np.sum(y[0, 2:] ** 2) + 1e-4 * 25.0
    assert door.cost(x, u)[0] == pytest.approx(expected, abs=1e-12)
    assert Door("push", DoorParams(gap="chord")).cost(x, u)[0] == pytest.approx(expected + 1 - np.sqrt(2))


def test_attributes_bounds_and_starts():
    for kind in DOOR_KINDS:
        door = Door(kind)
        assert (door.dt, door.n_obs, door.n_act) == (1 / 200, 4, 2)
        assert door.n_state == (3 if kind == "push_obstacle" else 2)
        np.testing.assert_array_equal(door.u_max, [25.0, 25.0])
        np.testing.assert_array_equal(door.u_min, [-25.0, -25.0])
        np.testing.assert_array_equal(door.test_starts(), np.zeros((1, door.n_state)))
        np.testing.assert_array_equal(door.babble_start(np.random.default_rng(0), 5), np.zeros((5, door.n_state)))
        assert sims.make_system(f"door_{kind}").kind == kind
    assert Door("push").params.hinge_inertia == pytest.approx(5.0)
    b = door_phase_bounds("pull")
    assert (b.q_min, b.q_max, b.q_open, b.q_jam) == (-2 * np.pi / 3, 0.0, np.pi / 2, None)
    assert door_phase_bounds("push_obstacle").q_jam == np.pi / 3
    assert door_phase_bounds("swing").q_min == -door_phase_bounds("swing").q_max
    assert sims.make_system("door_push", hinge_position=[1.0, 2.0]).params.hinge_position == (1.0, 2.0)


def test_bad_door_input_is_rejected():
    with pytest.raises(ValueError, match="kind"):
        Door("revolving")
    with pytest.raises(ValueError, match="gap"):
        DoorParams(gap="area")
    with pytest.raises(ValueError, match="restitution"):
        DoorParams(restitution=1.5)
    with pytest.raises(ValueError, match=r"x must have shape \(n, 3\)"):
        Door("push_obstacle").step(np.zeros((2, 2)), np.zeros((2, 2)))


@pytest.mark.parametrize(("kw", "message"), [
    (dict(friction=np.nan), r"friction must be a finite number in \[0, inf\), got nan.*default is 0\.1"),
    (dict(f_max=np.inf), r"f_max must be a finite number in \(0, inf\), got inf"),
    (dict(jam_factor=np.nan), r"jam_factor must be a finite number in \[1, inf\)"),
    (dict(k_c="1"), r"k_c must be a finite number"),
    (dict(inertia=-1.0), r"inertia must be a finite number in \(0, inf\) or None"),
    (dict(hinge_position=5), r"hinge_position must be a pair \(x, y\) of finite numbers"),
    (dict(hinge_position=(np.nan, 0.0)), r"hinge_position must be a pair"),
    (dict(hinge_limit=0.5), r"jam_angle \(the obstacle's angle, 1\.0472\) must be below hinge_limit \(0\.5\)"),
    (dict(substeps=2.5), r"substeps must be a whole number >= 1, got 2\.5"),
])
def test_every_door_parameter_is_checked_by_name(kw, message):
    """NaN and inf passed the range checks (all-NaN data, or an OverflowError in babbling),
    and some messages named another parameter or none."""
    with pytest.raises(ValueError, match=message):
        DoorParams(**kw)


def test_a_whole_float_substeps_is_an_int_and_the_cost_checks_its_commands():
    """substeps=2.0 passed the check and then failed in step (range of a float); a cost given
    commands of the wrong shape broadcast them silently (every row charged the sum)."""
    p = DoorParams(substeps=2.0)
    assert type(p.substeps) is int and p.substeps == 2
    d = Door("push", p)
    assert d.step(np.zeros((1, 2)), np.ones((1, 2))).tobytes() == Door("push").step(np.zeros((1, 2)), np.ones((1, 2))).tobytes()
    x = np.zeros((3, 2))
    with pytest.raises(ValueError, match=r"u must have shape \(3, 2\) to match x of shape \(3, 2\), got \(3,\)"):
        d.cost(x, np.zeros(3))
    with pytest.raises(ValueError, match=r"got \(3, 3\)"):
        d.cost(x, np.ones((3, 3)))
    u = np.array([[1.0, 0.0], [0.0, 0.0], [3.0, 0.0]])
    np.testing.assert_allclose(d.cost(x, u) - d.cost(x, 0 * u), 1e-4 * np.array([1.0, 0.0, 9.0]))


def test_a_start_outside_the_stops_is_refused():
    """A push door started at q = 3 (beyond its stop at 2.09) was thrown to the stop in one
    sample and scored as opened at once."""
    import sims

    for kind, q in (("push", 3.0), ("push", -0.5), ("pull", 0.5), ("swing", -2.5)):
        with pytest.raises(ValueError, match=rf"x0: run 1 starts at q = {q:g}, outside the {kind} door's stops"):
            sims.rollout(Door(kind), lambda y: np.zeros((len(y), 2)), np.array([[0.0, 0.0], [q, 0.0]]), 3)
    ro = sims.rollout(Door("push"), lambda y: np.zeros((len(y), 2)), np.array([[2.0943, 0.0]]), 3)
    assert ro.state.shape == (1, 4, 2)
