"""Discrete-time quantitative robustness of STL/PSTL formulas (docs/design.md, "STL semantics").

Semantics on a trace sampled every ``dt`` seconds (sample t at time t * dt):

- ``g >= h`` and ``g > h``: g - h; ``g <= h`` and ``g < h``: h - g.
- not: -rho; and: min; or: max; implies: max(-rho_left, rho_right).
- ``always[a, b]`` / ``eventually[a, b]``: min / max over the samples whose time lies in
  t + [a, b], i.e. offsets ceil(a / dt) ... floor(b / dt) (a ratio within 1e-9 of an integer
  counts as that integer, so float noise in 1.4 / 0.1 does not drop a sample).
- ``left until[a, b] right``: max over those offsets k of
  min(rho_right(t + k), min of rho_left over offsets 0 ... k - 1) (rtamt's convention).
- Finite traces: windows are clipped at the end of each trace; a window wholly past the end
  gives +inf for always, -inf for eventually and until. No interpolation between samples.

Differences from rtamt 0.4.10's discrete offline monitor (the test oracle): none in values
where both are defined. rtamt rejects interval bounds that are not multiples of ``dt``, where
this engine rounds inward as above; rtamt has no unbounded always/eventually/until with a
lower bound > 0 (``[a, inf)``), which here equals the bounded operator on [a, T * dt].

Names: a name bound in ``params`` is a parameter, any other name in an expression must be a
signal; names in interval bounds must be bound parameters. Otherwise :class:`UnknownNameError`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import singledispatch

import numpy as np
from numpy.typing import ArrayLike

from cegil_gym.errors import SpecificationError
from cegil_gym.stl import sliding
from cegil_gym.stl.syntax import (
    Abs,
    Always,
    And,
    BinOp,
    Const,
    Eventually,
    Expr,
    Formula,
    Implies,
    Interval,
    Neg,
    Not,
    Or,
    Predicate,
    Until,
    Var,
)

# Relative tolerance for treating a bound / dt ratio as an integer number of samples.
_SAMPLE_TOLERANCE = 1e-9


class UnknownNameError(SpecificationError, KeyError):
    """A formula name that is neither a given signal nor a bound parameter.

    Both a KeyError (a missing key) and a SpecificationError, so a ValueError (bad input);
    the message lists the signals and parameters that were given.
    """

    def __str__(self) -> str:
        # KeyError would print the repr of the message, quotes and escaped newlines included.
        return str(self.args[0])


def _listing(names: Sequence[str] | frozenset[str]) -> str:
    return ", ".join(repr(n) for n in sorted(names)) or "none"


@dataclass(frozen=True)
class _Context:
    """Everything the node evaluators share: inputs already shaped for broadcasting.

    Arrays are time-major, (T, K or 1, B), so that the scans in :mod:`sliding` step through
    time with one vectorised call per step across all traces and valuations.
    """

    signals: dict[str, np.ndarray]  # (T, 1, B), C-contiguous
    params: dict[str, float | np.ndarray]  # scalars, or (K,) valuations
    dt: float
    past_end: np.ndarray | None  # (T, 1, B), True past each trace's own end; None if none

    @property
    def shape(self) -> tuple[int, int, int]:
        return next(iter(self.signals.values())).shape

    def neutral_past_end(self, x: np.ndarray, fill: float) -> np.ndarray:
        """``x`` with ``fill`` past each trace's end, so windows stop at each trace's end."""
        return x if self.past_end is None else np.where(self.past_end, fill, x)

    def bound_seconds(self, bound: float | str) -> np.ndarray:
        return np.atleast_1d(np.asarray(self.params[bound] if isinstance(bound, str) else bound))

    def windows(self, interval: Interval) -> tuple[np.ndarray, np.ndarray]:
        """Per valuation, the window's first and last offsets in samples, clipped to T."""
        n = self.shape[0]
        lo_s = self.bound_seconds(interval.lo)
        hi_s = self.bound_seconds(np.inf if interval.hi is None else interval.hi)
        if np.any(lo_s < 0) or np.any(~(lo_s <= hi_s)) or not np.all(np.isfinite(lo_s)):
            raise SpecificationError(
                f"interval {interval} needs 0 <= lo <= hi (finite lo), got lo = {lo_s}, hi = {hi_s}"
            )
        lo_s, hi_s = np.broadcast_arrays(lo_s, hi_s)
        lo = np.minimum(_to_samples(lo_s / self.dt, np.ceil), n)
        hi = np.minimum(_to_samples(hi_s / self.dt, np.floor), n - 1)
        return lo.astype(int), hi.astype(int)


