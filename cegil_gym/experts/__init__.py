"""What the NMPC experts share (:mod:`cegil_gym.experts.nmpc`): the base class, its failure
ladder and its statistics. Each problem's expert lives in its package
(:class:`cegil_gym.flying_robot.expert.FlyingRobotMPC`,
:class:`cegil_gym.adaptive_cruise.expert.AdaptiveCruiseMPC`,
:class:`cegil_gym.quadrotor.expert.QuadRotorMPC`)."""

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
    "Attempt",
    "ExpertFailure",
    "Rung",
    "SolveStats",
    "jit_available",
]
