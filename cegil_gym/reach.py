"""Sound reach tubes of a network's closed loop with the action held over each control period.

The ``[verify]`` extra (JAX and immrax) runs this module; ``trainers.verify`` partitions X0,
calls :func:`reach` on each box and judges the tubes against Phi(p_bar). It knows no plant:
a :class:`~cegil_gym.problems.Problem` hands it the period map and the signals
(:class:`~cegil_gym.problems.Reachability`).

The closed loop's state is s = (x, u_prev) (the observation), kept as a zonotope
``c + G xi``, ``xi in [-1, 1]^P``. Its first d0 generators are X0's box (the free sides); they
are propagated exactly, so correlations such as x_lead - x_ego survive every step (boxes lose
them: the wrapping effect). Each control period:

1. **Network.** immrax's ``linbp`` (forward linear bound propagation, CROWN-style ReLU and
   sigmoid relaxations) of ``xi -> N(c + G xi)`` over ``[-1, 1]^P`` gives
   ``lA xi + lb <= N <= uA xi + ub``; the action is ``a = (lA + uA)/2 xi + (lb + ub)/2 + w e``
   with one new generator e per action component, ``w`` the largest half gap of the bounds
   over the box (plus :data:`ACTION_SLACK` for the deployed network's float32 rounding).
   The action is one value, held for the whole period: it enters the plant as a variable of
   the discrete map, never re-evaluated inside the period (continuous-feedback models such as
   immrax's ``NNCEmbeddingSystem`` would be unsound for a zero-order hold).
2. **Plant.** The period map F(x, a) -> substates is the simulator's own RK4 (every sample of
   the trace). Mean value form over the box hull Y of the zonotope of y = (x, a): for y in Y,
   ``F(y) = F(c_y) + J(eta)(y - c_y)`` with eta in Y (Y is convex and holds c_y), and
   ``J(eta)`` lies in immrax's natural interval inclusion ``[J_m - J_r, J_m + J_r]`` of the
   Jacobian over Y. So ``F(y) in F(c_y) + J_m G_y xi + [-J_r r_Y, J_r r_Y]``: the affine part
   stays a zonotope, the remainder (zero where F is linear) becomes new generators.
3. **Reduction.** The generators beyond the first d0 are replaced by the box that holds them
   (a zonotope lies inside its generators' box sum), so P stays d0 + n + m.

Every step only encloses (bounds of the network valid over a superset, the mean value
theorem, boxes around generators), so every trace of the closed loop from the box, as the env
runs it, lies in the tubes, up to floating-point rounding, which :data:`ROUNDING` covers
with margin. The predicates of Phi are bounded on each sample's zonotope the same way (mean
value form, intersected with the natural inclusion), and ``trainers.verify`` evaluates the
formula on those bounds with the project's own semantics.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from immrax.inclusion import Interval, interval, linbp_fn, natif

from cegil_gym.deploy import Network
from cegil_gym.stl.syntax import Abs, BinOp, Const, Expr, Neg, Predicate, Var

jax.config.update("jax_enable_x64", True)  # the tubes in float64: rounding far below margins

ACTION_SLACK = 1e-4
"""Added to each half width of the network's action bounds, in normalised action units: the
deployed network computes in float32 and the bounds are those of its float64 arithmetic.
Measured: float32 and float64 actions of the 6 x 256 learner differ by < 1e-6 (tests)."""
ROUNDING = 1e-12
"""Relative widening of every sample's enclosure per period, for float64 rounding (the
simulator's and this module's RK4 agree to 1e-16 relative)."""


@dataclass(frozen=True)
class Tubes:
    """Reach tubes of a batch of boxes, every ``dt`` from t = 0 over ``steps`` periods.

    :param low: the tubes' lower bounds of the plant state, (B, T, n).
    :param high: their upper bounds, (B, T, n).
    :param predicate_low: lower bounds of each predicate of Phi, (B, T, L).
    :param predicate_high: upper bounds, (B, T, L).
    :param inside: (B,) the end of every period stays in the state box (no episode of the
        box can end early) and every bound is finite.
    """

    low: np.ndarray
    high: np.ndarray
    predicate_low: np.ndarray
    predicate_high: np.ndarray
    inside: np.ndarray


def network_function(network: Network) -> Callable[[Any], Any]:
    """The :class:`Network`'s action as a JAX function of one observation, in float64 of
    its float32 weights, written with the operations ``linbp`` relaxes (tanh as
    ``2 sigmoid(2 z) - 1``, the clip as a max and a min)."""
    f64 = _f64
    mean, scale = f64(network.mean), 1.0 / f64(network.std)
    layers = [(f64(w).T, f64(b)) for w, b in zip(network.weights, network.biases, strict=True)]
    low, high = f64(network.low), f64(network.high)
    center, half = (low + high) / 2, (high - low) / 2

    def tanh(z: Any) -> Any:
        return 2.0 * jax.nn.sigmoid(2.0 * z) - 1.0

    activations = {"relu": lambda z: jnp.maximum(z, 0.0), "tanh": tanh}

    def forward(obs: Any) -> Any:
        h = (obs - mean) * scale
        for (w, b), name in zip(layers[:-1], network.activations, strict=True):
            h = activations[name](w @ h + b)
        w, b = layers[-1]
        z = w @ h + b
        if network.squash:
            return center + half * tanh(z)
        return jnp.minimum(jnp.maximum(z, low), high)

    return forward


def _f64(array: Any) -> jnp.ndarray:
    """A float64 JAX copy of an array (float32 weights convert exactly)."""
    return jnp.asarray(np.asarray(array, dtype=np.float64))


def _enclosure(f: Callable[[Any], Any]) -> Callable[[Interval], Interval]:
    """immrax's natural inclusion of f; an output that does not depend on the input (a
    constant gradient) comes back from ``natif`` as an array, made a point interval here."""
    inclusion = natif(f)

    def enclose(box: Interval) -> Interval:
        out = inclusion(box)
        return out if isinstance(out, Interval) else interval(out, out)

    return enclose


def _expression(expr: Expr) -> Callable[[Mapping[str, Any]], Any]:
    """An STL arithmetic expression as a function of the signals' values."""
    if isinstance(expr, Const):
        return lambda s: expr.value
    if isinstance(expr, Var):
        return lambda s: s[expr.name]
    if isinstance(expr, Neg):
        arg = _expression(expr.arg)
        return lambda s: -arg(s)
    if isinstance(expr, Abs):
        arg = _expression(expr.arg)
        return lambda s: jnp.abs(arg(s))
    if isinstance(expr, BinOp):
        left, right = _expression(expr.left), _expression(expr.right)
        ops = {"+": jnp.add, "-": jnp.subtract, "*": jnp.multiply}
        op = ops[expr.op]
        return lambda s: op(left(s), right(s))
    raise TypeError(f"not an STL expression: {expr!r}")


