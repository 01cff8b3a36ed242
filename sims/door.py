"""The five doors of Sec. IV-B: a rigid door on a hinge, opened by a Cartesian force.

Frame and geometry (the paper's Fig. 1 gives no numbers; these are our choices)
    The wall runs along the x axis with the hinge at `hinge_position` (default the
    origin); the closed door lies along +x. The robot stands on the -y side. The handle
    sits on the door at distance `handle_radius` from the hinge (default: the door's free
    edge, radius = width), so

        r(q) = hinge + a (cos q, sin q),    J(q) = dr/dq = a (-sin q, cos q),
        r'   = J(q) q'.

    q < 0 swings the handle towards the robot (-y): the *pull* door lives in
    (-2pi/3, 0]; q > 0 swings it away: the *push* door lives in [0, 2pi/3). At the
    closed door a force -y (pulling) gives torque -a|u_y| and opens a pull door.

Dynamics, with I = m w^2 / 3 (a uniform slab about its edge, 5 kg m^2 by default)
    I q'' = J(q)^T u - b q' + tau_c,   |u_i| <= f_max
    tau_c = -k_c q - b_c q'              (pull door with closer only)
    b     = friction, x jam_factor once jammed  (push door with obstacle only)

    Stops: one-way doors have a stop at the frame (q = 0) and at the hinge limit; the
    swing door only at +-hinge_limit and passes through 0 freely. A stop is an inelastic
    impact: after each RK4 sub-step that crosses it, the crossing is located by linear
    interpolation, the velocity there is reversed and scaled, q' -> -c_r q', and the door
    flies free from the stop for the rest of the sub-step. q never leaves the stops.

    Jam: the obstacle door's jam flag is set at the end of the first sub-step with
    q >= jam_angle and never cleared; the obstacle changes the friction only (it is not a
    stop). Its hidden state is x = (q, q', jammed), P = 3; the other doors have P = 2.

Observation and cost
    y = (r, r') in R^4
    (21) j = -g(q) + w_v r'.r' + w_f u.u
    gap g(q), selected by `gap`:
        "capped" (default)  w min(1, 1 - cos q)   zero slope at the closed door
        "chord"             2 w sin(|q| / 2)      distance from the free edge to the frame
        "sin"               w sin|q|              peaks exactly at |q| = pi/2
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sims._rk4 import (
    check_batch,
    check_commands,
    check_number,
    check_params,
    check_states,
    is_finite_real,
    rk4_substep,
)

DOOR_KINDS = ("pull", "push", "swing", "pull_closer", "push_obstacle")
GAPS = ("capped", "chord", "sin")

HINGE_LIMIT = 2.0 * np.pi / 3.0  # |q| <= 2pi/3 for every door (Sec. IV-B)
OBSTACLE_ANGLE = np.pi / 3.0  # the obstacle door jams at q = pi/3
OPEN_ANGLE = np.pi / 2.0  # "fully open" at |q| >= pi/2
REST_SPEED = 0.05  # "at rest" at |q'| < 0.05 rad/s


@dataclass(frozen=True)
class DoorParams:
    """Physical, geometric and task parameters of the doors, SI units.

    m : door mass (kg); width : door width w (m)
    inertia : about the hinge (kg m^2); None -> uniform slab, m w^2 / 3
    friction : viscous hinge friction b (N m s/rad)
    restitution : c_r of the inelastic impacts at the stops
    hinge_limit : the hinge stops at +-hinge_limit (rad)
    k_c, b_c : closer stiffness (N m/rad) and damping (N m s/rad), pull_closer only
    jam_angle, jam_factor : the obstacle jams the door at q >= jam_angle, multiplying the
        friction by jam_factor from then on (push_obstacle only)
    f_max : force bound (N), u_i in [-f_max, f_max]
    handle_radius : hinge-to-handle distance a (m); None -> width (the free edge)
    hinge_position : (x, y) of the hinge in the observation frame (m)
    gap : the gap g(q) of (21): "capped", "chord" or "sin" (see the module docstring)
    w_v, w_f : velocity and force weights of (21)
    dt : sample period (s), 200 Hz (3000 samples = 5 runs of 3 s)
    substeps : RK4 sub-steps per sample (also the time resolution of impacts and the jam)
    """

    m: float = 15.0
    width: float = 1.0
    inertia: float | None = None
    friction: float = 0.1
    restitution: float = 0.1
    hinge_limit: float = HINGE_LIMIT
    k_c: float = 1.0
    b_c: float = 0.5
    jam_angle: float = OBSTACLE_ANGLE
    jam_factor: float = 40.0
    f_max: float = 25.0
    handle_radius: float | None = None
    hinge_position: tuple[float, float] = (0.0, 0.0)
    gap: str = "capped"
    w_v: float = 5e-3
    w_f: float = 1e-4
    dt: float = 1.0 / 200.0
    substeps: int = 2

    def __post_init__(self) -> None:
        check_params(self, positive=("m", "width", "f_max", "dt", "hinge_limit"),
                     non_negative=("friction", "k_c", "b_c", "w_v", "w_f"), whole=("substeps",))
        check_number(self, "restitution", 0.0, high=1.0)
        check_number(self, "jam_factor", 1.0)
        check_number(self, "jam_angle", 0.0, low_open=True)
        if not self.jam_angle < self.hinge_limit:
            raise ValueError(f"jam_angle (the obstacle's angle, {self.jam_angle:g}) must be below hinge_limit "
                             f"({self.hinge_limit:g}): with a smaller hinge_limit, lower jam_angle too")
        for name in ("inertia", "handle_radius"):
            check_number(self, name, 0.0, low_open=True, optional=True)
        position = self.hinge_position
        if not (isinstance(position, tuple | list | np.ndarray) and len(position) == 2
                and all(is_finite_real(v) for v in position)):
            raise ValueError(f"hinge_position must be a pair (x, y) of finite numbers (m), got {position!r}")
        if self.gap not in GAPS:
            raise ValueError(f"gap must be one of {GAPS}, got {self.gap!r}")

    @property
    def hinge_inertia(self) -> float:
        """I, the inertia about the hinge (kg m^2): `inertia`, or m w^2 / 3 when None."""
        return self.m * self.width**2 / 3.0 if self.inertia is None else float(self.inertia)

    @property
    def handle_arm(self) -> float:
        """a, the hinge-to-handle distance (m): `handle_radius`, or the width when None."""
        return self.width if self.handle_radius is None else float(self.handle_radius)


@dataclass(frozen=True)
class DoorBounds:
    """Angles that delimit a door's phase space, for plots (rad).

    q_min, q_max : the stops; q_open : |q| >= q_open is "open"; q_jam : the obstacle (or None)
    """

    q_min: float
    q_max: float
    q_open: float
    q_jam: float | None


def door_phase_bounds(kind: str, params: DoorParams | None = None) -> DoorBounds:
    """The stops, the open angle and the obstacle angle of a door kind."""
    if kind not in DOOR_KINDS:
        raise ValueError(f"kind must be one of {DOOR_KINDS}, got {kind!r}")
    p = DoorParams() if params is None else params
    lo = -p.hinge_limit if kind in ("pull", "pull_closer", "swing") else 0.0
    hi = p.hinge_limit if kind in ("push", "push_obstacle", "swing") else 0.0
    q_jam = p.jam_angle if kind == "push_obstacle" else None
    return DoorBounds(q_min=lo, q_max=hi, q_open=OPEN_ANGLE, q_jam=q_jam)


def gap(q: np.ndarray, width: float, kind: str = "capped") -> np.ndarray:
    """The gap g(q) between the door's free edge and the frame (m); see the module docstring."""
    q = np.asarray(q, dtype=np.float64)
    if kind == "capped":
        return width * np.minimum(1.0, 1.0 - np.cos(q))
    if kind == "chord":
        return 2.0 * width * np.sin(0.5 * np.abs(q))
    if kind == "sin":
        return width * np.sin(np.abs(q))
    raise ValueError(f"gap must be one of {GAPS}, got {kind!r}")


