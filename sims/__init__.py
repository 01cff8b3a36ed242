"""The systems of Sec. IV (pendulum swing-up, five doors), motor babbling, rollouts, metrics.

numpy only; knows no learner: a policy is any callable y -> u.
"""

from sims.babble import babble
from sims.metrics import OPEN_ANGLE, REST_SPEED, metrics
from sims.pendulum import SENSORS, Pendulum, PendulumParams, wrap_angle
from sims.rollout import PolicyError, rollout
from sims.transitions import Rollout, Transitions

SYSTEM_NAMES = ("pendulum",)


def make_system(name: str, **params):
    """Build a system by name; keyword arguments override its parameter dataclass.

    "pendulum" also takes ``sensor`` ("raw", "wrapped", "cos_sin").
    """
    if name == "pendulum":
        sensor = params.pop("sensor", "raw")
        return Pendulum(PendulumParams(**params), sensor=sensor)
    raise ValueError(f"unknown system {name!r}; expected one of {SYSTEM_NAMES}")


__all__ = [
    "OPEN_ANGLE",
    "REST_SPEED",
    "SENSORS",
    "SYSTEM_NAMES",
    "Pendulum",
    "PendulumParams",
    "PolicyError",
    "Rollout",
    "Transitions",
    "babble",
    "make_system",
    "metrics",
    "rollout",
    "wrap_angle",
]
