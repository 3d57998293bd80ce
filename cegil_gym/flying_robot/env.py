"""FlyingRobot-v0: the paper's flying robot (Section V) as a Gymnasium environment."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from cegil_gym.envs.plant import Plant, PlantEnv
from cegil_gym.flying_robot.dynamics import (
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


def _reward(states: np.ndarray) -> np.ndarray:
    """-||x|| * Ts of the state at the end of a step."""
    return -np.linalg.norm(states, axis=-1) * TS


PLANT = Plant(
    state_names=STATE_NAMES,
    action_names=OBS_NAMES[STATE_DIM:],
    state_low=np.full(STATE_DIM, -STATE_BOUND),
    state_high=np.full(STATE_DIM, STATE_BOUND),
    x0_low=X0_LOW,
    x0_high=X0_HIGH,
    control_low=np.full(ACTION_DIM, -U_MAX),
    control_high=np.full(ACTION_DIM, U_MAX),
    control_name="thrust",
    ts=TS,
    reward=_reward,
)


class FlyingRobotEnv(PlantEnv):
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

    ``Box(float64)`` of 8 numbers: the six states, in [-60, 60] (the episode ends when one
    leaves [-20, 20], and that step's observation lies past it), then the previous action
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
    Termination when the state leaves the state box (|x_i| > 20).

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
        super().__init__(PLANT, SinglePeriod(dynamics, N_SUBSTEPS), render_mode)
        self.dynamics = dynamics
        self._renderer: Any = None

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn(
                'render() called without a render_mode; use gymnasium.make("FlyingRobot-v0", '
                'render_mode="rgb_array")'
            )
            return None
        if self._renderer is None:
            from cegil_gym.flying_robot.rendering import RobotRenderer

            self._renderer = RobotRenderer(self.render_mode, self.metadata["render_fps"])
        return self._renderer.draw(self.state, U_MAX * self.prev_action)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
