"""The adaptive cruise control benchmark's equations of motion and its constants.

ARCH-COMP AINNCS "ACC", as ClosedLoopReachability.jl writes it (``models/ACC/ACC.jl``): a lead
car and an ego car on a line, each with position x, velocity v and acceleration g, where the
commanded acceleration a reaches g through a first-order lag and air drag mu v^2:

    dx/dt = v,  dv/dt = g,  dg/dt = 2 (a - g) - mu v^2,

with a_lead = -2 m/s^2 (the lead car brakes throughout) and a_ego the controller's input.
:func:`rhs_components` uses only ``+``, ``-`` and ``*``, so NumPy arrays and CasADi symbols
both go through it (:mod:`cegil_gym.envs.rk4`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from cegil_gym.envs import rk4

A_LEAD = -2.0
"""The lead car's commanded acceleration in m/s^2."""
MU = 1e-4
"""Air drag coefficient in 1/m."""
A_EGO_MIN = -3.0
"""The ego car's commanded acceleration at normalised action -1, in m/s^2."""
A_EGO_MAX = 2.0
"""The ego car's commanded acceleration at normalised action +1, in m/s^2."""
V_SET = 30.0
"""The driver's set speed in m/s (the benchmark controller's first input)."""
T_GAP = 1.4
"""The benchmark's time gap in s: the safe distance is D_DEFAULT + T_GAP * v_ego."""
D_DEFAULT = 10.0
"""The benchmark's standstill distance in m."""
TS = 0.1
"""Control period in seconds (zero-order hold)."""
N_SUBSTEPS = 10
"""RK4 substeps per control period in the simulator (dt = TS / N_SUBSTEPS = 0.01 s)."""
STATE_DIM = 6
ACTION_DIM = 1


def rhs_components(state: Sequence[Any], a_ego: Sequence[Any]) -> tuple[Any, ...]:
    """Time derivative of (x_lead, v_lead, g_lead, x_ego, v_ego, g_ego) as six components.

    :param a_ego: the one-component commanded acceleration of the ego car, in m/s^2.
    """
    _, v_lead, g_lead, _, v_ego, g_ego = state
    (a,) = a_ego
    return (
        v_lead,
        g_lead,
        2 * (A_LEAD - g_lead) - MU * v_lead * v_lead,
        v_ego,
        g_ego,
        2 * (a - g_ego) - MU * v_ego * v_ego,
    )


def simulate_period(
    state: np.ndarray, a_ego: np.ndarray, period: float = TS, n_substeps: int = N_SUBSTEPS
) -> np.ndarray:
    """Integrate one zero-order-hold period of a batch with NumPy.

    :param state: states, shape (B, 6).
    :param a_ego: commanded accelerations held over the period, shape (B, 1).
    :return: the RK4 substates, shape (B, n_substeps, 6); the last is the end of the period.
    """
    return rk4.simulate_period(rhs_components, state, a_ego, period, n_substeps)


def jax_substep(period: float = TS, n_substeps: int = N_SUBSTEPS) -> Any:
    """One RK4 substep of the simulator as a JAX-traceable ``(x (6,), a (1,)) -> x (6,)``."""
    return rk4.jax_step(rhs_components, period / n_substeps)


def casadi_period(period: float = TS, n_substeps: int = N_SUBSTEPS) -> Any:
    """The same RK4 period as a CasADi SX function ``(x (6,), a (1,)) -> substates (6, n)``."""
    return rk4.casadi_period(
        "adaptive_cruise_period", rhs_components, STATE_DIM, ACTION_DIM, period, n_substeps
    )
