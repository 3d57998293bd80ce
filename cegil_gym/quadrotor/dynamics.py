"""The ARCH-COMP AINNCS quadrotor's equations of motion, constants and RK4 period.

Beard 2008, "Quadrotor dynamics and control", in the form of ClosedLoopReachability.jl's
``Quadrotor_full!`` (the equations the JuliaReach and POLAR submissions integrate; verivital's
``dynamics.m`` has typos in x2', x4' and x5'). State: (x1, x2) inertial north/east position,
x3 altitude, (x4, x5, x6) body-frame velocities, (x7, x8, x9) roll phi, pitch theta, yaw psi,
(x10, x11, x12) body rates p, q, r. Inputs: u1 the thrust deviation from hover (N), u2 and
u3 the roll and pitch torques (N m); the yaw torque is 0. With s = sin, c = cos and
F1 = g + u1 / m:

    x1' = c8 c9 x4 + (s7 s8 c9 - c7 s9) x5 + (c7 s8 c9 + s7 s9) x6
    x2' = c8 s9 x4 + (s7 s8 s9 + c7 c9) x5 + (c7 s8 s9 - s7 c9) x6
    x3' = s8 x4 - s7 c8 x5 - c7 c8 x6
    x4' = x12 x5 - x11 x6 - g s8
    x5' = x10 x6 - x12 x4 + g s7 c8
    x6' = x11 x4 - x10 x5 + g c7 c8 - F1
    x7' = x10 + s8 (s7 x11 + c7 x12) / c8
    x8' = c7 x11 - s7 x12
    x9' = (s7 x11 + c7 x12) / c8
    x10' = (Jy - Jz) / Jx x11 x12 + u2 / Jx
    x11' = (Jz - Jx) / Jy x10 x12 + u3 / Jy
    x12' = (Jx - Jy) / Jz x10 x11

At level attitude x3'' = u1 / m: a positive u1 climbs. x7' and x9' divide by cos x8, so the
model is singular at pitch +-pi/2 (the env's state box keeps |x8| well below it).
:func:`rhs_components` takes ``cos``/``sin`` from the caller, so NumPy arrays, CasADi
symbols and JAX arrays all go through it (:mod:`cegil_gym.envs.rk4`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from cegil_gym.envs import rk4

G = 9.81
"""Gravity in m/s^2."""
M = 1.4
"""Mass in kg."""
JX = 0.054
"""Moment of inertia about the body x axis (roll), kg m^2."""
JY = 0.054
"""Moment of inertia about the body y axis (pitch), kg m^2."""
JZ = 0.104
"""Moment of inertia about the body z axis (yaw), kg m^2."""
TS = 0.1
"""Control period in seconds (zero-order hold)."""
N_SUBSTEPS = 10
"""RK4 substeps per control period in the simulator (dt = TS / N_SUBSTEPS = 0.01 s): a
period's error against ``scipy.integrate.solve_ivp`` at rtol 1e-10 stays below 1e-8 from the
state box under the published network's inputs (tests/test_quadrotor.py)."""
STATE_DIM = 12
ACTION_DIM = 3


def rhs_components(
    state: Sequence[Any],
    control: Sequence[Any],
    cos: Callable[[Any], Any] = np.cos,
    sin: Callable[[Any], Any] = np.sin,
) -> tuple[Any, ...]:
    """Time derivative of (x1, ..., x12) as twelve components.

    :param state: the twelve state components.
    :param control: (u1, u2, u3): thrust deviation in N, roll and pitch torques in N m.
    """
    _, _, _, x4, x5, x6, x7, x8, x9, x10, x11, x12 = state
    u1, u2, u3 = control
    s7, c7, s8, c8, s9, c9 = sin(x7), cos(x7), sin(x8), cos(x8), sin(x9), cos(x9)
    f1 = G + u1 / M
    turn = s7 * x11 + c7 * x12  # the body rates' share that yaws the level frame
    return (
        c8 * c9 * x4 + (s7 * s8 * c9 - c7 * s9) * x5 + (c7 * s8 * c9 + s7 * s9) * x6,
        c8 * s9 * x4 + (s7 * s8 * s9 + c7 * c9) * x5 + (c7 * s8 * s9 - s7 * c9) * x6,
        s8 * x4 - s7 * c8 * x5 - c7 * c8 * x6,
        x12 * x5 - x11 * x6 - G * s8,
        x10 * x6 - x12 * x4 + G * s7 * c8,
        x11 * x4 - x10 * x5 + G * c7 * c8 - f1,
        x10 + s8 * turn / c8,
        c7 * x11 - s7 * x12,
        turn / c8,
        (JY - JZ) / JX * x11 * x12 + u2 / JX,
        (JZ - JX) / JY * x10 * x12 + u3 / JY,
        (JX - JY) / JZ * x10 * x11,
    )


def _rhs(cos: Callable[[Any], Any], sin: Callable[[Any], Any]) -> rk4.Rhs:
    return lambda state, control: rhs_components(state, control, cos, sin)


def simulate_period(
    state: np.ndarray, control: np.ndarray, period: float = TS, n_substeps: int = N_SUBSTEPS
) -> np.ndarray:
    """Integrate one zero-order-hold period of a batch with NumPy.

    :param state: states, shape (B, 12).
    :param control: inputs (u1, u2, u3) held over the period, shape (B, 3).
    :return: the RK4 substates, shape (B, n_substeps, 12); the last is the end of the period.
    """
    return rk4.simulate_period(_rhs(np.cos, np.sin), state, control, period, n_substeps)


def casadi_period(period: float = TS, n_substeps: int = N_SUBSTEPS) -> Any:
    """The same RK4 period as a CasADi SX function ``(x (12,), u (3,)) -> substates (12, n)``."""
    import casadi as ca

    rhs = _rhs(ca.cos, ca.sin)
    return rk4.casadi_period("quadrotor_period", rhs, STATE_DIM, ACTION_DIM, period, n_substeps)


def _jax_cos(x: Any) -> Any:
    import jax.numpy as jnp

    return jnp.cos(x)


def _jax_sin(x: Any) -> Any:
    import jax.numpy as jnp

    return jnp.sin(x)


def jax_substep(period: float = TS, n_substeps: int = N_SUBSTEPS) -> Callable[[Any, Any], Any]:
    """One RK4 substep of the simulator as a JAX-traceable ``(x (12,), u (3,)) -> x (12,)``."""
    return rk4.jax_step(_rhs(_jax_cos, _jax_sin), period / n_substeps)