def _to_samples(ratio: np.ndarray, rounding: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    nearest = np.rint(ratio)
    with np.errstate(invalid="ignore"):  # inf - inf for unbounded intervals; rounding keeps inf
        close = np.abs(ratio - nearest) <= _SAMPLE_TOLERANCE * np.maximum(1.0, np.abs(nearest))
    return np.where(close, nearest, rounding(ratio))


@singledispatch
def _value(expr: Expr, ctx: _Context) -> np.ndarray | float:
    raise TypeError(f"not an STL expression: {expr!r}")


@_value.register
def _(expr: Const, ctx: _Context) -> float:
    return expr.value


@_value.register
def _(expr: Var, ctx: _Context) -> np.ndarray | float:
    if expr.name in ctx.params:
        value = ctx.params[expr.name]
        # (K,) valuations go on the middle axis of the (T, K, B) result.
        return value[None, :, None] if isinstance(value, np.ndarray) else value
    return ctx.signals[expr.name]


@_value.register
def _(expr: Neg, ctx: _Context) -> np.ndarray | float:
    return -_value(expr.arg, ctx)


@_value.register
def _(expr: Abs, ctx: _Context) -> np.ndarray | float:
    return np.abs(_value(expr.arg, ctx))


_ARITHMETIC = {"+": np.add, "-": np.subtract, "*": np.multiply}


@_value.register
def _(expr: BinOp, ctx: _Context) -> np.ndarray | float:
    return _ARITHMETIC[expr.op](_value(expr.left, ctx), _value(expr.right, ctx))


@singledispatch
def _rho(formula: Formula, ctx: _Context) -> np.ndarray:
    """Robustness trace of ``formula``, shape (T, K or 1, B)."""
    raise TypeError(f"not an STL formula: {formula!r}")


@_rho.register
def _(formula: Predicate, ctx: _Context) -> np.ndarray:
    left, right = _value(formula.left, ctx), _value(formula.right, ctx)
    margin = np.subtract(right, left) if formula.op in ("<", "<=") else np.subtract(left, right)
    # A predicate over parameters and constants only is constant in time and over traces.
    return np.broadcast_to(margin, np.broadcast_shapes(np.shape(margin), ctx.shape))


def _windowed(
    ctx: _Context,
    interval: Interval,
    kernel: Callable[..., np.ndarray],
    *operands: np.ndarray,
) -> np.ndarray:
    """Apply ``kernel(*operands, lo, hi)`` once per distinct window among the valuations."""
    lo, hi = ctx.windows(interval)
    if lo.size == 1:
        return kernel(*operands, int(lo[0]), int(hi[0]))
    windows, group = np.unique(np.stack([lo, hi], axis=1), axis=0, return_inverse=True)
    group = group.reshape(-1)
    shape = np.broadcast_shapes(*(x.shape for x in operands))
    out = np.empty((shape[0], lo.size, shape[2]))
    for g, (glo, ghi) in enumerate(windows):
        members = np.flatnonzero(group == g)
        selected = [x if x.shape[1] == 1 else x[:, members] for x in operands]
        out[:, members] = kernel(*selected, int(glo), int(ghi))
    return out


@_rho.register
def _(formula: Always, ctx: _Context) -> np.ndarray:
    arg = ctx.neutral_past_end(_rho(formula.arg, ctx), np.inf)
    return _windowed(ctx, formula.interval, sliding.window_min, arg)


@_rho.register
def _(formula: Eventually, ctx: _Context) -> np.ndarray:
    arg = ctx.neutral_past_end(_rho(formula.arg, ctx), -np.inf)
    return _windowed(ctx, formula.interval, sliding.window_max, arg)


@_rho.register
def _(formula: Until, ctx: _Context) -> np.ndarray:
    left = ctx.neutral_past_end(_rho(formula.left, ctx), np.inf)
    right = ctx.neutral_past_end(_rho(formula.right, ctx), -np.inf)
    return _windowed(ctx, formula.interval, sliding.until, left, right)


def _is_ragged(value: object) -> bool:
    return isinstance(value, (list, tuple)) and len(value) > 0 and np.ndim(value[0]) == 1


def _prepare_signals(
    signals: Mapping[str, ArrayLike], lengths: ArrayLike | None
) -> tuple[dict[str, np.ndarray], np.ndarray | None, bool]:
    """Signals as (T, 1, B) arrays, per-trace lengths (None if all are T), single-trace flag."""
    if not signals:
        raise ValueError("at least one signal is needed (it fixes the number of samples)")
    arrays, ragged_lengths = {}, {}
    for name, value in signals.items():
        if _is_ragged(value):
            rows = [np.asarray(row, dtype=float) for row in value]
            ragged_lengths[name] = tuple(len(row) for row in rows)
            padded = np.zeros((len(rows), max(ragged_lengths[name])))
            for row, trace in zip(padded, rows, strict=True):
                row[: len(trace)] = trace
            arrays[name] = padded
        else:
            arrays[name] = np.asarray(value, dtype=float)
    shapes = {name: a.shape for name, a in arrays.items()}
    if len(set(shapes.values())) > 1 or len(set(ragged_lengths.values())) > 1:
        raise ValueError(f"all signals must have the same shape and lengths, got {shapes}")
    if ragged_lengths and len(ragged_lengths) < len(arrays):
        raise ValueError("either every signal is a list of traces or none is")
    shape = next(iter(shapes.values()))
    if len(shape) not in (1, 2) or shape[-1] == 0:
        raise ValueError(f"signals must have shape (T,) or (B, T) with T >= 1, got {shape}")
    if ragged_lengths and lengths is not None:
        raise ValueError("give either lists of traces or lengths=, not both")
    if ragged_lengths:
        lengths = next(iter(ragged_lengths.values()))
    single = len(shape) == 1
    batch = {
        name: np.ascontiguousarray((a[None] if single else a).T)[:, None]
        for name, a in arrays.items()
    }
    if lengths is None:
        return batch, None, single
    lengths = np.asarray(lengths, dtype=int).reshape(-1)
    n_traces, n = shape[0] if not single else 1, shape[-1]
    if lengths.shape != (n_traces,) or np.any(lengths < 1) or np.any(lengths > n):
        raise ValueError(f"lengths must be {n_traces} integers in [1, {n}], got {lengths}")
    return batch, lengths, single


def _prepare_params(params: Mapping[str, ArrayLike] | None) -> tuple[dict, int | None]:
    """Parameters as floats or (K,) arrays, and K (None when every parameter is a scalar)."""
    prepared: dict[str, float | np.ndarray] = {}
    sizes = set()
    for name, value in (params or {}).items():
        array = np.asarray(value, dtype=float)
        if array.ndim > 1:
            raise ValueError(f"parameter {name!r} must be a scalar or a 1-D array of valuations")
        if array.ndim == 1:
            sizes.add(array.size)
            prepared[name] = array
        else:
            prepared[name] = float(array)
    if len(sizes) > 1:
        raise ValueError(f"all 1-D parameters must have the same length K, got {sorted(sizes)}")
    return prepared, sizes.pop() if sizes else None


def _check_names(formula: Formula, signals: Mapping, params: Mapping) -> None:
    both = set(signals) & set(params)
    if both:
        raise SpecificationError(f"{_listing(both)} given both as signal and as parameter")
    unbound = formula.interval_names - set(params)
    if unbound:
        raise UnknownNameError(
            f"unbound interval parameter(s) {_listing(unbound)}; "
            f"bound parameters: {_listing(params)}"
        )
    unknown = formula.names - formula.interval_names - set(signals) - set(params)
    if unknown:
        raise UnknownNameError(
            f"unknown name(s) {_listing(unknown)}: neither a signal nor a bound parameter; "
            f"signals: {_listing(signals)}; bound parameters: {_listing(params)}"
        )


def _evaluate(
    formula: Formula,
    signals: Mapping[str, ArrayLike],
    dt: float,
    params: Mapping[str, ArrayLike] | None,
    lengths: ArrayLike | None,
    at_zero: bool,
) -> np.ndarray:
    """Shared body of :func:`robustness_trace` and :func:`robustness`."""
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    batch, lengths, single = _prepare_signals(signals, lengths)
    prepared, k = _prepare_params(params)
    _check_names(formula, batch, prepared)
    past_end = None
    if lengths is not None:
        n = next(iter(batch.values())).shape[0]
        past_end = (np.arange(n)[:, None] >= lengths)[:, None]
    ctx = _Context(batch, prepared, float(dt), past_end)
    if at_zero:
        rho = np.broadcast_to(_rho_at_zero(formula, ctx), (k or 1, ctx.shape[2]))
    else:
        rho = _rho(formula, ctx)
        rho = rho if past_end is None else np.where(past_end, np.nan, rho)
        rho = np.broadcast_to(rho, (ctx.shape[0], k or 1, ctx.shape[2])).transpose(1, 2, 0)
    if k is None:
        rho = rho[0]
    if single:
        rho = rho[..., 0, :] if not at_zero else rho[..., 0]
    return np.array(rho)  # a writable C-order copy, never a broadcast view


@singledispatch
def _rho_at_zero(formula: Formula, ctx: _Context) -> np.ndarray:
    """Robustness at t = 0 only, shape (K or 1, B): top-level windows become plain reductions.

    The falsifier only needs t = 0, and a reduction is much cheaper than a sliding scan.
    """
    return _rho(formula, ctx)[0]


_COMBINE: dict[type, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    And: np.minimum,
    Or: np.maximum,
    Implies: lambda left, right: np.maximum(-left, right),
}


def _boolean(evaluate: Callable[[Formula, _Context], np.ndarray]):
    """The Boolean connectives over ``evaluate``, for both the whole-trace and the t = 0
    evaluators: they act sample by sample, so they commute with taking t = 0."""

    def combine(formula: Formula, ctx: _Context) -> np.ndarray:
        if isinstance(formula, Not):
            return -evaluate(formula.arg, ctx)
        return _COMBINE[type(formula)](evaluate(formula.left, ctx), evaluate(formula.right, ctx))

    return combine


for _node in (Not, *_COMBINE):
    _rho.register(_node, _boolean(_rho))
    _rho_at_zero.register(_node, _boolean(_rho_at_zero))


@_rho_at_zero.register(Always)
@_rho_at_zero.register(Eventually)
def _(formula: Always | Eventually, ctx: _Context) -> np.ndarray:
    lo, hi = ctx.windows(formula.interval)
    if lo.size > 1:  # several windows: the general path groups them
        return _rho(formula, ctx)[0]
    reduce, neutral = (np.min, np.inf) if isinstance(formula, Always) else (np.max, -np.inf)
    arg = ctx.neutral_past_end(_rho(formula.arg, ctx), neutral)
    return reduce(arg[lo[0] : hi[0] + 1], axis=0, initial=neutral)


def robustness_trace(
    formula: Formula,
    signals: Mapping[str, ArrayLike],
    dt: float,
    params: Mapping[str, ArrayLike] | None = None,
    lengths: ArrayLike | None = None,
) -> np.ndarray:
    """Robustness of ``formula`` at every sample.

    :param formula: the formula.
    :param signals: name -> array (T,) or (B, T); or name -> list of B 1-D arrays of
        different lengths (padded internally, each trace's windows end at its own end).
    :param dt: sample period in seconds (interval bounds are in seconds).
    :param params: name -> scalar, or 1-D array of K valuations (all of one length K).
    :param lengths: optional (B,) lengths of the traces in padded (B, T) signals.
    :return: (T,) or (B, T), with a leading K axis if any parameter is 1-D; NaN past each
        trace's end when lengths differ.
    :raises UnknownNameError: a name is neither a signal nor a bound parameter.
    """
    return _evaluate(formula, signals, dt, params, lengths, at_zero=False)


def robustness(
    formula: Formula,
    signals: Mapping[str, ArrayLike],
    dt: float,
    params: Mapping[str, ArrayLike] | None = None,
    lengths: ArrayLike | None = None,
) -> float | np.ndarray:
    """Robustness of ``formula`` at t = 0 (a trace violates it iff this is < 0).

    Arguments as :func:`robustness_trace`.

    :return: a float for one trace (T,) and scalar parameters, else an array (B,), (K,) or
        (K, B).
    """
    rho = _evaluate(formula, signals, dt, params, lengths, at_zero=True)
    return float(rho) if rho.ndim == 0 else rho


def violated(rho: ArrayLike) -> bool | np.ndarray:
    """Whether robustness ``rho`` says the trace violates: rho < 0, or rho NaN.

    A NaN robustness comes from a signal that was not finite (one NaN makes ``always`` NaN);
    such a trace is not one that satisfies, so every count of violations uses this test.
    """
    verdict = ~(np.asarray(rho) >= 0)
    return bool(verdict) if verdict.ndim == 0 else verdict


def worst_first(rho: ArrayLike) -> float | np.ndarray:
    """Sort key of robustness, lowest first, a NaN (a violation) before all: -inf for NaN.

    :return: a float for one rho, an array for an array (e.g. to ``np.argsort``).
    """
    key = np.where(np.isnan(rho), -np.inf, rho)
    return float(key) if key.ndim == 0 else key
