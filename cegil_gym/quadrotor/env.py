"""QuadRotor-v0: the ARCH-COMP AINNCS quadrotor ("QUAD") as a Gymnasium environment.

The input bounds are the published network's (:mod:`cegil_gym.quadrotor.peers`) with
headroom. Its closed loop (physical inputs, unclipped, as the benchmark runs it) from 10,000
uniform starts of X0 and X0's 64 corners, 5 s each with this module's RK4, used at most

    |u1| <= 15.16 N (u1 in [-6.34, 15.16]),  |u2| <= 9.09e-3 N m,  |u3| <= 2.76e-3 N m,

all at corners of X0. The env's bounds are |u1| <= 20 N (hover needs m g = 13.7 N, so
u1 = -20 is no thrust at all and below) and |u2|, |u3| <= 0.02 N m (one bound for both
torques: Jx = Jy): the network's actions lie inside them, at most 0.76, 0.45 and 0.14 of
the normalised range, so a learner can imitate or beat it without saturating.
"""

from __future__ import annotations

import numpy as np

from cegil_gym.envs.plant import Plant, PlantEnv
from cegil_gym.envs.rk4 import SinglePeriod
from cegil_gym.quadrotor.dynamics import N_SUBSTEPS, TS, casadi_period

STATE_NAMES = ("x1", "x2", "x3", "x4", "x5", "x6", "x7", "x8", "x9", "x10", "x11", "x12")
"""ARCH-COMP's names: north, east, altitude; body velocities; roll, pitch, yaw; body rates."""
ACTION_NAMES = ("a1_prev", "a2_prev", "a3_prev")

U1_MAX = 20.0
"""Bound of the thrust deviation, |u1| <= U1_MAX in N (the published network: 15.16)."""
TORQUE_MAX = 0.02
"""Bound of the roll and pitch torques, |u2|, |u3| <= TORQUE_MAX in N m (the published
network: 9.09e-3 and 2.76e-3)."""
U_MAX = np.array([U1_MAX, TORQUE_MAX, TORQUE_MAX])

X0_LOW = np.r_[np.full(6, -0.4), np.zeros(6)]
X0_HIGH = np.r_[np.full(6, 0.4), np.zeros(6)]
"""ARCH-COMP's initial set: x1..x6 in [-0.4, 0.4], attitude and body rates 0."""

ALTITUDE = 1.0
"""The altitude the benchmark's controller must reach (m)."""

# Positions within 20 m and speeds within 20 m/s: the published network's loops stay within
# 2.7 m and 2.6 m/s. Roll and pitch within 1 rad (57 deg): x7' and x9' divide by cos x8, and
# from anywhere in the box one period turns pitch by at most 0.1 s * sqrt(2.41^2 + 2^2) =
# 0.31 rad (x8' = c7 x11 - s7 x12; x12 is constant as Jx = Jy, and x11 gains at most
# 0.1 s * (0.02 / Jy + (Jz - Jx) / Jy * 2 * 2) = 0.41 rad/s), so a step ends with
# |x8| < 1.32 rad, short of the singularity at pi/2 (tests/test_quadrotor.py steps from the
# box's corners). Yaw within pi; body rates within
# 2 rad/s (the network's stay below 0.02 rad/s).
STATE_BOUND = np.r_[np.full(6, 20.0), 1.0, 1.0, np.pi, np.full(3, 2.0)]
STATE_LOW = -STATE_BOUND
STATE_HIGH = STATE_BOUND


def _reward(states: np.ndarray) -> np.ndarray:
    """-|x3 - 1| * Ts of the state at the end of a step."""
    return -np.abs(states[..., 2] - ALTITUDE) * TS


PLANT = Plant(
    state_names=STATE_NAMES,
    action_names=ACTION_NAMES,
    state_low=STATE_LOW,
    state_high=STATE_HIGH,
    x0_low=X0_LOW,
    x0_high=X0_HIGH,
    control_low=-U_MAX,
    control_high=U_MAX,
    control_name="u",
    ts=TS,
    reward=_reward,
)


class QuadRotorEnv(PlantEnv):
    """
    ## Description

    A quadrotor must climb from near the ground to the altitude 1 m and hold it: the ARCH-COMP
    AINNCS benchmark "QUAD" (Beard 2008, in the form of ClosedLoopReachability.jl's
    ``Quadrotor_full!``; :mod:`cegil_gym.quadrotor.dynamics` has the 12 equations). The
    state is x = (x1, ..., x12): north and east position x1, x2 and altitude x3 (m), the
    body-frame velocities x4, x5, x6 (m/s), roll x7, pitch x8 and yaw x9 (rad) and the body
    rates x10, x11, x12 (rad/s). The inputs are the thrust deviation from hover u1 (N) and
    the roll and pitch torques u2, u3 (N m); the yaw torque is 0. The input is held over each
    control period Ts = 0.1 s and the plant is integrated with fixed-step RK4, 10 substeps
    per period (dt = 0.01 s). ARCH-COMP's requirement, 0.94 <= x3(5) <= 1.06, is
    :func:`cegil_gym.quadrotor.requirement.quadrotor_requirement`.

    ## Action Space

    ``Box(-1, 1, (3,), float32)``: normalised inputs; the applied input is
    ``u = (20, 0.02, 0.02) * action`` (|u1| <= 20 N, |u2|, |u3| <= 0.02 N m, the published
    network's range with headroom: the module docstring). Out-of-range actions are clipped to
    the box; NaN or inf raise ``ValueError``.

    ## Observation Space

    ``Box(float64)`` of 15 numbers: the twelve states in the state box widened by its width on
    each side (the episode ends when they leave the state box: positions and velocities
    within 20, roll and pitch within 1 rad, yaw within pi, body rates within 2 rad/s), then
    the previous action (a1_prev, a2_prev, a3_prev) in [-1, 1] after clipping, as the other
    plants observe (x, u_{k-1}).

    ## Rewards

    ``-|x3 - 1| * Ts`` per step, at the state at the end of the step, so that RL algorithms
    can fine-tune a policy; :class:`cegil_gym.wrappers.STLMonitor` can replace it with the
    STL robustness of the episode.

    ## Starting State

    Uniform on ARCH-COMP's X0: x1..x6 in [-0.4, 0.4], x7..x12 = 0, previous action 0, drawn
    from ``self.np_random``. ``reset`` accepts
    ``options={"initial_state": x, "previous_action": a}``: ``x`` is any state inside the
    state box, ``a`` any action in [-1, 1]^3. A wrong shape, a non-finite value or a value
    outside the box raises ``ValueError`` naming the coordinate and the bound.

    ## Episode End

    Truncation after 50 control steps (t = 5 s, ``TimeLimit`` from the registration).
    Termination when the state leaves the state box (e.g. the quadrotor rolls or pitches past
    1 rad, on the way to the model's singularity at pitch pi/2).

    ## Info

    ``t`` (time at the end of the step, s), ``u`` (the applied input, (3,)) and
    ``substates`` ((10, 12) RK4 substates of the step, the last being the new state), so that
    a monitor sees the trace at dt = 0.01 s. ``reset``'s info holds ``t = 0`` and
    ``substates`` of shape (1, 12) with the initial state.

    ## Arguments

    ``gymnasium.make("QuadRotor-v0")``; no rendering.

    ## Version History

    * v0: initial version.
    """

    metadata = {"render_modes": [], "render_fps": 1 / TS}

    def __init__(self, render_mode: str | None = None):
        super().__init__(PLANT, SinglePeriod(casadi_period(TS, N_SUBSTEPS)), render_mode)
