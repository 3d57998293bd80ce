"""What the plants' single envs share: the boxes they check inputs against, reset, one step.

A plant is data (:class:`Plant`): state and action names, the state box, the initial set X0,
the plant input that the normalised action maps onto, the control period and the reward.
:class:`PlantEnv` steps one state by one RK4 period with it; the vectorised twin is
:class:`cegil_gym.envs.plant_vector.PlantVectorEnv`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from cegil_gym.errors import ConfigurationError, ProblemError


def check_in_box(values: Any, low: np.ndarray, high: np.ndarray, what: str, names: tuple[str, ...]):
    """Return ``values`` as a float64 array of shape (..., len(names)) inside [low, high].

    :raises ProblemError: naming the first offending coordinate and the bound it breaks.
    """
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != len(names):
        raise ProblemError(
            f"{what} must have {len(names)} components {names}, got shape {arr.shape}"
        )
    bad = ~np.isfinite(arr) | (arr < low) | (arr > high)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        coord = index[-1]
        value = arr[index]
        where = f"{what}[{', '.join(map(str, index))}] ({names[coord]}) = {value}"
        if not np.isfinite(value):
            raise ProblemError(f"{where} is not finite")
        raise ProblemError(f"{where} is outside [{low[coord]}, {high[coord]}]")
    return arr


def _frozen(values: Any) -> np.ndarray:
    arr = np.array(values, dtype=np.float64)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Plant:
    """A plant as its envs see it. Arrays are stored read-only.

    :param state_names: the state components, in order.
    :param action_names: the previous action's components, observed after the state.
    :param state_low: lower corner of the state box; leaving the box terminates an episode,
        and a reset state must lie in it.
    :param state_high: upper corner of the state box.
    :param x0_low: lower corner of the initial set X0, which ``reset`` samples uniformly.
    :param x0_high: upper corner of X0.
    :param control_low: the plant input that the normalised action -1 maps onto.
    :param control_high: the plant input of action +1 (the map is affine in between).
    :param control_name: the ``info`` key of the applied input.
    :param ts: control period in seconds (zero-order hold).
    :param reward: states (..., n) at the end of a step -> that step's reward (...).
    """

    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    state_low: np.ndarray
    state_high: np.ndarray
    x0_low: np.ndarray
    x0_high: np.ndarray
    control_low: np.ndarray
    control_high: np.ndarray
    control_name: str
    ts: float
    reward: Callable[[np.ndarray], np.ndarray]

    def __post_init__(self) -> None:
        for name in ("state_low", "state_high", "x0_low", "x0_high", "control_low", "control_high"):
            object.__setattr__(self, name, _frozen(getattr(self, name)))
        n, m = len(self.state_names), len(self.action_names)
        shapes = [a.shape for a in (self.state_low, self.state_high, self.x0_low, self.x0_high)]
        if shapes != [(n,)] * 4 or (self.control_low.shape, self.control_high.shape) != ((m,),) * 2:
            raise ProblemError(f"boxes need {n} state and {m} control components, got {shapes}")
        check_in_box(self.x0_low, self.state_low, self.state_high, "x0_low", self.state_names)
        check_in_box(self.x0_high, self.state_low, self.state_high, "x0_high", self.state_names)

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    def action_space(self) -> spaces.Box:
        """``Box(-1, 1, (m,), float32)``: the normalised action."""
        return spaces.Box(-1.0, 1.0, (self.action_dim,), dtype=np.float32)

    def observation_space(self) -> spaces.Box:
        """The state box widened by its own width on each side, then the previous action in
        [-1, 1]. An episode ends when the state leaves the state box, and the observation of
        that step, past the box, must still lie in the space (Gymnasium's contract; its env
        checker warned in runs' logs). One control period cannot carry a registered plant's
        state that far (tests); infinite bounds would draw the checker's warnings instead."""
        width = self.state_high - self.state_low
        ones = np.ones(self.action_dim)
        return spaces.Box(
            np.concatenate([self.state_low - width, -ones]),
            np.concatenate([self.state_high + width, ones]),
            dtype=np.float64,
        )

    def control(self, action: np.ndarray) -> np.ndarray:
        """The plant input of normalised actions (..., m), affinely from [-1, 1]."""
        mid = (self.control_low + self.control_high) / 2
        return mid + (self.control_high - self.control_low) / 2 * action

    def action(self, control: np.ndarray) -> np.ndarray:
        """The normalised actions (..., m) of plant inputs, the inverse of :meth:`control`."""
        mid = (self.control_low + self.control_high) / 2
        return (control - mid) / ((self.control_high - self.control_low) / 2)

    def in_state_box(self, states: np.ndarray) -> np.ndarray:
        """True where a state (..., n) lies inside the state box."""
        return ((states >= self.state_low) & (states <= self.state_high)).all(axis=-1)

    def check_action(self, action: Any, batch_shape: tuple[int, ...] = ()) -> np.ndarray:
        """Validate an action of shape ``batch_shape + (m,)`` and clip it to [-1, 1].

        Out-of-range actions are clipped (as actuators saturate); non-finite ones raise.
        """
        arr = np.asarray(action, dtype=np.float64)
        expected = (*batch_shape, self.action_dim)
        if arr.shape != expected:
            raise ValueError(f"action must have shape {expected}, got {arr.shape}")
        if not np.isfinite(arr).all():
            index = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
            raise ValueError(f"action[{', '.join(map(str, index))}] = {arr[index]} is not finite")
        return np.clip(arr, -1.0, 1.0)

    def reset_states(
        self, options: dict[str, Any] | None, rng: np.random.Generator, batch_shape: tuple[int, ...]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Initial states and previous actions from reset ``options``, else X0 uniformly.

        Shared by the single envs (``batch_shape=()``) and their vectorised twins (``(N,)``).
        """
        options = options or {}
        unknown = set(options) - {"initial_state", "previous_action"}
        if unknown:
            raise ConfigurationError(
                f"unknown reset options {sorted(unknown)}; "
                "expected 'initial_state', 'previous_action'"
            )
        if options.get("initial_state") is None:
            state = rng.uniform(self.x0_low, self.x0_high, size=(*batch_shape, self.state_dim))
        else:
            state = check_in_box(
                options["initial_state"],
                self.state_low,
                self.state_high,
                "initial_state",
                self.state_names,
            )
            state = np.broadcast_to(state, (*batch_shape, self.state_dim)).copy()
        if options.get("previous_action") is None:
            prev = np.zeros((*batch_shape, self.action_dim))
        else:
            ones = np.ones(self.action_dim)
            prev = check_in_box(
                options["previous_action"], -ones, ones, "previous_action", self.action_names
            )
            prev = np.broadcast_to(prev, (*batch_shape, self.action_dim)).copy()
        return state, prev


class PlantEnv(gym.Env[np.ndarray, np.ndarray]):
    """The body of a plant's single env: observation (x, a_prev), one RK4 period a step.

    A subclass passes its :class:`Plant` and a one-state period ``(x, u) -> substates (k, n)``
    (a :class:`cegil_gym.envs.rk4.SinglePeriod`), sets ``metadata`` and writes the manual.
    Steps record ``info`` with ``t``, the applied input under ``plant.control_name`` and the
    RK4 ``substates``; reset's ``info`` holds ``t = 0`` and the initial state as (1, n).
    """

    def __init__(
        self,
        plant: Plant,
        period: Callable[[np.ndarray, np.ndarray], np.ndarray],
        render_mode: str | None = None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigurationError(
                f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}"
            )
        self.plant = plant
        self.render_mode = render_mode
        self.action_space = plant.action_space()
        self.observation_space = plant.observation_space()
        self._period = period
        self.state = np.zeros(plant.state_dim)
        self.prev_action = np.zeros(plant.action_dim)
        self.t = 0.0

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.state, self.prev_action])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.state, self.prev_action = self.plant.reset_states(options, self.np_random, ())
        self.t = 0.0
        if self.render_mode == "human":
            self.render()
        return self._obs(), {"t": self.t, "substates": self.state[None].copy()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = self.plant.check_action(action)
        control = self.plant.control(action)
        substates = self._period(self.state, control)
        self.state = substates[-1].copy()
        self.prev_action = action
        self.t += self.plant.ts
        reward = float(self.plant.reward(self.state))
        terminated = not bool(self.plant.in_state_box(self.state))
        if self.render_mode == "human":
            self.render()
        info = {"t": self.t, self.plant.control_name: control, "substates": substates}
        return self._obs(), reward, terminated, False, info
