"""The vectorised twin of FlyingRobot-v0: N robots stepped at once with NumPy."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from cegil_gym.envs.dynamics import (
    ACTION_DIM,
    N_SUBSTEPS,
    STATE_DIM,
    TS,
    U_MAX,
    Dynamics,
    check_dynamics,
    simulate_period,
)
from cegil_gym.envs.flying_robot import (
    OBS_HIGH,
    OBS_LOW,
    check_action,
    in_state_box,
    reset_states,
)


class FlyingRobotVectorEnv(VectorEnv):
    """N independent FlyingRobot-v0 robots, batch dimension first, one NumPy RK4 for all.

    Made by ``gymnasium.make_vec("FlyingRobot-v0", num_envs=N,
    vectorization_mode="vector_entry_point")``. The dynamics, spaces, rewards and episode ends
    are those of :class:`~cegil_gym.envs.flying_robot.FlyingRobotEnv`, and a trajectory equals
    the single env's to rounding (the same RK4 evaluated by NumPy instead of CasADi).

    Reset options (all optional):

    * ``initial_state``: (N, 6) per-env initial states (or (6,) for all), any state inside the
      state box; otherwise X0 is sampled uniformly from ``self.np_random``;
    * ``previous_action``: (N, 2) or (2,);
    * ``reset_mask``: (N,) bool, reset only these envs (the others keep their state); the
      returned observation holds every env, ``initial_state`` rows are taken where the mask is
      True.

    Autoreset (Gymnasium 1.x ``AutoresetMode.NEXT_STEP``, the default): an env that terminated
    or was truncated at step k is reset at step k+1, whose action for it is ignored; that step
    returns its new initial observation with reward 0 and ``terminated = truncated = False``,
    and its rows of ``thrust``/``substates`` in ``info`` are masked out (``info["_substates"]``
    is False there). The new initial state is drawn from X0. Pass
    ``autoreset_mode=AutoresetMode.DISABLED`` to step done envs on until you reset them
    yourself (their flags stay True), which is what fixed-horizon batched rollouts want.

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
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        autoreset_mode = AutoresetMode(autoreset_mode)
        if autoreset_mode == AutoresetMode.SAME_STEP:
            raise ValueError("autoreset_mode SAME_STEP is not supported; use NEXT_STEP or DISABLED")
        self.metadata = {**self.metadata, "autoreset_mode": autoreset_mode}
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps
        self.dynamics = dynamics
        self.render_mode = render_mode
        self.single_action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)
        self.single_observation_space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float64)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.state = np.zeros((num_envs, STATE_DIM))
        self.prev_action = np.zeros((num_envs, ACTION_DIM))
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.prev_done = np.zeros(num_envs, dtype=bool)
        self._renderer: Any = None

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.state, self.prev_action], axis=1)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        mask = np.ones(self.num_envs, bool) if mask is None else np.asarray(mask, dtype=bool)
        if mask.shape != (self.num_envs,):
            raise ValueError(f"reset_mask must have shape ({self.num_envs},), got {mask.shape}")
        state, prev = reset_states(options, self.np_random, (self.num_envs,))
        self.state[mask], self.prev_action[mask] = state[mask], prev[mask]
        self.steps[mask] = 0
        self.prev_done[mask] = False
        info = {
            "t": self.steps * TS,
            "_t": np.ones(self.num_envs, bool),
            "substates": self.state[:, None].copy(),
            "_substates": mask,
        }
        return self._obs(), info

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = check_action(actions, (self.num_envs,))
        thrust = U_MAX * actions
        substates = simulate_period(self.state, thrust, self.dynamics, TS, N_SUBSTEPS)
        self.state = substates[:, -1].copy()
        self.prev_action = actions
        self.steps += 1
        reward = -np.linalg.norm(self.state, axis=1) * TS
        terminated = ~in_state_box(self.state)
        truncated = self.steps >= self.max_episode_steps

        stepped = np.ones(self.num_envs, bool)
        if self.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP and self.prev_done.any():
            done = self.prev_done
            state, prev = reset_states(None, self.np_random, (int(done.sum()),))
            self.state[done], self.prev_action[done] = state, prev
            self.steps[done] = 0
            reward[done], terminated[done], truncated[done] = 0.0, False, False
            stepped = ~done
        self.prev_done = terminated | truncated
        info = {
            "t": self.steps * TS,
            "_t": np.ones(self.num_envs, bool),
            "thrust": thrust,
            "_thrust": stepped,
            "substates": substates,
            "_substates": stepped,
        }
        return self._obs(), reward, terminated, truncated, info

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One (H, W, 3) uint8 frame per env in ``"rgb_array"`` mode."""
        if self.render_mode is None:
            return None
        if self._renderer is None:
            from cegil_gym.envs.rendering import RobotRenderer

            self._renderer = RobotRenderer("rgb_array", self.metadata["render_fps"])
        return tuple(
            self._renderer.draw(s, U_MAX * a)
            for s, a in zip(self.state, self.prev_action, strict=True)
        )

    def close_extras(self, **kwargs: Any) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
