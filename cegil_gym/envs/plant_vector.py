"""The body of the plants' vectorised envs: N copies stepped at once by one NumPy RK4."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from cegil_gym.envs.plant import Plant
from cegil_gym.errors import ConfigurationError


class PlantVectorEnv(VectorEnv):
    """N independent copies of a plant's single env, batch dimension first.

    The spaces, rewards and episode ends are those of the single env
    (:class:`cegil_gym.envs.plant.PlantEnv`). A subclass passes its :class:`Plant` and a
    batched period ``(x (N, n), u (N, m)) -> substates (N, k, n)`` and sets ``metadata``.

    Reset options (all optional):

    * ``initial_state``: (N, n) per-env initial states (or (n,) for all), any state inside the
      state box; otherwise X0 is sampled uniformly from ``self.np_random``;
    * ``previous_action``: (N, m) or (m,);
    * ``reset_mask``: (N,) bool, reset only these envs (the others keep their state); the
      returned observation holds every env, ``initial_state`` rows are taken where the mask is
      True.

    Autoreset (Gymnasium 1.x ``AutoresetMode.NEXT_STEP``, the default): an env that terminated
    or was truncated at step k is reset at step k+1, whose action for it is ignored; that step
    returns its new initial observation with reward 0 and ``terminated = truncated = False``,
    and its rows of the applied input and ``substates`` in ``info`` are masked out
    (``info["_substates"]`` is False there). The new initial state is drawn from X0. Pass
    ``autoreset_mode=AutoresetMode.DISABLED`` to step done envs on until you reset them
    yourself (their flags stay True), which is what fixed-horizon batched rollouts want.

    ``info`` holds ``t`` (N,), the applied input (N, m) under ``plant.control_name`` and
    ``substates`` (N, k, n), each with its Gymnasium ``_key`` mask.
    """

    def __init__(
        self,
        plant: Plant,
        simulate: Callable[[np.ndarray, np.ndarray], np.ndarray],
        num_envs: int,
        max_episode_steps: int,
        render_mode: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigurationError(
                f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}"
            )
        if num_envs < 1:
            raise ConfigurationError(f"num_envs must be >= 1, got {num_envs}")
        autoreset_mode = AutoresetMode(autoreset_mode)
        if autoreset_mode == AutoresetMode.SAME_STEP:
            raise ConfigurationError(
                "autoreset_mode SAME_STEP is not supported; use NEXT_STEP or DISABLED"
            )
        self.metadata = {**self.metadata, "autoreset_mode": autoreset_mode}
        self.plant = plant
        self._simulate = simulate
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps
        self.render_mode = render_mode
        self.single_action_space = plant.action_space()
        self.single_observation_space = plant.observation_space()
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.state = np.zeros((num_envs, plant.state_dim))
        self.prev_action = np.zeros((num_envs, plant.action_dim))
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.prev_done = np.zeros(num_envs, dtype=bool)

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
        state, prev = self.plant.reset_states(options, self.np_random, (self.num_envs,))
        self.state[mask], self.prev_action[mask] = state[mask], prev[mask]
        self.steps[mask] = 0
        self.prev_done[mask] = False
        info = {
            "t": self.steps * self.plant.ts,
            "_t": np.ones(self.num_envs, bool),
            "substates": self.state[:, None].copy(),
            "_substates": mask,
        }
        return self._obs(), info

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = self.plant.check_action(actions, (self.num_envs,))
        control = self.plant.control(actions)
        substates = self._simulate(self.state, control)
        self.state = substates[:, -1].copy()
        self.prev_action = actions
        self.steps += 1
        reward = self.plant.reward(self.state)
        terminated = ~self.plant.in_state_box(self.state)
        truncated = self.steps >= self.max_episode_steps

        stepped = np.ones(self.num_envs, bool)
        if self.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP and self.prev_done.any():
            done = self.prev_done
            state, prev = self.plant.reset_states(None, self.np_random, (int(done.sum()),))
            self.state[done], self.prev_action[done] = state, prev
            self.steps[done] = 0
            reward[done], terminated[done], truncated[done] = 0.0, False, False
            stepped = ~done
        self.prev_done = terminated | truncated
        info = {
            "t": self.steps * self.plant.ts,
            "_t": np.ones(self.num_envs, bool),
            self.plant.control_name: control,
            f"_{self.plant.control_name}": stepped,
            "substates": substates,
            "_substates": stepped,
        }
        return self._obs(), reward, terminated, truncated, info


class SimplePlantVectorEnv(PlantVectorEnv):
    """The vectorised twin of a plant whose envs take no keyword arguments of their own (the
    ACC's, the quadrotor's): a subclass sets ``metadata``, :attr:`PLANT`, :attr:`EPISODE_STEPS`
    and :meth:`simulate` (``staticmethod(simulate_period)``), and writes the manual."""

    PLANT: ClassVar[Plant]
    """The plant's description."""
    EPISODE_STEPS: ClassVar[int]
    """The default ``max_episode_steps`` (the registration's, which ``make_vec`` passes)."""

    @staticmethod
    def simulate(state: np.ndarray, control: np.ndarray) -> np.ndarray:
        """The batched period ``(x (N, n), u (N, m)) -> substates (N, k, n)``."""
        raise NotImplementedError

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
    ):
        steps = self.EPISODE_STEPS if max_episode_steps is None else max_episode_steps
        super().__init__(self.PLANT, self.simulate, num_envs, steps, render_mode, autoreset_mode)
