"""Expert controllers that CEGIL imitates."""

from cegil_gym.experts.adaptive_cruise_mpc import AdaptiveCruiseMPC
from cegil_gym.experts.mpc import FlyingRobotMPC
from cegil_gym.experts.nmpc import (
    FATROP_LADDER,
    LADDER,
    NMPC,
    Attempt,
    ExpertFailure,
    Rung,
    SolveStats,
    jit_available,
)

__all__ = [
    "FATROP_LADDER",
    "LADDER",
    "NMPC",
    "AdaptiveCruiseMPC",
    "Attempt",
    "ExpertFailure",
    "FlyingRobotMPC",
    "Rung",
    "SolveStats",
    "jit_available",
]
