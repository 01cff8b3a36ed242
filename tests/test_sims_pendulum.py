"""Pendulum (Sec. IV-A): integrator accuracy, energy, sensors, cost, start states."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import sims
from sims import Pendulum, PendulumParams


def _run_free(p, x, n_steps):
    u = np.zeros((x.shape[0], 1))
    for _ in range(n_steps):
        x = p.step(x, u)
    return x


def _free_starts(rng, n=10):
    # rest at the test angles plus random speeds up to 6 rad/s (over the top and back)
    x = Pendulum().test_starts()
    x[:, 1] = rng.uniform(-6.0, 6.0, size=x.shape[0])
    return x[:n]


def test_energy_drift_of_frictionless_pendulum_is_small_over_10s():
    # Stated bound: |E(10 s) - E(0)| < 1e-3 J (1e-4 of m g l) for RK4 at the default sub-steps.
    p = Pendulum(PendulumParams(mu=0.0))
    x0 = _free_starts(np.random.default_rng(0))
    x = _run_free(p, x0, 400)
    drift = np.abs(p.energy(x) - p.energy(x0))
    assert drift.max() < 1e-3, drift


def test_energy_drift_shrinks_at_fourth_order():
    # Halving the sub-step must cut the energy error by about 2^4 for a 4th-order method.
    x0 = _free_starts(np.random.default_rng(1))
    drifts = []
    for substeps in (1, 2):
        p = Pendulum(PendulumParams(mu=0.0, substeps=substeps))
        drifts.append(np.abs(p.energy(_run_free(p, x0, 400)) - p.energy(x0)).max())
    assert drifts[0] / drifts[1] > 8.0, drifts


def test_friction_dissipates_energy():
    p = Pendulum()
    x0 = _free_starts(np.random.default_rng(2))
    assert np.all(p.energy(_run_free(p, x0, 400)) < p.energy(x0))


@pytest.mark.parametrize("substeps", [1, 3])
def test_step_matches_solve_ivp(substeps):
    p = Pendulum(PendulumParams(substeps=substeps))
    rng = np.random.default_rng(3)
    x = np.stack((rng.uniform(-7, 7, 20), rng.uniform(-10, 10, 20)), axis=1)
    u = rng.uniform(-5, 5, (20, 1))
    prm = p.params

    def rhs(_t, z, tau):  # (19) solved for q''
        return [z[1], (tau - prm.mu * z[1] + prm.m * prm.g * prm.l * np.sin(z[0])) / (prm.m * prm.l**2)]

    x_next = p.step(x, u)
    for i in range(20):
        ref = solve_ivp(rhs, (0.0, p.dt), x[i], args=(u[i, 0],), method="DOP853", rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(x_next[i], ref.y[:, -1], atol=1e-5)


def test_upright_is_an_unstable_equilibrium_and_down_is_stable():
    p = Pendulum()
    x = np.array([[0.0, 0.0], [np.pi, 0.0], [1e-3, 0.0]])
    x_end = _run_free(p, x, 200)
    np.testing.assert_allclose(x_end[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(x_end[1], [np.pi, 0.0], atol=1e-9)
    assert abs(x_end[2, 0]) > 1.0  # a small tilt from upright falls


def test_sensors():
    x = np.array([[7.0, 0.5], [-np.pi, -1.0], [np.pi, 2.0]])
    np.testing.assert_array_equal(Pendulum(sensor="raw").observe(x), x)
    y = Pendulum(sensor="wrapped").observe(x)
    assert np.all((y[:, 0] >= -np.pi) & (y[:, 0] < np.pi))
    np.testing.assert_allclose(np.cos(y[:, 0]), np.cos(x[:, 0]), atol=1e-12)
    np.testing.assert_allclose(np.sin(y[:, 0]), np.sin(x[:, 0]), atol=1e-12)
    np.testing.assert_array_equal(y[:, 1], x[:, 1])
    cs = Pendulum(sensor="cos_sin")
    assert cs.n_obs == 3
    np.testing.assert_allclose(cs.observe(x), np.stack((np.cos(x[:, 0]), np.sin(x[:, 0]), x[:, 1]), axis=1))
    with pytest.raises(ValueError, match="sensor"):
        Pendulum(sensor="angle")


def test_cost_is_eq_20():
    p = Pendulum()
    x = np.array([[0.0, 3.0], [np.pi, 0.0], [np.pi / 2, 0.0]])
    u = np.array([[0.0], [5.0], [-2.0]])
    np.testing.assert_allclose(p.cost(x, u), [-1.0, 1.0 + 7.5e-4 * 25.0, 7.5e-4 * 4.0], atol=1e-12)


def test_attributes_and_starts():
    p = Pendulum()
    assert (p.dt, p.n_state, p.n_obs, p.n_act) == (1 / 40, 2, 2, 1)
    np.testing.assert_array_equal(p.u_min, [-5.0])
    np.testing.assert_array_equal(p.u_max, [5.0])
    s = p.test_starts()
    np.testing.assert_array_equal(s[:, 0], np.linspace(-np.pi, np.pi, 10))
    np.testing.assert_array_equal(s[:, 1], 0.0)
    b = p.babble_start(np.random.default_rng(0), 1000)
    assert b.shape == (1000, 2) and np.all(b[:, 1] == 0.0)
    assert -2 * np.pi <= b[:, 0].min() < -5.5 and 5.5 < b[:, 0].max() <= 2 * np.pi


def test_test_start_readings():
    even = Pendulum(PendulumParams(test_starts="even")).test_starts()
    np.testing.assert_array_equal(even[:, 0], np.linspace(-np.pi, np.pi, 11)[:-1])
    assert np.count_nonzero(np.isclose(np.abs(even[:, 0]), np.pi)) == 1  # the hanging state once
    assert np.isclose(even[:, 0], 0.0).any() and np.all(even[:, 1] == 0.0)
    paper = Pendulum().test_starts()[:, 0]
    assert np.count_nonzero(np.isclose(np.abs(paper), np.pi)) == 2 and not np.isclose(paper, 0.0).any()
    offset = Pendulum(PendulumParams(test_starts="offset")).test_starts()[:, 0]
    np.testing.assert_allclose(offset - paper, np.pi / 9)  # half a step: none of the paper's angles
    assert np.abs(offset[:, None] - paper[None, :]).min() > 0.3
    with pytest.raises(ValueError, match="test_starts must be one of"):
        PendulumParams(test_starts="random")


def test_bad_input_is_rejected():
    p = Pendulum()
    with pytest.raises(ValueError, match=r"x must have shape \(n, 2\)"):
        p.step(np.zeros((3, 3)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match=r"u must have shape \(3, 1\)"):
        p.step(np.zeros((3, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="substeps"):
        PendulumParams(substeps=0)
    with pytest.raises(ValueError, match="tau_max"):
        PendulumParams(tau_max=-1.0)
    for kw in (dict(mu=np.nan), dict(dt=np.inf), dict(dt="0.1"), dict(tau_max=True), dict(w_tau=-1.0)):
        with pytest.raises(ValueError, match=rf"{next(iter(kw))} must be a finite number.*the default is"):
            PendulumParams(**kw)
    assert PendulumParams(substeps=2.0).substeps == 2 and type(PendulumParams(substeps=2.0).substeps) is int
    x = np.zeros((3, 2))
    np.testing.assert_array_equal(p.cost(x, np.array([1.0, 2.0, 3.0])), p.cost(x, np.array([[1.0], [2.0], [3.0]])))
    with pytest.raises(ValueError, match=r"u must have shape \(3, 1\) to match x"):
        p.cost(x, np.zeros((3, 2)))


def test_make_system_pendulum():
    p = sims.make_system("pendulum", sensor="wrapped", mu=0.0)
    assert isinstance(p, Pendulum) and p.sensor == "wrapped" and p.params.mu == 0.0
    with pytest.raises(ValueError, match="unknown system"):
        sims.make_system("cartpole")
