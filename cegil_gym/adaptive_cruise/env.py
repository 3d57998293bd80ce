"""AdaptiveCruise-v0: the ARCH-COMP AINNCS adaptive cruise control benchmark as a Gymnasium env."""

from __future__ import annotations

import numpy as np

from cegil_gym.adaptive_cruise.dynamics import (
    A_EGO_MAX,
    A_EGO_MIN,
    D_DEFAULT,
    N_SUBSTEPS,
    STATE_DIM,
    T_GAP,
    TS,
    V_SET,
    casadi_period,
)
from cegil_gym.envs.plant import Plant, PlantEnv
from cegil_gym.envs.rk4 import SinglePeriod

STATE_NAMES = ("x_lead", "v_lead", "g_lead", "x_ego", "v_ego", "g_ego")
OBS_NAMES = (*STATE_NAMES, "a_prev")

X0_LOW = np.array([90.0, 22.0, 0.0, 10.0, 22.0, 0.0])
X0_HIGH = np.array([110.0, 32.2, 0.0, 11.0, 32.0, 0.0])
"""The training initial set: the published one widened to speeds from 22 m/s, so that the
learner sees closing speeds up to 10 m/s (the published set has the lead 2 m/s faster)."""

PUBLISHED_X0_LOW = np.array([90.0, 32.0, 0.0, 10.0, 30.0, 0.0])
PUBLISHED_X0_HIGH = np.array([110.0, 32.2, 0.0, 11.0, 30.2, 0.0])
"""The initial set of ARCH-COMP AINNCS (and ClosedLoopReachability.jl)."""

# One 5 s episode from the training X0 under any input in [-3, 2] stays well inside: the lag
# keeps g in [-3.2, 2] (its target a - mu v^2 / 2), so v_ego >= 22 - 3.2 * 5 > 0,
# v <= 32.2 + 2 * 5 < 60 and positions stay in [10, 300]. Velocities are kept >= 0 because the
# model has no reverse gear (its drag -mu v^2 would push a reversing car backwards) and
# because the requirement's time-gap term -t_gap * v_ego is monotone in t_gap only for
# v_ego >= 0. Positions up to 1000 m let episodes restarted from states on a trace go on.
STATE_LOW = np.array([0.0, 0.0, -5.0, 0.0, 0.0, -5.0])
STATE_HIGH = np.array([1000.0, 60.0, 5.0, 1000.0, 60.0, 5.0])


def _reward(states: np.ndarray) -> np.ndarray:
    """-(|v_ego - v_set| + the shortfall of the safe distance) * Ts at the end of a step."""
    d_rel, v_ego = states[..., 0] - states[..., 3], states[..., 4]
    shortfall = np.maximum(D_DEFAULT + T_GAP * v_ego - d_rel, 0.0)
    return -(np.abs(v_ego - V_SET) + shortfall) * TS


PLANT = Plant(
    state_names=STATE_NAMES,
    action_names=OBS_NAMES[STATE_DIM:],
    state_low=STATE_LOW,
    state_high=STATE_HIGH,
    x0_low=X0_LOW,
    x0_high=X0_HIGH,
    control_low=np.array([A_EGO_MIN]),
    control_high=np.array([A_EGO_MAX]),
    control_name="a_ego",
    ts=TS,
    reward=_reward,
)


class AdaptiveCruiseEnv(PlantEnv):
    """
    ## Description

    The ego car of an adaptive cruise control follows a lead car that brakes: the ARCH-COMP
    AINNCS benchmark "ACC" as ClosedLoopReachability.jl models it (``models/ACC/ACC.jl``), the
    second case study of cegil-gym. The state is
    x = (x_lead, v_lead, g_lead, x_ego, v_ego, g_ego) (positions in m, velocities in m/s,
    accelerations in m/s^2) and each car follows

        dx/dt = v,  dv/dt = g,  dg/dt = 2 (a - g) - mu v^2,  mu = 1e-4,

    with a_lead = -2 and a_ego the input. The input is held over each control period
    Ts = 0.1 s and the plant is integrated with fixed-step RK4, 10 substeps per period
    (dt = 0.01 s). The ego car must keep the safe distance
    x_lead - x_ego >= D_default + T_gap v_ego (10 m and 1.4 s in the benchmark) for 5 s while
    it tracks the set speed 30 m/s
    (:func:`cegil_gym.adaptive_cruise.requirement.adaptive_cruise_requirement`).

    ## Action Space

    ``Box(-1, 1, (1,), float32)``: the normalised commanded acceleration; the applied one is
    ``a_ego = -0.5 + 2.5 * action`` in [-3, 2] m/s^2. Out-of-range actions are clipped to the
    box; NaN or inf raise ``ValueError``.

    ## Observation Space

    ``Box(float64)`` of 7 numbers: the six states in the state box widened by its width on
    each side (the episode ends when they leave the state box: positions in [0, 1000],
    velocities in [0, 60], accelerations in [-5, 5]), then the previous action
    a_prev in [-1, 1] after clipping, as the flying robot observes (x, u_{k-1}).

    ## Rewards

    ``-(|v_ego - 30| + max(0, 10 + 1.4 v_ego - (x_lead - x_ego))) * Ts`` per step, at the state
    at the end of the step: speed tracking plus the shortfall of the safe distance, so that RL
    algorithms can fine-tune a policy; :class:`cegil_gym.wrappers.STLMonitor` can replace it
    with the STL robustness of the episode.

    ## Starting State

    Uniform on the training X0: x_lead in [90, 110], v_lead in [22, 32.2], x_ego in [10, 11],
    v_ego in [22, 32], g_lead = g_ego = 0, previous action 0, drawn from ``self.np_random``
    (the published set, v_lead in [32, 32.2] and v_ego in [30, 30.2], is ``PUBLISHED_X0_LOW``
    / ``PUBLISHED_X0_HIGH``). ``reset`` accepts
    ``options={"initial_state": x, "previous_action": a}``: ``x`` is any state inside the state
    box, ``a`` any action in [-1, 1]. A wrong shape, a non-finite value or a value outside the
    box raises ``ValueError`` naming the coordinate and the bound.

    ## Episode End

    Truncation after 50 control steps (t = 5 s, ``TimeLimit`` from the registration).
    Termination when the state leaves the state box (a car reversing, or past 1000 m). From
    the training X0 no input leaves the box within an episode.

    ## Info

    ``t`` (time at the end of the step, s), ``a_ego`` (the applied acceleration, (1,)) and
    ``substates`` ((10, 6) RK4 substates of the step, the last being the new state), so that a
    monitor sees the trace at dt = 0.01 s. ``reset``'s info holds ``t = 0`` and ``substates``
    of shape (1, 6) with the initial state.

    ## Arguments

    ``gymnasium.make("AdaptiveCruise-v0")``; no rendering.

    ## Version History

    * v0: initial version.
    """

    metadata = {"render_modes": [], "render_fps": 1 / TS}

    def __init__(self, render_mode: str | None = None):
        super().__init__(PLANT, SinglePeriod(casadi_period(TS, N_SUBSTEPS)), render_mode)
