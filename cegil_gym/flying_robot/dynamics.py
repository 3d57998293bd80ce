"""The flying robot's equations of motion and the fixed-step RK4 integrator.

One definition serves both the NumPy simulator (batched arrays) and the CasADi NMPC (symbolic
column vectors): :func:`rhs_components` works on a sequence of scalar-like components and
takes ``cos``/``sin`` from the caller; :mod:`cegil_gym.envs.rk4` integrates it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np

from cegil_gym.envs import rk4
from cegil_gym.errors import ProblemError

Dynamics = Literal["differential", "paper-literal"]
DYNAMICS: tuple[str, ...] = ("differential", "paper-literal")

ALPHA = 0.2
"""Angular gain of thrust u1 (MathWorks flying robot)."""
BETA = 0.2
"""Angular gain of thrust u2."""
U_MAX = 3.0
"""Bound of each thrust, |u_i| <= U_MAX."""
TS = 0.4
"""Control period in seconds (zero-order hold)."""
N_SUBSTEPS = 8
"""RK4 substeps per control period in the simulator (dt = TS / N_SUBSTEPS = 0.05 s)."""
STATE_DIM = 6
ACTION_DIM = 2


def check_dynamics(dynamics: str) -> None:
    """Raise :class:`~cegil_gym.errors.ProblemError` unless ``dynamics`` names a known model
    variant."""
    if dynamics not in DYNAMICS:
        raise ProblemError(f"unknown dynamics {dynamics!r}; expected one of {DYNAMICS}")


def rhs_components(
    state: Sequence[Any],
    thrust: Sequence[Any],
    dynamics: Dynamics = "differential",
    cos: Callable[[Any], Any] = np.cos,
    sin: Callable[[Any], Any] = np.sin,
) -> tuple[Any, ...]:
    """Time derivative of (x1, x2, theta, x1dot, x2dot, thetadot) as six components.

    ``differential``: thetaddot = ALPHA*u1 - BETA*u2 (the MathWorks model, stabilisable).
    ``paper-literal``: thetaddot = ALPHA*u1 + BETA*u2 as printed in the paper; the thrusts then
    act only through their sum and the origin is not stabilisable (Brockett's condition fails).
    """
    _, _, theta, v1, v2, omega = state
    u1, u2 = thrust
    total = u1 + u2
    turn = ALPHA * u1 - BETA * u2 if dynamics == "differential" else ALPHA * u1 + BETA * u2
    return (v1, v2, omega, total * cos(theta), total * sin(theta), turn)


def _rhs(dynamics: Dynamics, cos: Callable[[Any], Any], sin: Callable[[Any], Any]) -> rk4.Rhs:
    return lambda state, thrust: rhs_components(state, thrust, dynamics, cos, sin)


def simulate_period(
    state: np.ndarray,
    thrust: np.ndarray,
    dynamics: Dynamics = "differential",
    period: float = TS,
    n_substeps: int = N_SUBSTEPS,
) -> np.ndarray:
    """Integrate one zero-order-hold period of a batch with NumPy.

    :param state: states, shape (B, 6).
    :param thrust: thrusts held over the period, shape (B, 2).
    :return: the RK4 substates, shape (B, n_substeps, 6); the last is the end of the period.
    """
    return rk4.simulate_period(_rhs(dynamics, np.cos, np.sin), state, thrust, period, n_substeps)


def casadi_period(
    dynamics: Dynamics = "differential", period: float = TS, n_substeps: int = N_SUBSTEPS
) -> Any:
    """The same RK4 period as a CasADi SX function ``(x (6,), u (2,)) -> substates (6, n)``."""
    import casadi as ca

    rhs = _rhs(dynamics, ca.cos, ca.sin)
    return rk4.casadi_period("flying_robot_period", rhs, STATE_DIM, ACTION_DIM, period, n_substeps)


def _jax_cos(x: Any) -> Any:
    import jax.numpy as jnp

    return jnp.cos(x)


def _jax_sin(x: Any) -> Any:
    import jax.numpy as jnp

    return jnp.sin(x)


def jax_substep(
    dynamics: Dynamics = "differential", period: float = TS, n_substeps: int = N_SUBSTEPS
) -> Callable[[Any, Any], Any]:
    """One RK4 substep of the simulator as a JAX-traceable ``(x (6,), u (2,)) -> x (6,)``."""
    return rk4.jax_step(_rhs(dynamics, _jax_cos, _jax_sin), period / n_substeps)


class SinglePeriod(rk4.SinglePeriod):
    """:func:`casadi_period` for one state at a time, through CasADi's buffer API."""

    def __init__(self, dynamics: Dynamics = "differential", n_substeps: int = N_SUBSTEPS):
        super().__init__(casadi_period(dynamics, TS, n_substeps))
