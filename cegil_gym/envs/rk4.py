"""Fixed-step RK4 over one zero-order-hold control period, shared by every plant.

A plant gives its right-hand side once, as ``rhs(state, control)`` over sequences of
scalar-like components, using only operations that both NumPy arrays and CasADi symbols
support (or taking its functions from the caller, as the flying robot's ``cos``/``sin``). The
same definition then drives the batched NumPy simulator (:func:`simulate_period`), the CasADi
function of the NMPC and the single env (:func:`casadi_period`, :class:`SinglePeriod`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

Rhs = Callable[[Sequence[Any], Sequence[Any]], Sequence[Any]]
"""(state components, control components) -> the components of d state / dt."""


def rk4_step(f: Callable[[Any, Any], Any], x: Any, u: Any, h: float) -> Any:
    """One classical Runge-Kutta step of size ``h`` of dx/dt = f(x, u) with ``u`` held."""
    k1 = f(x, u)
    k2 = f(x + (h / 2) * k1, u)
    k3 = f(x + (h / 2) * k2, u)
    k4 = f(x + h * k3, u)
    return x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)


def simulate_period(
    rhs: Rhs, state: np.ndarray, control: np.ndarray, period: float, n_substeps: int
) -> np.ndarray:
    """Integrate one zero-order-hold period of a batch with NumPy.

    :param rhs: the plant's right-hand side over components.
    :param state: states, shape (B, n).
    :param control: controls held over the period, shape (B, m).
    :return: the RK4 substates, shape (B, n_substeps, n); the last is the end of the period.
    """

    # Component-major (n, B) rows are contiguous, which makes each RK4 stage a few fast ufuncs.
    # Rows written into one array: np.stack's checks took half of a small batch's call.
    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        dx = np.empty_like(x)
        for row, component in zip(dx, rhs(x, u), strict=True):
            row[...] = component
        return dx

    h = period / n_substeps
    x, u = np.ascontiguousarray(state.T), np.ascontiguousarray(control.T)
    out = np.empty((n_substeps, *x.shape))
    for i in range(n_substeps):
        x = rk4_step(f, x, u, h)
        out[i] = x
    return out.transpose(2, 0, 1)


def casadi_period(
    name: str, rhs: Rhs, state_dim: int, control_dim: int, period: float, n_substeps: int
) -> Any:
    """The same RK4 period as a CasADi SX function ``(x (n,), u (m,)) -> substates (n, k)``.

    Used by the single envs (for one state, NumPy's per-call overhead costs far more) and by
    the NMPCs, whose NLPs need the dynamics symbolically.
    """
    import casadi as ca

    x0, u = ca.SX.sym("x", state_dim), ca.SX.sym("u", control_dim)

    def f(x: Any, uu: Any) -> Any:
        return ca.vertcat(*rhs(ca.vertsplit(x), ca.vertsplit(uu)))

    h = period / n_substeps
    x, subs = x0, []
    for _ in range(n_substeps):
        x = rk4_step(f, x, u, h)
        subs.append(x)
    return ca.Function(name, [x0, u], [ca.horzcat(*subs)], ["x", "u"], ["substates"])


def jax_step(rhs: Rhs, h: float) -> Callable[[Any, Any], Any]:
    """One RK4 substep of size ``h`` as a JAX-traceable ``(x (n,), u (m,)) -> x (n,)``.

    The simulator's arithmetic (:func:`rk4_step` on the same ``rhs``), for reachability
    (:class:`cegil_gym.problems.Reachability`): interval and Jacobian inclusions are taken of
    it. Components are joined with ``concatenate``, which immrax's inclusions know (not
    ``stack``). JAX is imported when the function is first called.
    """

    def step(x: Any, u: Any) -> Any:
        import jax.numpy as jnp

        def f(xx: Any, uu: Any) -> Any:
            return jnp.concatenate([jnp.reshape(c, (1,)) for c in rhs(list(xx), list(uu))])

        return rk4_step(f, x, u, h)

    return step


class SinglePeriod:
    """Fast evaluation of a :func:`casadi_period` function for one state, through CasADi's
    buffer API.

    The buffer API evaluates the generated SX function on NumPy memory with no conversion,
    an order of magnitude faster than ``Function.__call__``.

    :param function: a :func:`casadi_period` function.
    """

    def __init__(self, function: Any):
        self._function = function
        self._x = np.zeros(function.size1_in(0))
        self._u = np.zeros(function.size1_in(1))
        # CasADi writes the (n, k) column-major result, i.e. (k, n) row-major.
        self._out = np.zeros((function.size2_out(0), function.size1_out(0)))
        self._buffer, self._evaluate = function.buffer()
        self._buffer.set_arg(0, memoryview(self._x))
        self._buffer.set_arg(1, memoryview(self._u))
        self._buffer.set_res(0, memoryview(self._out))

    def __call__(self, state: np.ndarray, control: np.ndarray) -> np.ndarray:
        """Substates (n_substeps, n) of one period from ``state`` (n,) under ``control`` (m,)."""
        self._x[:] = state
        self._u[:] = control
        self._evaluate()
        return self._out.copy()
