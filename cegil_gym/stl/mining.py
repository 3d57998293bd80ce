"""Mining a monotone PSTL formula: the Pareto front of its validity domain, volumes, sigma.

A valuation p is *valid* for a set of traces iff every trace satisfies Phi(p) (the minimum
over traces of rho(Phi(p)) at t = 0 is >= 0), else *False*. For a monotone formula the valid
set is closed towards the easier end of every parameter (``direction`` +1: larger is
easier), so along any line parallel to one parameter it is an interval reaching the easy
end. :func:`mine_front` finds where that interval starts by bisection (as Breach's
``GetPropParamBin``), for every point of a grid over the other parameters at once: each
bisection step is one robustness call with K = the number of grid points.

The False domain inside the box is then approximated from below by the union of the boxes
spanned by the hard corner and each front point (the staircase of docs/design.md, "Judging
controllers"); :func:`false_volume` computes the exact volume of that union as a hypervolume
(moocore), and :func:`similarity_from_fronts` is the paper's sigma (Definition 1).

>>> from cegil_gym.flying_robot.requirement import flying_robot_requirement
>>> spec = flying_robot_requirement()
>>> y = 6.0 * np.exp(-np.arange(100) * 0.05)
>>> front = mine_front(spec, {"y": y[None]}, dt=0.05, grid=5)
>>> front.points.shape, front.bisected
((30, 3), 's_st')
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from cegil_gym.stl.pstl import PSTLParameter, PSTLSpec
from cegil_gym.stl.semantics import robustness

Signals = Mapping[str, ArrayLike | Sequence[np.ndarray]]
"""Signals as the engine takes them: name -> (T,), (B, T) or a list of B 1-D arrays."""

Traces = Signals | Sequence[np.ndarray] | np.ndarray
"""Signals, or state traces (a list of (T_i, n) arrays or one (B, T, n) array)."""


@dataclass(frozen=True, eq=False)
class ParetoFront:
    """The boundary of the validity domain of a monotone PSTL formula for a set of traces.

    Point i is a grid point of the non-bisected parameters completed with the least-easy
    valid value of the bisected one (within ``tol``, on the valid side). Where no value in
    range is valid, the point sits at the easy end and ``unsatisfiable[i]`` is True.

    :param names: parameter names, the columns of ``points``.
    :param points: front points, shape (M, P).
    :param unsatisfiable: grid points with no valid value in range, shape (M,).
    :param low: lower corner of the mined box, shape (P,); a parameter with ``low == high``
        is held fixed there (a slice), and volumes are taken over the others.
    :param high: upper corner of the mined box, shape (P,).
    :param directions: +1 (larger is easier) or -1 per parameter, shape (P,).
    :param bisected: name of the parameter found by bisection.
    :param tol: bisection tolerance, in units of the bisected parameter.
    """

    names: tuple[str, ...]
    points: np.ndarray
    unsatisfiable: np.ndarray
    low: np.ndarray
    high: np.ndarray
    directions: np.ndarray
    bisected: str
    tol: float

    @property
    def false_volume(self) -> float:
        """Volume of the union of the boxes [hard corner, p_i]: vol(False) from below."""
        return false_volume(self.points, self.low, self.high, self.directions)

    def is_false(self, valuations: ArrayLike) -> np.ndarray:
        """Whether valuations (..., P) lie in the union of the boxes [hard corner, p_i].

        That union is the False domain as :attr:`false_volume` measures it (e.g. to draw it).
        """
        harder = np.asarray(valuations, dtype=float)[..., None, :] * self.directions
        return (harder <= self.points * self.directions).all(axis=-1).any(axis=-1)

    @property
    def grid(self) -> np.ndarray:
        """The grid points: ``points`` without the bisected column, shape (M, P - 1)."""
        return np.delete(self.points, self.names.index(self.bisected), axis=1)

    def slice(self, name: str, value: float) -> ParetoFront:
        """The front of the points whose parameter ``name`` equals ``value`` (a grid value).

        The result holds ``name`` fixed, so its volume is over the remaining parameters.
        """
        if name == self.bisected:
            raise ValueError(f"cannot slice along the bisected parameter {name!r}")
        k = self.names.index(name)
        keep = np.isclose(self.points[:, k], value)
        if not keep.any():
            grid_values = np.unique(self.points[:, k])
            raise ValueError(f"{name} = {value} is not a grid value; grid: {grid_values}")
        low, high = self.low.copy(), self.high.copy()
        low[k] = high[k] = value
        points = self.points[keep].copy()
        points[:, k] = value
        return ParetoFront(
            self.names,
            points,
            self.unsatisfiable[keep],
            low,
            high,
            self.directions,
            self.bisected,
            self.tol,
        )

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (``report.json``); :meth:`from_dict` reads it back."""
        return {
            "names": list(self.names),
            "points": self.points.tolist(),
            "unsatisfiable": self.unsatisfiable.tolist(),
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "directions": self.directions.tolist(),
            "bisected": self.bisected,
            "tol": self.tol,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ParetoFront:
        """Read a front written by :meth:`to_dict`."""
        return cls(
            names=tuple(data["names"]),
            points=np.asarray(data["points"], dtype=float).reshape(-1, len(data["names"])),
            unsatisfiable=np.asarray(data["unsatisfiable"], dtype=bool),
            low=np.asarray(data["low"], dtype=float),
            high=np.asarray(data["high"], dtype=float),
            directions=np.asarray(data["directions"], dtype=int),
            bisected=data["bisected"],
            tol=float(data["tol"]),
        )


def trace_signals(spec: PSTLSpec, traces: Traces) -> Signals:
    """The engine's signals for ``traces``: kept as they are if already signals, else
    ``spec.signals`` of the state traces (a list per signal when their lengths differ).

    :param spec: the requirement, which maps states to signals.
    :param traces: signals, or state traces (list of (T_i, n) arrays or a (B, T, n) array).
    """
    if isinstance(traces, Mapping):
        return traces
    if isinstance(traces, np.ndarray):
        return spec.signals(traces)
    if len(traces) == 0:
        raise ValueError("no traces")
    if len({len(s) for s in traces}) == 1:
        return spec.signals(np.stack(traces))
    per_trace = [spec.signals(np.asarray(s)) for s in traces]
    return {name: [p[name] for p in per_trace] for name in per_trace[0]}


def default_grid(spec: PSTLSpec, bisect: str, resolution: int) -> dict[str, np.ndarray]:
    """``resolution`` evenly spaced values over each non-bisected parameter's range, plus its
    default, so that the training valuation p_bar is a grid point (exact slices through it).

    :param spec: the requirement.
    :param bisect: the bisected parameter, which gets no grid.
    :param resolution: values per parameter, >= 2 (both ends of the range included).
    """
    if resolution < 2:
        raise ValueError(f"resolution must be >= 2, got {resolution}")
    return {
        p.name: np.union1d(np.linspace(p.low, p.high, resolution), [p.default])
        for p in spec.parameters
        if p.name != bisect
    }


def _min_robustness(
    spec: PSTLSpec, signals: Signals, dt: float, valuations: Mapping[str, np.ndarray]
) -> np.ndarray:
    """min over traces of rho(Phi(p)) at t = 0 for K valuations (name -> (K,)), shape (K,)."""
    rho = np.asarray(robustness(spec.formula, signals, dt, valuations))
    return rho.reshape(len(next(iter(valuations.values()))), -1).min(axis=1)


def _tile(valuations: Mapping[str, np.ndarray], reps: int) -> dict[str, np.ndarray]:
    return {name: np.tile(v, reps) for name, v in valuations.items()}


def _bisect(
    spec: PSTLSpec,
    signals: Signals,
    dt: float,
    fixed: Mapping[str, np.ndarray],
    target: PSTLParameter,
    tol: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Per grid point, the least-easy valid value of ``target`` and whether none is in range.

    :param fixed: the other parameters' values at each of the G grid points, name -> (G,);
        empty for a spec of one parameter, whose "grid" is one point.
    :return: values (G,), on the valid side within ``tol`` (the easy end where none is
        valid), and the (G,) mask of grid points with no valid value.
    """
    size = len(next(iter(fixed.values()))) if fixed else 1
    hard, easy = (target.low, target.high) if target.direction > 0 else (target.high, target.low)
    ends = _min_robustness(
        spec, signals, dt, {**_tile(fixed, 2), target.name: np.repeat([hard, easy], size)}
    )
    valid_at_hard, valid_at_easy = ends[:size] >= 0, ends[size:] >= 0
    bad, good = np.full(size, hard), np.full(size, easy)  # invalid / valid ends of the bracket
    active = np.flatnonzero(~valid_at_hard & valid_at_easy)
    if active.size:
        steps = math.ceil(math.log2(abs(easy - hard) / tol)) if abs(easy - hard) > tol else 0
        subset = {name: v[active] for name, v in fixed.items()}
        for _ in range(steps):
            mid = (bad[active] + good[active]) / 2
            ok = _min_robustness(spec, signals, dt, {**subset, target.name: mid}) >= 0
            good[active] = np.where(ok, mid, good[active])
            bad[active] = np.where(ok, bad[active], mid)
    good[valid_at_hard] = hard
    return good, ~valid_at_easy


def mine_front(
    spec: PSTLSpec,
    traces: Traces,
    dt: float,
    *,
    bisect: str | None = None,
    grid: int | Mapping[str, ArrayLike] = 17,
    tol: float | None = None,
) -> ParetoFront:
    """The Pareto front of the validity domain of ``spec`` for ``traces``, by bisection.

    Costs 2 + ceil(log2(range / tol)) robustness calls, each over all grid points at once.

    :param spec: a monotone PSTL requirement; its parameters give the box and directions.
    :param traces: signals as the engine takes them, or state traces (see :data:`Traces`).
    :param dt: sample period of the traces in seconds.
    :param bisect: the parameter found by bisection (default: the last one).
    :param grid: values per non-bisected parameter (name -> 1-D array), or the number of
        evenly spaced values per range (:func:`default_grid`). A parameter given a single
        value is held fixed there: the front is then a slice.
    :param tol: bisection tolerance (default: 1/1000 of the bisected parameter's range).
    """
    signals = trace_signals(spec, traces)
    bisect = spec.names[-1] if bisect is None else bisect
    j = spec.names.index(bisect)
    values = default_grid(spec, bisect, grid) if isinstance(grid, int) else grid
    others = [name for name in spec.names if name != bisect]
    if set(values) != set(others):
        raise ValueError(f"the grid needs values for exactly {others}, got {sorted(values)}")
    mesh = np.meshgrid(*(np.asarray(values[n], dtype=float).ravel() for n in others), indexing="ij")
    fixed = {name: m.ravel() for name, m in zip(others, mesh, strict=True)}
    target = spec.parameters[j]
    tol = (target.high - target.low) / 1000 if tol is None else tol
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    boundary, unsatisfiable = _bisect(spec, signals, dt, fixed, target, tol)

    points = np.empty((len(boundary), len(spec.names)))
    for name, column in fixed.items():
        points[:, spec.names.index(name)] = column
    points[:, j] = boundary
    low = np.array([p.low for p in spec.parameters])
    high = np.array([p.high for p in spec.parameters])
    for name in others:  # a single grid value holds its parameter fixed
        if np.unique(fixed[name]).size == 1:
            low[spec.names.index(name)] = high[spec.names.index(name)] = fixed[name][0]
    return ParetoFront(
        names=spec.names,
        points=points,
        unsatisfiable=unsatisfiable,
        low=low,
        high=high,
        directions=np.array([p.direction for p in spec.parameters]),
        bisected=bisect,
        tol=float(tol),
    )


def false_volume(
    points: ArrayLike, low: ArrayLike, high: ArrayLike, directions: ArrayLike
) -> float:
    """Exact volume of the union of the boxes spanned by the hard corner and each point.

    The hard corner has ``low`` where the direction is +1 and ``high`` where it is -1.
    Flipping the -1 axes makes every box [ref, z_i] with ref the componentwise minimum, so
    the union's volume is the hypervolume of the z_i in the maximise sense. Dimensions with
    ``low == high`` (fixed parameters) are left out; points are clipped to the box.

    :param points: (M, P) valuations (M may be 0).
    :param low: (P,) lower corner of the box.
    :param high: (P,) upper corner.
    :param directions: (P,) +1 or -1.
    """
    import moocore

    low, high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    directions = np.asarray(directions)
    free = low < high
    if not free.any():
        raise ValueError("the box has no free dimension, so no volume")
    points = np.clip(np.asarray(points, dtype=float).reshape(-1, low.size), low, high)
    oriented = (points * directions)[:, free]
    ref = np.where(directions > 0, low, -high)[free]
    if len(oriented) == 0:
        return 0.0
    return float(moocore.hypervolume(oriented, ref=ref, maximise=True))


def similarity_from_fronts(expert: ParetoFront, learner: ParetoFront) -> float:
    """sigma(C, N) = vol(False(N)) / vol(False(C)) (Definition 1), fronts on one grid.

    :param expert: the front of the nominal controller C.
    :param learner: the front of the network N, mined on the same grid and box.
    """
    same = (
        expert.names == learner.names
        and expert.bisected == learner.bisected
        and np.array_equal(expert.low, learner.low)
        and np.array_equal(expert.high, learner.high)
        and np.array_equal(expert.directions, learner.directions)
        and np.array_equal(expert.grid, learner.grid)
    )
    if not same:
        raise ValueError("the two fronts were not mined on the same grid and box")
    reference = expert.false_volume
    if reference <= 0:
        raise ValueError("the expert's False domain has volume 0: sigma is undefined")
    return learner.false_volume / reference


def similarity(
    expert_traces: Traces,
    learner_traces: Traces,
    spec: PSTLSpec,
    dt: float,
    **mining: Any,
) -> float:
    """sigma(C, N) from traces of both controllers, their fronts mined on one grid.

    :param expert_traces: traces of the nominal controller C (see :data:`Traces`).
    :param learner_traces: traces of the network N.
    :param spec: the requirement.
    :param dt: sample period in seconds.
    :param mining: keyword arguments of :func:`mine_front` (bisect, grid, tol).
    """
    return similarity_from_fronts(
        mine_front(spec, expert_traces, dt, **mining),
        mine_front(spec, learner_traces, dt, **mining),
    )


def check_monotone(
    spec: PSTLSpec, traces: Traces, dt: float, n_samples: int = 256, seed: int = 0
) -> bool:
    """Check on sampled valuation pairs that satisfaction is monotone as the spec declares.

    Each pair (p, p') has p uniform in the box and p' uniform between p and the easy corner;
    a trace that satisfies Phi(p) but not Phi(p') disproves the declared directions, and
    mining by bisection would then be wrong. Warns (``UserWarning``) on a violation.

    :param spec: the requirement.
    :param traces: signals or state traces (see :data:`Traces`).
    :param dt: sample period in seconds.
    :param n_samples: number of pairs, all checked in one robustness call.
    :param seed: seed of the sampled valuations.
    :return: True if no pair violates monotonicity.
    """
    rng = np.random.default_rng(seed)
    low = np.array([p.low for p in spec.parameters])
    high = np.array([p.high for p in spec.parameters])
    easy = np.where([p.direction > 0 for p in spec.parameters], high, low)
    harder = rng.uniform(low, high, size=(n_samples, low.size))
    easier = harder + rng.uniform(size=harder.shape) * (easy - harder)
    both = np.concatenate([harder, easier])
    rho = np.asarray(
        robustness(
            spec.formula,
            trace_signals(spec, traces),
            dt,
            dict(zip(spec.names, both.T, strict=True)),
        )
    ).reshape(2 * n_samples, -1)
    broken = (rho[:n_samples] >= 0) & (rho[n_samples:] < 0)
    if broken.any():
        pair, trace = np.argwhere(broken)[0]
        warnings.warn(
            f"{spec.formula} is not monotone as declared (directions {spec.directions}): "
            f"trace {trace} satisfies it at {_valuation(spec, harder[pair])} "
            f"but not at the easier {_valuation(spec, easier[pair])}",
            stacklevel=2,
        )
    return not broken.any()


def _valuation(spec: PSTLSpec, values: np.ndarray) -> dict[str, float]:
    return {name: round(float(v), 4) for name, v in zip(spec.names, values, strict=True)}
