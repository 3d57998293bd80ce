"""Environments: the flying robot of the paper's case study and its vectorised twin.

The vector env is imported on first use (PEP 562), because it needs gymnasium >= 1.0
(``gymnasium.vector.AutoresetMode``) while the single env, its dynamics and the expert also
import under gymnasium 0.29 (the imitation library's pin, ``benchmarks/bench_imitation.py``).
"""

from typing import Any

from cegil_gym.envs.flying_robot import X0_HIGH, X0_LOW, FlyingRobotEnv

__all__ = ["X0_HIGH", "X0_LOW", "FlyingRobotEnv", "FlyingRobotVectorEnv"]


def __getattr__(name: str) -> Any:
    if name == "FlyingRobotVectorEnv":
        from cegil_gym.envs.flying_robot_vector import FlyingRobotVectorEnv

        return FlyingRobotVectorEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
