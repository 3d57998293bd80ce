"""Environments: the flying robot of the paper's case study and its vectorised twin."""

from cegil_gym.envs.flying_robot import X0_HIGH, X0_LOW, FlyingRobotEnv
from cegil_gym.envs.flying_robot_vector import FlyingRobotVectorEnv

__all__ = ["X0_HIGH", "X0_LOW", "FlyingRobotEnv", "FlyingRobotVectorEnv"]