class Door:
    """One of the five doors of Sec. IV-B, vectorised over a batch of runs.

    Parameters
    ----------
    kind : {"pull", "push", "swing", "pull_closer", "push_obstacle"}
    params : DoorParams
    """

    n_obs = 4
    n_act = 2

    def __init__(self, kind: str, params: DoorParams | None = None) -> None:
        if kind not in DOOR_KINDS:
            raise ValueError(f"kind must be one of {DOOR_KINDS}, got {kind!r}")
        self.kind = kind
        self.name = f"door_{kind}"
        self.params = DoorParams() if params is None else params
        self.bounds = door_phase_bounds(kind, self.params)
        self.has_closer = kind == "pull_closer"
        self.has_obstacle = kind == "push_obstacle"
        self.n_state = 3 if self.has_obstacle else 2
        # names and units of y = (r, r'), u and x, one per dimension ("1" = dimensionless)
        self.obs_names, self.obs_units = ("r_x", "r_y", "rdot_x", "rdot_y"), ("m", "m", "m/s", "m/s")
        self.act_names, self.act_units = ("u_x", "u_y"), ("N", "N")
        self.state_names = ("q", "qdot", "jammed")[: self.n_state]
        self.state_units = ("rad", "rad/s", "1")[: self.n_state]
        self.dt = float(self.params.dt)
        self.u_min = np.full(2, -self.params.f_max)
        self.u_max = np.full(2, self.params.f_max)

    def __repr__(self) -> str:
        return f"Door({self.kind!r}, params={self.params!r})"

    # ---------------------------------------------------------------- kinematics
    def handle(self, q: np.ndarray) -> np.ndarray:
        """r(q) = hinge + a (cos q, sin q): (...) -> (..., 2)."""
        a = self.params.handle_arm
        hx, hy = self.params.hinge_position
        return np.stack((hx + a * np.cos(q), hy + a * np.sin(q)), axis=-1)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """J(q) = dr/dq = a (-sin q, cos q): (...) -> (..., 2)."""
        a = self.params.handle_arm
        return np.stack((-a * np.sin(q), a * np.cos(q)), axis=-1)

    # ------------------------------------------------------------------ dynamics
    def check_starts(self, x: np.ndarray) -> None:
        """Start states (n, P) must have q within the stops [q_min, q_max] (the door never leaves
        them; one outside was thrown to the stop in one sample and scored from there)."""
        q = np.asarray(x, dtype=np.float64)[:, 0]
        out = np.flatnonzero((q < self.bounds.q_min) | (q > self.bounds.q_max))
        if out.size:
            i = int(out[0])
            raise ValueError(f"x0: run {i} starts at q = {q[i]:g}, outside the {self.kind} door's stops "
                             f"[{self.bounds.q_min:g}, {self.bounds.q_max:g}]; fix: start inside them")

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Advance one sample period with the force held.

        x : ndarray of shape (n, P), u : ndarray of shape (n, 2) -> ndarray of shape (n, P).
        The force is applied as given (rollout and babble keep it inside the bounds).
        """
        x, u = check_batch(x, u, self.n_state, self.n_act)
        p = self.params
        inv_I = 1.0 / p.hinge_inertia
        # J(q)^T u = a (-sin q u_x + cos q u_y) = a |u| sin(phi - q), phi = atan2(u_y, u_x):
        # one sine per RK4 stage instead of two.
        amp = (p.handle_arm * inv_I) * np.hypot(u[:, 0], u[:, 1])
        phi = np.arctan2(u[:, 1], u[:, 0])
        k = p.k_c * inv_I if self.has_closer else 0.0
        b_door = p.friction * inv_I
        b_closer = p.b_c * inv_I if self.has_closer else 0.0
        b = b_door + b_closer

        def accel(q: np.ndarray, v: np.ndarray) -> np.ndarray:
            # I q'' = J(q)^T u - b q' - k_c q - b_c q'
            a_q = amp * np.sin(phi - q) - b * v
            return a_q - k * q if self.has_closer else a_q

        q, v = x[:, 0], x[:, 1]
        jammed = x[:, 2] > 0.5 if self.has_obstacle else None
        q_min, q_max = self.bounds.q_min, self.bounds.q_max
        h = self.dt / p.substeps
        for _ in range(p.substeps):
            if self.has_obstacle:
                b = b_door * np.where(jammed, p.jam_factor, 1.0) + b_closer
            q_new, v_new = rk4_substep(q, v, accel, h)
            below, above = q_new < q_min, q_new > q_max
            if below.any() or above.any():
                q_new, v_new = self._impact(q, v, q_new, v_new, below, above, h)
            if self.has_obstacle:
                jammed = jammed | (q_new >= p.jam_angle)
            q, v = q_new, v_new
        x_next = np.empty_like(x)
        x_next[:, 0] = q
        x_next[:, 1] = v
        if self.has_obstacle:
            x_next[:, 2] = jammed
        return x_next

    def _impact(self, q, v, q_new, v_new, below, above, h):
        """Inelastic impact at a stop crossed during a sub-step from (q, v) to (q_new, v_new).

        The crossing is located by linear interpolation, s in [0, 1] of the sub-step; the
        velocity there, v_c, becomes -c_r v_c; the door then moves freely away from the
        stop for the remaining (1 - s) h.
        """
        hit = below | above
        stop = np.where(below, self.bounds.q_min, self.bounds.q_max)
        dq = q_new - q
        safe_dq = np.where(dq == 0.0, 1.0, dq)
        s = np.clip((stop - q) / safe_dq, 0.0, 1.0)
        v_c = v + s * (v_new - v)
        v_out = -self.params.restitution * v_c
        q_out = np.clip(stop + v_out * (1.0 - s) * h, self.bounds.q_min, self.bounds.q_max)
        return np.where(hit, q_out, q_new), np.where(hit, v_out, v_new)

    def observe(self, x: np.ndarray) -> np.ndarray:
        """y = (r, r') = (hinge + a (cos q, sin q), a q' (-sin q, cos q)): (..., P) -> (..., 4)."""
        x = check_states(x, self.n_state)
        q, v = x[..., 0], x[..., 1]
        a = self.params.handle_arm
        hx, hy = self.params.hinge_position
        c, s = np.cos(q), np.sin(q)
        av = a * v
        return np.stack((hx + a * c, hy + a * s, -av * s, av * c), axis=-1)

    def gap(self, x: np.ndarray) -> np.ndarray:
        """g(q) of the chosen gap model: (..., P) -> (...)."""
        x = check_states(x, self.n_state)
        return gap(x[..., 0], self.params.width, self.params.gap)

    def cost(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(21) j = -g(q) + w_v r'.r' + w_f u.u: (..., P), (..., 2) -> (...)."""
        x = check_states(x, self.n_state)
        u = check_commands(u, x, self.n_act)
        p = self.params
        rdot2 = (p.handle_arm * x[..., 1]) ** 2  # |J(q) q'|^2 = a^2 q'^2
        return -gap(x[..., 0], p.width, p.gap) + p.w_v * rdot2 + p.w_f * np.sum(u * u, axis=-1)

    # ------------------------------------------------------------- start states
    def test_starts(self) -> np.ndarray:
        """The paper's single test start: at rest, closed. Shape (1, P)."""
        return np.zeros((1, self.n_state))

    def babble_start(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Babbling starts: at rest, closed (deterministic; rng unused). Shape (n, P)."""
        return np.zeros((n, self.n_state))
