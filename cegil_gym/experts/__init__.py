"""Expert controllers that CEGIL imitates."""

from cegil_gym.experts.mpc import ExpertFailure, FlyingRobotMPC, SolveStats

__all__ = ["ExpertFailure", "FlyingRobotMPC", "SolveStats"]
