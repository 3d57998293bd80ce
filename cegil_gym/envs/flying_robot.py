"""FlyingRobot-v0: the paper's flying robot (Section V) as a Gymnasium environment."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from cegil_gym.envs.dynamics import (
    ACTION_DIM,
    N_SUBSTEPS,
    STATE_DIM,
    TS,
    U_MAX,
    Dynamics,
    SinglePeriod,
    check_dynamics,
)

STATE_NAMES = ("x1", "x2", "theta", "x1dot", "x2dot", "thetadot")
OBS_NAMES = (*STATE_NAMES, "a1_prev", "a2_prev")

STATE_BOUND = 20.0
"""Half-width of the state box. Every state outside it has ||x|| > 20, beyond any overshoot
threshold of interest (the paper's s_ov = 15), so ending the episode there loses no verdict."""

X0_LOW = np.array([3.8, 3.8, -2.5, -1.6, -1.6, -0.8])
X0_HIGH = np.array([3.8, 3.8, 2.5, 1.6, 1.6, 0.8])
"""The initial set X0 of the paper (Section V); x1 and x2 are fixed at 3.8."""

OBS_HIGH = np.concatenate([np.full(STATE_DIM, STATE_BOUND), np.ones(ACTION_DIM)])
OBS_LOW = -OBS_HIGH


def check_in_box(values: Any, low: np.ndarray, high: np.ndarray, what: str, names: tuple[str, ...]):
    """Return ``values`` as a float64 array of shape (..., len(names)) inside [low, high].

    :raises ValueError: naming the first offending coordinate and the bound it breaks.
    """
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != len(names):
        raise ValueError(f"{what} must have {len(names)} components {names}, got shape {arr.shape}")
    bad = ~np.isfinite(arr) | (arr < low) | (arr > high)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        coord = index[-1]
        value = arr[index]
        where = f"{what}[{', '.join(map(str, index))}] ({names[coord]}) = {value}"
        if not np.isfinite(value):
            raise ValueError(f"{where} is not finite")
        raise ValueError(f"{where} is outside [{low[coord]}, {high[coord]}]")
    return arr


def check_action(action: Any, batch_shape: tuple[int, ...] = ()) -> np.ndarray:
    """Validate an action of shape ``batch_shape + (2,)`` and clip it to [-1, 1].

    Out-of-range actions are clipped (as the thrusters saturate); non-finite ones raise.
    """
    arr = np.asarray(action, dtype=np.float64)
    expected = (*batch_shape, ACTION_DIM)
    if arr.shape != expected:
        raise ValueError(f"action must have shape {expected}, got {arr.shape}")
    if not np.isfinite(arr).all():
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise ValueError(f"action[{', '.join(map(str, index))}] = {arr[index]} is not finite")
    return np.clip(arr, -1.0, 1.0)


def in_state_box(states: np.ndarray) -> np.ndarray:
    """True where a state (..., 6) lies inside the state box."""
    return (np.abs(states) <= STATE_BOUND).all(axis=-1)


def reset_states(
    options: dict[str, Any] | None, rng: np.random.Generator, batch_shape: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Initial states and previous actions from reset ``options``, else X0 uniformly.

    Shared by the single env (``batch_shape=()``) and its vectorised twin (``(N,)``).
    """
    options = options or {}
    unknown = set(options) - {"initial_state", "previous_action"}
    if unknown:
        raise ValueError(
            f"unknown reset options {sorted(unknown)}; expected 'initial_state', 'previous_action'"
        )
    if options.get("initial_state") is None:
        state = rng.uniform(X0_LOW, X0_HIGH, size=(*batch_shape, STATE_DIM))
    else:
        state = check_in_box(
            options["initial_state"],
            OBS_LOW[:STATE_DIM],
            OBS_HIGH[:STATE_DIM],
            "initial_state",
            STATE_NAMES,
        )
        state = np.broadcast_to(state, (*batch_shape, STATE_DIM)).copy()
    if options.get("previous_action") is None:
        prev = np.zeros((*batch_shape, ACTION_DIM))
    else:
        prev = check_in_box(
            options["previous_action"],
            OBS_LOW[STATE_DIM:],
            OBS_HIGH[STATE_DIM:],
            "previous_action",
            OBS_NAMES[STATE_DIM:],
        )
        prev = np.broadcast_to(prev, (*batch_shape, ACTION_DIM)).copy()
    return state, prev


class FlyingRobotEnv(gym.Env[np.ndarray, np.ndarray]):
    """
    ## Description

    A planar robot with two thrusters must be driven from the initial set X0 to the origin and
    kept there: the case study of Dang et al., "Counter-Example Guided Imitation Learning of
    Feedback Controllers from Temporal Logic Specifications" (Section V), after the MathWorks
    example "Imitate Nonlinear MPC Controller for Flying Robot". The state is
    x = (x1, x2, theta, x1dot, x2dot, thetadot) and the dynamics are

        x1ddot = (u1 + u2) cos(theta),  x2ddot = (u1 + u2) sin(theta),
        thetaddot = alpha u1 - beta u2,  alpha = beta = 0.2.

    The thrust is held over each control period Ts = 0.4 s and the plant is integrated with
    fixed-step RK4, 8 substeps per period (dt = 0.05 s).

    ## Action Space

    ``Box(-1, 1, (2,), float32)``: normalised thrusts; the applied thrust is ``3 * action``
    (|u_i| <= 3). Out-of-range actions are clipped to the box; NaN or inf raise ``ValueError``.

    ## Observation Space

    ``Box(float64)`` of 8 numbers: the six states, each in [-20, 20], then the previous action
    (a1_prev, a2_prev) in [-1, 1] after clipping. The previous action is observed because the
    expert's rate penalty and the paper's network both use u_{k-1}.

    ## Rewards

    ``-||x|| * Ts`` per step, x the state at the end of the step, so that RL algorithms can
    fine-tune a policy; :class:`cegil_gym.wrappers.STLMonitor` can replace it with the STL
    robustness of the episode.

    ## Starting State

    Uniform on X0: x1 = x2 = 3.8, theta in [-2.5, 2.5], x1dot, x2dot in [-1.6, 1.6],
    thetadot in [-0.8, 0.8], previous action 0, drawn from ``self.np_random``. ``reset`` accepts
    ``options={"initial_state": x, "previous_action": a}``: ``x`` is any state inside the state
    box (not only X0: the CEGIL trainer replays the expert from states on counter-example
    traces), ``a`` any action in [-1, 1]^2. A wrong shape, a non-finite value or a value outside
    the box raises ``ValueError`` naming the coordinate and the bound.

    ## Episode End

    Truncation after 38 control steps (t = 15.2 s, ``TimeLimit`` from the registration).
    Termination when the state leaves the state box (|x_i| > 20; the observation then lies
    outside the observation space, as it does in CartPole).

    ## Info

    ``t`` (time at the end of the step, s), ``thrust`` (the applied thrust, (2,)) and
    ``substates`` ((8, 6) RK4 substates of the step, the last being the new state), so that a
    monitor sees the trace at dt = 0.05 s. ``reset``'s info holds ``t = 0`` and
    ``substates`` of shape (1, 6) with the initial state.

    ## Arguments

    ``gymnasium.make("FlyingRobot-v0", dynamics="differential", render_mode=None)``

    * ``dynamics``: ``"differential"`` (default, thetaddot = alpha u1 - beta u2) or
      ``"paper-literal"`` (thetaddot = alpha u1 + beta u2, as printed in the paper). Warning:
      with the plus sign both thrusts act only through their sum, the plant has effectively one
      input and is not stabilisable at the origin (Brockett's condition fails); an NMPC from X0
      ends at ||x|| between 2 and 16. It is kept to reproduce that finding.
    * ``render_mode``: ``"rgb_array"`` (headless frames) or ``"human"`` (a pygame window);
      pygame is imported on the first render (``pip install "cegil-gym[render]"``).

    ## Version History

    * v0: initial version.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 1 / TS}

    def __init__(self, dynamics: Dynamics = "differential", render_mode: str | None = None):
        check_dynamics(dynamics)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}"
            )
        self.dynamics = dynamics
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)
        self.observation_space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float64)
        self._period = SinglePeriod(dynamics, N_SUBSTEPS)
        self.state = np.zeros(STATE_DIM)
        self.prev_action = np.zeros(ACTION_DIM)
        self.t = 0.0
        self._renderer: Any = None

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.state, self.prev_action])

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.state, self.prev_action = reset_states(options, self.np_random, ())
        self.t = 0.0
        if self.render_mode == "human":
            self.render()
        return self._obs(), {"t": self.t, "substates": self.state[None].copy()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = check_action(action)
        thrust = U_MAX * action
        substates = self._period(self.state, thrust)
        self.state = substates[-1].copy()
        self.prev_action = action
        self.t += TS
        reward = -float(np.linalg.norm(self.state)) * TS
        terminated = not bool(in_state_box(self.state))
        if self.render_mode == "human":
            self.render()
        info = {"t": self.t, "thrust": thrust, "substates": substates}
        return self._obs(), reward, terminated, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn(
                'render() called without a render_mode; use gymnasium.make("FlyingRobot-v0", '
                'render_mode="rgb_array")'
            )
            return None
        if self._renderer is None:
            from cegil_gym.envs.rendering import RobotRenderer

            self._renderer = RobotRenderer(self.render_mode, self.metadata["render_fps"])
        return self._renderer.draw(self.state, U_MAX * self.prev_action)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