def predicate_function(
    predicate: Predicate, signals: Callable[[Any], Mapping[str, Any]]
) -> Callable[[Any], Any]:
    """A predicate's robustness (``left - right`` for ``>``/``>=``, else ``right - left``) as
    a JAX function of one plant state."""
    left, right = _expression(predicate.left), _expression(predicate.right)
    sign = -1.0 if predicate.op in ("<", "<=") else 1.0

    def margin(x: Any) -> Any:
        s = signals(x)
        return sign * (jnp.asarray(left(s), dtype=jnp.float64) - right(s))

    return margin


def _zonotope_bounds(
    g: Callable[[Any], Any], center: Any, generators: Any, error: Any
) -> tuple[Any, Any]:
    """Bounds of a scalar g over the zonotope ``center + generators xi + [-error, error]``:
    the mean value form on its box hull, intersected with the natural inclusion."""
    radius = jnp.abs(generators).sum(-1) + error
    hull = interval(center - radius, center + radius)
    gradient = _enclosure(jax.grad(g))(hull)
    g_mid, g_rad = (gradient.lower + gradient.upper) / 2, (gradient.upper - gradient.lower) / 2
    spread = jnp.abs(g_mid @ generators).sum() + jnp.abs(g_mid) @ error + g_rad @ radius
    value = g(center)
    natural = _enclosure(g)(hull)
    return jnp.maximum(value - spread, natural.lower), jnp.minimum(value + spread, natural.upper)


