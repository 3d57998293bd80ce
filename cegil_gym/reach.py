"""Sound reach tubes of a network's closed loop with the action held over each control period.

The ``[verify]`` extra (JAX and immrax) runs this module; ``trainers.verify`` partitions X0,
calls :func:`make_reach`'s compiled function on batches of boxes and judges the tubes
against Phi(p_bar). It knows no plant: a problem's
:class:`~cegil_gym.problems.Reachability` hands it the substep and the signals.

The closed loop's state is s = (x, u_prev) (the observation), kept as a zonotope
``c + G xi``, ``xi in [-1, 1]^P``. Its first d0 generators are X0's box (the free sides); they
are propagated exactly, so correlations such as x_lead - x_ego survive every step (boxes lose
them: the wrapping effect). Each control period:

1. **Network.** CROWN (:func:`network_bounds`: backward substitution through each layer's
   linear relaxation) of ``xi -> N(c + G xi)`` over ``[-1, 1]^P`` gives
   ``lA xi + lb <= N <= uA xi + ub``; the action is ``a = (lA + uA)/2 xi + (lb + ub)/2 + w e``
   with one new generator e per action component, ``w`` the largest half gap of the bounds
   over the box plus a worst-case bound of the deployed network's float32 rounding there.
   The action is one value, held for the whole period: it enters the plant as a variable of
   the discrete map, never re-evaluated inside the period (continuous-feedback models such as
   immrax's ``NNCEmbeddingSystem`` would be unsound for a zero-order hold).
2. **Plant.** Each substep F(x, a) is the simulator's own RK4 step. Mean value form over the
   box hull Y of the zonotope of y = (x, a): for y in Y, ``F(y) = F(c_y) + J(eta)(y - c_y)``
   componentwise with eta in Y (Y is convex and holds c_y), and ``J(eta)`` lies in immrax's
   natural interval inclusion ``[J_m - J_r, J_m + J_r]`` of the Jacobian over Y. So
   ``F(y) in F(c_y) + J_m G_y xi + [-e', e']``, ``e' = |J_m| e + J_r r_Y``: the affine part
   stays a zonotope, the remainder (zero where F is linear) and the earlier error e an
   interval.
3. **Reduction.** At the period's end the generators beyond the first d0 and the interval
   error are replaced by the box that holds them (a zonotope lies inside its generators' box
   sum), so P stays d0 + n + m.

Every step only encloses (bounds of the network valid over a superset, the mean value
theorem, boxes around generators), so every trace of the closed loop from the box, as the env
runs it, lies in the tubes, up to float64 rounding, which :data:`ROUNDING` covers with
margin. The predicates of Phi are bounded on each sample's zonotope the same way (mean value
form, intersected with the natural inclusion), and ``trainers.verify`` evaluates the formula
on those bounds with the project's own semantics.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from immrax.inclusion import Interval, interval, natif

from cegil_gym.deploy import Network
from cegil_gym.stl.syntax import Abs, BinOp, Const, Expr, Neg, Predicate, Var

jax.config.update("jax_enable_x64", True)  # the tubes in float64: rounding far below margins

UNIT = 2.0**-24
"""float32's unit roundoff: the deployed network computes in float32 on float32-rounded
observations, the bounds are of its exact arithmetic (:func:`network_bounds` adds the
difference's bound to the action's width)."""
ROUNDING = 1e-12
"""Relative widening of every sample's enclosure per substep, for float64 rounding (the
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
    its float32 weights (what :func:`network_bounds` bounds; tests compare the two)."""
    mean, scale = _f64(network.mean), 1.0 / _f64(network.std)
    layers = [(_f64(w).T, _f64(b)) for w, b in zip(network.weights, network.biases, strict=True)]
    low, high = _f64(network.low), _f64(network.high)
    activations = {"relu": lambda z: jnp.maximum(z, 0.0), "tanh": jnp.tanh, "sigmoid": _sigmoid}

    def forward(obs: Any) -> Any:
        h = (obs - mean) * scale
        for (w, b), name in zip(layers[:-1], network.activations, strict=True):
            h = activations[name](w @ h + b)
        w, b = layers[-1]
        z = w @ h + b
        if network.squash:
            return (low + high) / 2 + (high - low) / 2 * jnp.tanh(z)
        return jnp.clip(z, low, high)

    return forward


Relaxation = tuple[Any, Any, Any, Any]
"""(alpha_l, beta_l, alpha_u, beta_u) per neuron: alpha_l z + beta_l <= f(z) <=
alpha_u z + beta_u on the neuron's [l, u], both slopes >= 0 (f is non-decreasing)."""


