"""The vectorised twin of FlyingRobot-v0: N robots stepped at once with NumPy."""

from __future__ import annotations

from functools import partial
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode

from cegil_gym.envs.plant_vector import PlantVectorEnv
from cegil_gym.flying_robot.dynamics import TS, U_MAX, Dynamics, check_dynamics, simulate_period
from cegil_gym.flying_robot.env import PLANT


class FlyingRobotVectorEnv(PlantVectorEnv):
    """N independent FlyingRobot-v0 robots, batch dimension first, one NumPy RK4 for all.

    Made by ``gymnasium.make_vec("FlyingRobot-v0", num_envs=N,
    vectorization_mode="vector_entry_point")``. The dynamics, spaces, rewards and episode ends
    are those of :class:`~cegil_gym.flying_robot.env.FlyingRobotEnv`, and a trajectory equals
    the single env's to rounding (the same RK4 evaluated by NumPy instead of CasADi).

    Reset options (``initial_state`` (N, 6) or (6,), ``previous_action`` (N, 2) or (2,),
    ``reset_mask`` (N,)) and autoreset (``AutoresetMode.NEXT_STEP`` by default, or
    ``DISABLED``) are those of :class:`~cegil_gym.envs.plant_vector.PlantVectorEnv`.
    ``info`` holds ``t`` (N,), ``thrust`` (N, 2) and ``substates`` (N, 8, 6), each with its
    Gymnasium ``_key`` mask.
    """

    metadata = {
        "render_modes": ["rgb_array"],
        "render_fps": 1 / TS,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int = 38,
        dynamics: Dynamics = "differential",
        render_mode: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
    ):
        check_dynamics(dynamics)
        super().__init__(
            PLANT,
            partial(simulate_period, dynamics=dynamics),
            num_envs,
            max_episode_steps,
            render_mode,
            autoreset_mode,
        )
        self.dynamics = dynamics
        self._renderer: Any = None

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One (H, W, 3) uint8 frame per env in ``"rgb_array"`` mode."""
        if self.render_mode is None:
            return None
        if self._renderer is None:
            from cegil_gym.flying_robot.rendering import RobotRenderer

            self._renderer = RobotRenderer("rgb_array", self.metadata["render_fps"])
        return tuple(
            self._renderer.draw(s, U_MAX * a)
            for s, a in zip(self.state, self.prev_action, strict=True)
        )

    def close_extras(self, **kwargs: Any) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