def make_reach(
    network: Network,
    substep: Callable[[Any, Any], Any],
    substeps: int,
    predicates: Sequence[Callable[[Any], Any]],
    state_low: np.ndarray,
    state_high: np.ndarray,
    free: np.ndarray,
    steps: int,
) -> Callable[[np.ndarray, np.ndarray], Tubes]:
    """A compiled function ``(low (B, n + m), high (B, n + m)) -> Tubes`` for boxes of
    observations (plant state, previous action) that differ only in the ``free`` sides.

    :param network: the controller, as deployed.
    :param substep: ``(x (n,), a (m,)) -> x (n,)`` after one trace sample, JAX-traceable.
    :param substeps: substeps (trace samples) per control period.
    :param predicates: each predicate's robustness as a JAX function of a plant state.
    :param state_low: the state box (the env ends an episode outside it), (n,).
    :param state_high: its upper corner, (n,).
    :param free: (n + m,) mask of the sides the boxes may have non-zero width in.
    :param steps: control periods.
    """
    n = state_low.size
    m = network.act_dim
    d = n + m
    free_index = np.flatnonzero(free)
    d0 = free_index.size
    net = network_function(network)
    lows, highs = _f64(state_low), _f64(state_high)
    unit = interval(-jnp.ones(d0 + d), jnp.ones(d0 + d))

    def joint_step(y: Any) -> Any:  # (x, a) -> (x', a): the action is held
        return jnp.concatenate([substep(y[:n], y[n:]), y[n:]])

    jacobian = _enclosure(jax.jacfwd(joint_step))
    natural_step = _enclosure(joint_step)

    def bounds_at(center: Any, generators: Any, error: Any) -> tuple[Any, Any]:
        pairs = [_zonotope_bounds(g, center, generators, error) for g in predicates]
        return jnp.stack([p[0] for p in pairs]), jnp.stack([p[1] for p in pairs])

    def one_substep(
        carry: tuple[Any, Any, Any], _: Any
    ) -> tuple[tuple[Any, Any, Any], tuple[Any, ...]]:
        """The mean value form of one substep on the zonotope c + G xi + [-e, e] of y."""
        c, g, e = carry
        r = jnp.abs(g).sum(-1) + e
        box = interval(c - r, c + r)
        jac = jacobian(box)
        j_mid, j_rad = (jac.lower + jac.upper) / 2, (jac.upper - jac.lower) / 2
        f_c = joint_step(c)
        f_g = j_mid @ g
        f_e = jnp.abs(j_mid) @ e + j_rad @ r
        f_e += ROUNDING * (1.0 + jnp.abs(f_c) + jnp.abs(f_g).sum(-1) + f_e)
        f_r = jnp.abs(f_g).sum(-1) + f_e
        natural = natural_step(box)
        low = jnp.maximum(f_c - f_r, natural.lower)[:n]
        high = jnp.minimum(f_c + f_r, natural.upper)[:n]
        p_low, p_high = bounds_at(f_c[:n], f_g[:n], f_e[:n])
        return (f_c, f_g, f_e), (low, high, p_low, p_high)

    def one_period(carry: tuple[Any, Any], _: Any) -> tuple[tuple[Any, Any], tuple[Any, ...]]:
        c, g = carry
        bound = linbp_fn(lambda xi: net(c + g @ xi))(unit)
        a_gen = (bound.lA + bound.uA) / 2
        a_c = (bound.lb + bound.ub) / 2
        a_w = (jnp.abs(bound.uA - bound.lA).sum(-1) + (bound.ub - bound.lb)) / 2 + ACTION_SLACK
        action_rows = jnp.concatenate([a_gen, jnp.diag(a_w)], axis=1)  # (m, P + m)
        c_y = jnp.concatenate([c[:n], a_c])
        g_y = jnp.concatenate([jnp.pad(g[:n], ((0, 0), (0, m))), action_rows])
        (c_y, g_y, e_y), (low, high, p_low, p_high) = jax.lax.scan(
            one_substep, (c_y, g_y, jnp.zeros(d)), None, length=substeps
        )
        inside = jnp.all((low[-1] >= lows) & (high[-1] <= highs))
        boxed = jnp.abs(g_y[:, d0:]).sum(-1) + e_y  # the held action is the next u_prev
        next_g = jnp.concatenate([g_y[:, :d0], jnp.diag(boxed)], axis=1)
        return (c_y, next_g), (low, high, p_low, p_high, inside)

    def reach_one(low: Any, high: Any) -> tuple[Any, ...]:
        c = (low + high) / 2
        radius = ((high - low) / 2)[free_index]
        g = jnp.zeros((d, d0 + d)).at[free_index, jnp.arange(d0)].set(radius)
        p0_low, p0_high = bounds_at(c[:n], g[:n], jnp.zeros(n))
        _, (sub_low, sub_high, p_low, p_high, inside) = jax.lax.scan(
            one_period, (c, g), None, length=steps
        )
        tube_low = jnp.concatenate([low[None, :n], sub_low.reshape(-1, n)])
        tube_high = jnp.concatenate([high[None, :n], sub_high.reshape(-1, n)])
        pred_low = jnp.concatenate([p0_low[None], p_low.reshape(-1, len(predicates))])
        pred_high = jnp.concatenate([p0_high[None], p_high.reshape(-1, len(predicates))])
        finite = jnp.isfinite(pred_low).all() & jnp.isfinite(pred_high).all()
        finite &= jnp.isfinite(tube_low).all() & jnp.isfinite(tube_high).all()
        return tube_low, tube_high, pred_low, pred_high, inside.all() & finite

    compiled = jax.jit(jax.vmap(reach_one))

    def run(low: np.ndarray, high: np.ndarray) -> Tubes:
        outs = compiled(_f64(low), _f64(high))
        return Tubes(*(np.asarray(o) for o in outs))

    return run
