"""The under-powered pendulum swing-up of Sec. IV-A, eqs. (19)-(20).

    (19)  m l^2 q'' + mu q' - m g l sin q = tau,     q = 0 upright, |tau| <= tau_max
    (20)  j = -l cos q + w_tau tau^2

The hidden state is x = (q, q') with q unwrapped (it counts full turns). The sensor map
h(x) is selectable, because the paper's "y = x" leaves open whether the angle is wrapped:

- ``"raw"``      y = (q, q'), the unwrapped angle (the literal reading of "y = x");
- ``"wrapped"``  y = (wrap(q), q') with wrap(q) in [-pi, pi);
- ``"cos_sin"``  y = (cos q, sin q, q').
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sims._rk4 import check_batch, check_commands, check_params, check_states, rk4_substep

SENSORS = ("raw", "wrapped", "cos_sin")
UPRIGHT_ANGLE = np.pi / 4  # |wrapped q| below this counts as "upright" for t_up (Sec. IV-A)
# The test starts, at rest at 10 angles q (Sec. IV-A: "evenly-spaced joint angles q in [-pi, pi]"):
#   "paper"  np.linspace(-pi, pi, 10): both ends, so the hanging state twice (+-pi), no q = 0;
#   "even"   np.linspace(-pi, pi, 11)[:-1]: 10 angles a step 2 pi / 10 apart, q = -pi and q = 0 once each;
#   "offset" the "paper" angles moved by half their step (pi / 9): held-out starts, none of the paper's.
TEST_STARTS = ("paper", "even", "offset")
# t_up counts the samples with |angle| < UPRIGHT_ANGLE, the angle read as
#   "wrapped"  wrap(q) in [-pi, pi): upright at q = 0, +-2 pi, ... (every upright position);
#   "raw"      the unwrapped q: upright only at q = 0 itself (the paper's "|q| < pi/4" read literally).
T_UP_ANGLES = ("wrapped", "raw")


@dataclass(frozen=True)
class PendulumParams:
    """Physical and task parameters of eqs. (19)-(20), SI units.

    m : mass (kg); l : length (m); mu : viscous friction (N m s/rad); g : gravity (m/s^2)
    tau_max : torque bound (N m), u in [-tau_max, tau_max]
    w_tau : torque penalty weight of (20)
    dt : sample period (s), 40 Hz in the paper
    substeps : RK4 sub-steps per sample (the torque is held over the whole sample). One
        RK4 step per 25 ms sample is already accurate to about 4e-7 rad in one sample
        against a tight-tolerance DOP853 solution, and it keeps 8000 babbling samples plus
        10 test runs at about 60 ms (see docs/sims.md); raise it for more accuracy.
    test_starts : which 10 test starts `Pendulum.test_starts` gives: "paper" (default),
        "even" or "offset" (see TEST_STARTS); evaluation only.
    t_up_angle : the angle t_up reads (sims.metrics): "wrapped" (default) or "raw" (see
        T_UP_ANGLES); evaluation only.
    """

    m: float = 1.0
    l: float = 1.0
    mu: float = 0.01
    g: float = 9.81
    tau_max: float = 5.0
    w_tau: float = 7.5e-4
    dt: float = 1.0 / 40.0
    substeps: int = 1
    test_starts: str = "paper"
    t_up_angle: str = "wrapped"

    def __post_init__(self) -> None:
        if self.test_starts not in TEST_STARTS:
            raise ValueError(f"test_starts must be one of {TEST_STARTS}, got {self.test_starts!r}")
        if self.t_up_angle not in T_UP_ANGLES:
            raise ValueError(f"t_up_angle must be one of {T_UP_ANGLES}, got {self.t_up_angle!r}")
        check_params(self, positive=("m", "l", "g", "tau_max", "dt"), non_negative=("mu", "w_tau"),
                     whole=("substeps",))


def test_angles(kind: str = "paper") -> np.ndarray:
    """The 10 test-start angles of a TEST_STARTS reading (rad)."""
    if kind == "paper":
        return np.linspace(-np.pi, np.pi, 10)
    if kind == "even":
        return np.linspace(-np.pi, np.pi, 11)[:-1]
    if kind == "offset":
        return np.linspace(-np.pi, np.pi, 10) + np.pi / 9.0
    raise ValueError(f"test starts must be one of {TEST_STARTS}, got {kind!r}")


def wrap_angle(q: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return np.mod(np.asarray(q, dtype=np.float64) + np.pi, 2.0 * np.pi) - np.pi


class Pendulum:
    """Pendulum swing-up system (Sec. IV-A), vectorised over a batch of runs.

    Parameters
    ----------
    params : PendulumParams
    sensor : {"raw", "wrapped", "cos_sin"}, the sensor map h(x) (see module docstring)
    """

    name = "pendulum"
    n_state = 2
    n_act = 1

    def __init__(self, params: PendulumParams | None = None, sensor: str = "raw") -> None:
        if sensor not in SENSORS:
            raise ValueError(f"sensor must be one of {SENSORS}, got {sensor!r}")
        self.params = PendulumParams() if params is None else params
        self.sensor = sensor
        self.dt = float(self.params.dt)
        self.n_obs = 3 if sensor == "cos_sin" else 2
        # names and units of y, u and x, one per dimension ("1" = dimensionless)
        self.obs_names, self.obs_units = {
            "raw": (("q", "qdot"), ("rad", "rad/s")),
            "wrapped": (("wrap(q)", "qdot"), ("rad", "rad/s")),
            "cos_sin": (("cos q", "sin q", "qdot"), ("1", "1", "rad/s")),
        }[sensor]
        self.act_names, self.act_units = ("tau",), ("N m",)
        self.state_names, self.state_units = ("q", "qdot"), ("rad", "rad/s")
        self.u_min = np.array([-self.params.tau_max])
        self.u_max = np.array([self.params.tau_max])

    def __repr__(self) -> str:
        return f"Pendulum(params={self.params!r}, sensor={self.sensor!r})"

    # ------------------------------------------------------------------ dynamics
    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Advance one sample period with the torque held.

        x : ndarray of shape (n, 2), u : ndarray of shape (n, 1) -> ndarray of shape (n, 2).
        The torque is applied as given (rollout and babble keep it inside the bounds).
        """
        x, u = check_batch(x, u, self.n_state, self.n_act)
        p = self.params
        inertia = p.m * p.l**2
        # (19) q'' = (tau - mu q' + m g l sin q) / (m l^2)
        a_grav = p.m * p.g * p.l / inertia
        b_fric = p.mu / inertia
        c_tau = u[:, 0] / inertia

        def accel(q: np.ndarray, v: np.ndarray) -> np.ndarray:
            return a_grav * np.sin(q) - b_fric * v + c_tau

        q, v = x[:, 0], x[:, 1]
        h = self.dt / p.substeps
        for _ in range(p.substeps):
            q, v = rk4_substep(q, v, accel, h)
        x_next = np.empty_like(x)
        x_next[:, 0] = q
        x_next[:, 1] = v
        return x_next

    def observe(self, x: np.ndarray) -> np.ndarray:
        """The sensor map h(x): (..., 2) -> (..., n_obs)."""
        x = check_states(x, self.n_state)
        q, v = x[..., 0], x[..., 1]
        if self.sensor == "raw":
            return x.copy()
        if self.sensor == "wrapped":
            return np.stack((wrap_angle(q), v), axis=-1)
        return np.stack((np.cos(q), np.sin(q), v), axis=-1)

    def cost(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(20) j = -l cos q + w_tau tau^2: (..., 2), (..., 1) -> (...)."""
        x = check_states(x, self.n_state)
        u = check_commands(u, x, self.n_act)
        p = self.params
        return -p.l * np.cos(x[..., 0]) + p.w_tau * u[..., 0] ** 2

    def energy(self, x: np.ndarray) -> np.ndarray:
        """Mechanical energy 1/2 m l^2 q'^2 + m g l cos q (conserved when mu = 0, tau = 0)."""
        x = check_states(x, self.n_state)
        p = self.params
        return 0.5 * p.m * p.l**2 * x[..., 1] ** 2 + p.m * p.g * p.l * np.cos(x[..., 0])

    # ------------------------------------------------------------- start states
    def test_starts(self) -> np.ndarray:
        """The 10 test starts at rest, shape (10, 2); the angles as `params.test_starts` selects:
        "paper" q = np.linspace(-pi, pi, 10), "even" np.linspace(-pi, pi, 11)[:-1], "offset" the
        "paper" angles + pi / 9 (half their step)."""
        q = test_angles(self.params.test_starts)
        return np.stack((q, np.zeros_like(q)), axis=1)

    def babble_start(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Babbling starts: at rest at q ~ U[-2 pi, 2 pi]. Shape (n, 2)."""
        q = rng.uniform(-2.0 * np.pi, 2.0 * np.pi, size=n)
        return np.stack((q, np.zeros(n)), axis=1)
