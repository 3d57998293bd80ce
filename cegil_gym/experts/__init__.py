"""Expert controllers that CEGIL imitates."""

from cegil_gym.experts.adaptive_cruise_mpc import AdaptiveCruiseMPC
from cegil_gym.experts.mpc import FlyingRobotMPC
from cegil_gym.experts.nmpc import NMPC, ExpertFailure, SolveStats

__all__ = ["NMPC", "AdaptiveCruiseMPC", "ExpertFailure", "FlyingRobotMPC", "SolveStats"]
