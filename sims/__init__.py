"""The systems of Sec. IV (pendulum swing-up, five doors), motor babbling, rollouts, metrics.

numpy only; knows no learner: a policy is any callable y -> u. See docs/sims.md.
"""

from sims.babble import babble
from sims.door import (
    DOOR_KINDS,
    GAPS,
    HINGE_LIMIT,
    OBSTACLE_ANGLE,
    OPEN_ANGLE,
    REST_SPEED,
    Door,
    DoorBounds,
    DoorParams,
    door_phase_bounds,
)
from sims.metrics import metrics
from sims.pendulum import SENSORS, UPRIGHT_ANGLE, Pendulum, PendulumParams, wrap_angle
from sims.rollout import PolicyError, rollout
from sims.transitions import Rollout, Transitions

SYSTEM_NAMES = ("pendulum",) + tuple(f"door_{kind}" for kind in DOOR_KINDS)


def make_system(name: str, **params):
    """Build a system by name; keyword arguments override its parameter dataclass.

    name : "pendulum", "door_pull", "door_push", "door_swing", "door_pull_closer" or
        "door_push_obstacle". The pendulum also takes ``sensor`` ("raw", "wrapped",
        "cos_sin"); everything else goes to PendulumParams / DoorParams.
    """
    if name == "pendulum":
        sensor = params.pop("sensor", "raw")
        return Pendulum(PendulumParams(**params), sensor=sensor)
    if name in SYSTEM_NAMES:
        if "hinge_position" in params:  # configs give lists; the frozen dataclass wants a tuple
            params["hinge_position"] = tuple(params["hinge_position"])
        return Door(name.removeprefix("door_"), DoorParams(**params))
    raise ValueError(f"unknown system {name!r}; expected one of {SYSTEM_NAMES}")


__all__ = [
    "DOOR_KINDS",
    "GAPS",
    "HINGE_LIMIT",
    "OBSTACLE_ANGLE",
    "OPEN_ANGLE",
    "REST_SPEED",
    "SENSORS",
    "SYSTEM_NAMES",
    "UPRIGHT_ANGLE",
    "Door",
    "DoorBounds",
    "DoorParams",
    "Pendulum",
    "PendulumParams",
    "PolicyError",
    "Rollout",
    "Transitions",
    "babble",
    "door_phase_bounds",
    "make_system",
    "metrics",
    "rollout",
    "wrap_angle",
]
