"""Environments: the flying robot of the paper's case study, the ARCH-COMP adaptive cruise
control, and their vectorised twins.

The vector envs are imported on first use (PEP 562), because they need gymnasium >= 1.0
(``gymnasium.vector.AutoresetMode``) while the single env, its dynamics and the expert also
import under gymnasium 0.29 (the imitation library's pin, ``benchmarks/bench_imitation.py``).
"""

from typing import Any

from cegil_gym.envs.adaptive_cruise import AdaptiveCruiseEnv
from cegil_gym.envs.flying_robot import X0_HIGH, X0_LOW, FlyingRobotEnv

__all__ = [
    "X0_HIGH",
    "X0_LOW",
    "AdaptiveCruiseEnv",
    "AdaptiveCruiseVectorEnv",
    "FlyingRobotEnv",
    "FlyingRobotVectorEnv",
]


def __getattr__(name: str) -> Any:
    if name == "FlyingRobotVectorEnv":
        from cegil_gym.envs.flying_robot_vector import FlyingRobotVectorEnv

        return FlyingRobotVectorEnv
    if name == "AdaptiveCruiseVectorEnv":
        from cegil_gym.envs.adaptive_cruise_vector import AdaptiveCruiseVectorEnv

        return AdaptiveCruiseVectorEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