def _relu_relaxation(low: Any, high: Any) -> Relaxation:
    """CROWN's: the chord above; below, slope 1 or 0, whichever leaves the smaller area."""
    active, unstable = low >= 0, (low < 0) & (high > 0)
    chord = jnp.where(unstable, high / jnp.where(unstable, high - low, 1.0), 0.0)
    alpha_u = jnp.where(active, 1.0, chord)
    beta_u = jnp.where(unstable, -chord * low, 0.0)
    alpha_l = jnp.where(active | (unstable & (high >= -low)), 1.0, 0.0)
    return alpha_l, jnp.zeros_like(low), alpha_u, beta_u


def _chord_relaxation(
    f: Callable[[Any], Any], candidates: Sequence[Any], low: Any, high: Any
) -> Relaxation:
    """Slope of the chord, intercepts the extremes of f(z) - alpha z over [l, u]. Those are
    at l, u or a stationary point; ``candidates`` must hold every stationary point (clipped
    into [l, u] here), so the intercepts are exact, not estimates."""
    width = high - low
    flat = width <= 0
    alpha = jnp.where(flat, 0.0, (f(high) - f(low)) / jnp.where(flat, 1.0, width))
    points = [low, high, *(jnp.clip(c, low, high) for c in candidates)]
    gaps = jnp.stack([f(z) - alpha * z for z in points])
    return alpha, gaps.min(0), alpha, gaps.max(0)


def _tanh_relaxation(low: Any, high: Any) -> Relaxation:
    """tanh(z) - alpha z is stationary where tanh(z)^2 = 1 - alpha."""
    alpha = _chord_relaxation(jnp.tanh, [], low, high)[0]
    s = jnp.arctanh(jnp.sqrt(jnp.clip(1.0 - alpha, 0.0, 1.0)))
    return _chord_relaxation(jnp.tanh, [s, -s], low, high)


def _sigmoid(z: Any) -> Any:
    """1 / (1 + exp(-z)), as :class:`~cegil_gym.deploy.Network` computes it."""
    return 0.5 * (1.0 + jnp.tanh(0.5 * z))


def _sigmoid_relaxation(low: Any, high: Any) -> Relaxation:
    """sigmoid(z) = (1 + tanh(z / 2)) / 2: tanh's relaxation on [l / 2, u / 2], mapped. An
    affine map keeps chords and the extremes of the gap to them, so this is the chord
    relaxation of sigmoid itself (stationary where sigmoid (1 - sigmoid) = alpha)."""
    al, bl, au, bu = _tanh_relaxation(low / 2, high / 2)
    return al / 4, 0.5 + bl / 2, au / 4, 0.5 + bu / 2


RELAXATIONS: dict[str, Callable[[Any, Any], Relaxation]] = {
    "relu": _relu_relaxation,
    "tanh": _tanh_relaxation,
    "sigmoid": _sigmoid_relaxation,
}
"""Each hidden activation of :data:`cegil_gym.deploy.ACTIVATIONS`'s relaxation."""


BACKWARD_WIDTH = 64
"""Widest hidden layer whose neurons' bounds come from CROWN's backward pass (an identity
matrix back through every layer below); wider layers take the forward pass's (linbp's
method, a w x P matrix per layer). Measured on the 6 x 256 ACC learner: backward for every
layer (about 2 w^3 per layer and period, by count) made the first 32-box call 55 s with
compilation, against 8 s; its action bounds over a 2.5 m box shrank from [-1.07, 1.27] to
[-0.11, 0.14] (true range [-0.08, 0.12])."""


