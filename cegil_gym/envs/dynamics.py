"""The flying robot's equations of motion and the fixed-step RK4 integrator.

One definition serves both the NumPy simulator (batched arrays) and the CasADi NMPC (symbolic
column vectors): :func:`rhs_components` works on a sequence of scalar-like components and
takes ``cos``/``sin`` from the caller, and :func:`rk4_step` only uses ``+`` and ``*``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np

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
    """Raise ``ValueError`` unless ``dynamics`` names a known model variant."""
    if dynamics not in DYNAMICS:
        raise ValueError(f"unknown dynamics {dynamics!r}; expected one of {DYNAMICS}")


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


def rk4_step(f: Callable[[Any, Any], Any], x: Any, u: Any, h: float) -> Any:
    """One classical Runge-Kutta step of size ``h`` of dx/dt = f(x, u) with ``u`` held."""
    k1 = f(x, u)
    k2 = f(x + (h / 2) * k1, u)
    k3 = f(x + (h / 2) * k2, u)
    k4 = f(x + h * k3, u)
    return x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)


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

    # Component-major (6, B) rows are contiguous, which makes each RK4 stage a few fast ufuncs.
    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.stack(rhs_components(x, u, dynamics))

    h = period / n_substeps
    x, u = np.ascontiguousarray(state.T), np.ascontiguousarray(thrust.T)
    out = np.empty((n_substeps, *x.shape))
    for i in range(n_substeps):
        x = rk4_step(f, x, u, h)
        out[i] = x
    return out.transpose(2, 0, 1)


def casadi_period(
    dynamics: Dynamics = "differential", period: float = TS, n_substeps: int = N_SUBSTEPS
) -> Any:
    """The same RK4 period as a CasADi SX function ``(x (6,), u (2,)) -> substates (6, n)``.

    Used by the single env (one state costs ~40 us this way against ~0.7 ms through NumPy's
    per-call overhead) and by the NMPC, whose NLP needs the dynamics symbolically.
    """
    import casadi as ca

    x0, u = ca.SX.sym("x", STATE_DIM), ca.SX.sym("u", ACTION_DIM)

    def f(x: Any, uu: Any) -> Any:
        return ca.vertcat(
            *rhs_components(ca.vertsplit(x), ca.vertsplit(uu), dynamics, ca.cos, ca.sin)
        )

    h = period / n_substeps
    x, subs = x0, []
    for _ in range(n_substeps):
        x = rk4_step(f, x, u, h)
        subs.append(x)
    return ca.Function(
        "flying_robot_period", [x0, u], [ca.horzcat(*subs)], ["x", "u"], ["substates"]
    )


class SinglePeriod:
    """Fast evaluation of :func:`casadi_period` for one state, through CasADi's buffer API.

    The buffer API evaluates the generated SX function on NumPy memory with no conversion:
    about 3 us per period against about 40 us through ``Function.__call__``.
    """

    def __init__(self, dynamics: Dynamics = "differential", n_substeps: int = N_SUBSTEPS):
        self._function = casadi_period(dynamics, TS, n_substeps)
        self._x = np.zeros(STATE_DIM)
        self._u = np.zeros(ACTION_DIM)
        # CasADi writes the (6, n) column-major result, i.e. (n, 6) row-major.
        self._out = np.zeros((n_substeps, STATE_DIM))
        self._buffer, self._evaluate = self._function.buffer()
        self._buffer.set_arg(0, memoryview(self._x))
        self._buffer.set_arg(1, memoryview(self._u))
        self._buffer.set_res(0, memoryview(self._out))

    def __call__(self, state: np.ndarray, thrust: np.ndarray) -> np.ndarray:
        """Substates (n_substeps, 6) of one period from ``state`` (6,) under ``thrust`` (2,)."""
        self._x[:] = state
        self._u[:] = thrust
        self._evaluate()
        return self._out.copy()