def network_bounds(network: Network) -> Callable[[Any, Any], tuple[Any, ...]]:
    """CROWN for an MLP on a zonotope: ``(c, G) -> (lA, lb, uA, ub, e)`` with
    ``lA xi + lb <= N(c + G xi) <= uA xi + ub`` for every xi in [-1, 1]^P, N the network's
    exact arithmetic, and e a bound on how far its float32 forward can be from N there.

    Neuron bounds layer by layer (backward substitution for layers up to
    :data:`BACKWARD_WIDTH` wide, else forward), then the action's affine bounds by backward
    substitution through every layer's relaxation and the output's (tanh squash or clip,
    relaxed by :func:`_chord_relaxation`). Measured on ARCH-COMP's 5 x 20 ReLU network over
    a quarter of the published X0: immrax's ``linbp`` (forward only) bounds the action 4x
    wider than the true range, and the backward pass close to it.
    """
    mean, std = _f64(network.mean), _f64(network.std)
    scale = 1.0 / std
    raw_weights = [_f64(w).T for w in network.weights]  # (out, in), as float32 multiplies
    raw_biases = [_f64(b) for b in network.biases]
    weights, biases = list(raw_weights), list(raw_biases)
    weights[0] = weights[0] * scale[None, :]
    biases[0] = biases[0] - weights[0] @ _f64(network.mean)
    hidden = [RELAXATIONS[a] for a in network.activations]
    low, high = _f64(network.low), _f64(network.high)
    center, half = (low + high) / 2, (high - low) / 2

    def output_relaxation(z_low: Any, z_high: Any) -> Relaxation:
        if network.squash:
            al, bl, au, bu = _tanh_relaxation(z_low, z_high)
            return half * al, center + half * bl, half * au, center + half * bu
        clip = lambda z: jnp.clip(z, low, high)  # noqa: E731
        corners = [jnp.broadcast_to(low, z_low.shape), jnp.broadcast_to(high, z_low.shape)]
        return _chord_relaxation(clip, corners, z_low, z_high)

    def bounds(c: Any, g: Any) -> tuple[Any, Any, Any, Any]:
        first = weights[0] @ g, weights[0] @ c + biases[0]  # z_1 = A xi + d, exact
        relax: list[Relaxation] = []

        def back(lam: Any, k: int, upper: bool) -> tuple[Any, Any]:
            """Affine bound in xi of lam z_k (upper or lower), z_k the k-th pre-activation."""
            const = jnp.zeros(lam.shape[0])
            for j in range(k, 0, -1):
                const = const + lam @ biases[j]
                m = lam @ weights[j]
                al, bl, au, bu = relax[j - 1]
                mp, mn = jnp.maximum(m, 0.0), jnp.minimum(m, 0.0)
                if upper:
                    lam, const = mp * au + mn * al, const + mp @ bu + mn @ bl
                else:
                    lam, const = mp * al + mn * au, const + mp @ bl + mn @ bu
            return lam @ first[0], const + lam @ first[1]

        def concrete(k: int, lam: Any) -> tuple[Any, Any]:
            up_a, up_c = back(lam, k, True)
            lo_a, lo_c = back(lam, k, False)
            return lo_c - jnp.abs(lo_a).sum(-1), up_c + jnp.abs(up_a).sum(-1)

        # forward affine bounds (lower and upper) of the current pre-activation, in xi
        fwd = (first[0], first[1], first[0], first[1])
        z_low = first[1] - jnp.abs(first[0]).sum(-1)
        z_high = first[1] + jnp.abs(first[0]).sum(-1)
        pre = []
        for k, relaxation in enumerate(hidden, start=1):
            pre.append((z_low, z_high))
            relax.append(relaxation(z_low, z_high))
            al, bl, au, bu = relax[-1]
            w, b = weights[k], biases[k]
            wp, wn = jnp.maximum(w, 0.0), jnp.minimum(w, 0.0)
            h_lo = (al[:, None] * fwd[0], al * fwd[1] + bl)
            h_up = (au[:, None] * fwd[2], au * fwd[3] + bu)
            fwd = (
                wp @ h_lo[0] + wn @ h_up[0], wp @ h_lo[1] + wn @ h_up[1] + b,
                wp @ h_up[0] + wn @ h_lo[0], wp @ h_up[1] + wn @ h_lo[1] + b,
            )  # fmt: skip
            z_low = fwd[1] - jnp.abs(fwd[0]).sum(-1)
            z_high = fwd[3] + jnp.abs(fwd[2]).sum(-1)
            if w.shape[0] <= BACKWARD_WIDTH or k == len(hidden):
                back_low, back_high = concrete(k, jnp.eye(w.shape[0]))
                z_low, z_high = jnp.maximum(z_low, back_low), jnp.minimum(z_high, back_high)
        pre.append((z_low, z_high))
        al, bl, au, bu = output_relaxation(z_low, z_high)
        k = len(hidden)
        up_a, up_c = back(au[:, None] * jnp.eye(len(au)), k, True)
        lo_a, lo_c = back(al[:, None] * jnp.eye(len(al)), k, False)
        return lo_a, lo_c + bl, up_a, up_c + bu, float32_error(c, g, pre)

    def float32_error(c: Any, g: Any, pre: list[tuple[Any, Any]]) -> Any:
        """A bound on |Network.forward - N| per action over the set (Higham's: a float32 sum
        of n products errs by at most gamma_{n+1} (|W| |h| + |b|), u = 2^-24; an error e
        of the input grows to at most |W| e; ReLU is exact and 1-Lipschitz (and passes no
        error where z + e <= 0), tanh 1-Lipschitz and within 8u (NumPy's float32 tanh: 4
        ulp), sigmoid 1/4-Lipschitz and within 5u (it is (1 + tanh(z / 2)) / 2, the
        halvings exact: tanh's 8u and the addition's u, halved; measured on 1.2e7 points,
        NumPy 2.4's float32 tanh within 1.4 ulp and the sigmoid within 1.0u); the
        observation is rounded to float32 first). A worst case: on the paper's 6 x 256 shape
        it exceeds the action range, on 2 x 32 it is about 1e-4 (tests)."""
        radius = jnp.abs(g).sum(-1)
        centred = (jnp.abs(c - mean) + radius) / std  # |(obs - mean) / std|
        e = UNIT * ((jnp.abs(c) + radius) + (jnp.abs(c - mean) + radius)) / std + UNIT * centred
        h = centred
        for k, (w, b) in enumerate(zip(raw_weights, raw_biases, strict=True)):
            n = w.shape[1] + 1
            gamma = n * UNIT / (1 - n * UNIT)
            e = jnp.abs(w) @ e + gamma * (jnp.abs(w) @ (h + e) + jnp.abs(b))
            z_low, z_high = pre[k]
            if k < len(hidden):
                activation = network.activations[k]
                if activation == "relu":
                    h = jnp.maximum(z_high, 0.0)
                    e = jnp.where(z_high + e > 0, e, 0.0)
                elif activation == "sigmoid":  # |h| = h: positive, increasing
                    h, e = _sigmoid(z_high), e / 4 + 5 * UNIT
                else:
                    h, e = jnp.maximum(jnp.tanh(-z_low), jnp.tanh(z_high)), e + 8 * UNIT
        if network.squash:
            return half * (e + 8 * UNIT) + 2 * UNIT * (jnp.abs(center) + half)
        return e

    return bounds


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
    net = network_bounds(network)
    lows, highs = _f64(state_low), _f64(state_high)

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
        l_a, l_b, u_a, u_b, rounding = net(c, g)
        a_gen = (l_a + u_a) / 2
        a_c = (l_b + u_b) / 2
        a_w = (jnp.abs(u_a - l_a).sum(-1) + (u_b - l_b)) / 2 + rounding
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
