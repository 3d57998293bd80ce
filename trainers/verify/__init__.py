"""Prove a saved controller where it can be proven: a verdict per box of a partition of X0.

Each box of the partition gets sound reach tubes of the closed loop over the requirement's
horizon (:mod:`cegil_gym.reach`, the ``[verify]`` extra) and one of three verdicts:

* **proven**: a lower bound of rho(Phi(p_bar)) over every trace from the box is > 0. The
  bound is the project's own STL semantics evaluated on the predicates' bounds, each
  predicate taken at its lower bound where it occurs under an even number of negations
  (rho grows with it) and at its upper bound elsewhere (:func:`bound_formula`);
* **falsified**: a simulated trace from the box (through :func:`cegil_gym.rollout.rollout`:
  the centre, corners and 8 seeded uniform starts of each box of a fixed partition; while
  refining, the centre and 2 uniform starts of each open box and round) violates: a
  counter-example;
* **unknown**: neither.

With a time limit, unknown boxes are bisected along their widest side (relative to X0's)
and tried again until the time is up. The proven share is of X0's volume over its free sides.
"""

from __future__ import annotations

import dataclasses
import importlib
import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cegil_gym.deploy import Network
from cegil_gym.errors import MissingExtraError, ProblemError
from cegil_gym.problems import Box, Problem
from cegil_gym.rollout import Policy, RolloutOptions, rollout
from cegil_gym.stl import violated
from cegil_gym.stl.semantics import robustness
from cegil_gym.stl.syntax import Abs, And, Const, Formula, Implies, Neg, Not, Or, Predicate, Var

VERDICTS = ("proven", "falsified", "unknown")
CHUNK = 32
"""Boxes per compiled reachability call: one shape, so JAX compiles once (measured: 4 to 7 s
on this project's host); a call on fewer pending boxes fills up with their halves, quarters,
... while refining (:func:`_speculate`), else with copies."""
SIMULATED = 8
"""Seeded uniform starts per box of a fixed partition that the falsification simulates
besides its centre and corners."""
SIMULATED_REFINING = 2
"""The same while refining: the centre and two uniform starts per open box and round (a
box's halves get their own), and at the time limit the centre of each box left. Measured
with 25 starts per box also there: the 3,328 boxes a 60 s limit left on the training X0 (32
x 32 learner) took another 78 s."""
SIMULATION_BATCH = 4096
"""Starts per batched rollout of the falsification (a batch's traces held at once)."""


def require_extra() -> None:
    """Import the ``[verify]`` extra's packages, or say how to install them.

    :raises MissingExtraError: JAX or immrax is not installed.
    """
    for module in ("jax", "immrax"):
        try:
            importlib.import_module(module)
        except ImportError as e:
            raise MissingExtraError(
                f"{module} is not installed; the reachability analysis needs the optional "
                f'packages: pip install "cegil-gym[verify]"'
            ) from e


@dataclass(frozen=True)
class BoxVerdict:
    """The verdict on one box of X0.

    :param low: the box's lower corner (plant state, n).
    :param high: its upper corner.
    :param verdict: one of :data:`VERDICTS`.
    :param margin: the lower bound of rho over the box's tubes; None where the tubes left
        the state box or are not finite.
    :param counter_example: a start in the box whose trace violates, where falsified.
    :param robustness: that trace's rho.
    """

    low: np.ndarray
    high: np.ndarray
    verdict: str
    margin: float | None
    counter_example: np.ndarray | None = None
    robustness: float | None = None

    def volume(self, free: np.ndarray) -> float:
        """The box's volume over X0's free sides."""
        return float(np.prod((self.high - self.low)[free]))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "low": self.low.tolist(),
            "high": self.high.tolist(),
            "verdict": self.verdict,
            "margin": self.margin,
        }
        if self.counter_example is not None:
            out["counter_example"] = self.counter_example.tolist()
            finite = self.robustness is not None and np.isfinite(self.robustness)
            out["robustness"] = self.robustness if finite else None  # NaN trace: JSON null
        return out


@dataclass(frozen=True)
class Verification:
    """The verdicts on a partition of X0.

    :param problem: the problem's id.
    :param x0: the initial set that was partitioned.
    :param boxes: a verdict per box; together they cover X0.
    :param wall_time: seconds from the start of the analysis to the last verdict.
    :param first_call: seconds of the first reachability call (JAX's compilation in it).
    :param steps: control periods the tubes cover.
    """

    problem: str
    x0: Box
    boxes: tuple[BoxVerdict, ...]
    wall_time: float
    first_call: float
    steps: int

    def share(self, verdict: str) -> float:
        """The share of X0's volume (over its free sides) with ``verdict``."""
        free = ~self.x0.fixed
        total = float(np.prod((self.x0.high - self.x0.low)[free]))
        part = math.fsum(b.volume(free) for b in self.boxes if b.verdict == verdict)
        if total == 0:
            return float(all(b.verdict == verdict for b in self.boxes))
        return min(part / total, 1.0)  # the boxes' volumes carry their products' rounding

    @property
    def proven_share(self) -> float:
        return self.share("proven")

    def count(self, verdict: str) -> int:
        return sum(b.verdict == verdict for b in self.boxes)

    def to_dict(self) -> dict[str, Any]:
        """What ``--json`` prints and report.json's ``"verification"`` holds."""
        margins = [b.margin for b in self.boxes if b.verdict == "proven"]
        return {
            "problem": self.problem,
            "x0": {"low": self.x0.low.tolist(), "high": self.x0.high.tolist()},
            "steps": self.steps,
            "proven_share": self.proven_share,
            "falsified_share": self.share("falsified"),
            "counts": {v: self.count(v) for v in VERDICTS},
            "min_proven_margin": min(margins) if margins else None,
            "wall_time": self.wall_time,
            "first_call": self.first_call,
            "boxes": [b.to_dict() for b in self.boxes],
        }


def bound_formula(formula: Formula) -> tuple[Formula, list[Predicate], list[int]]:
    """``formula`` with its j-th predicate replaced by ``bound_j >= 0``, the predicates, and
    each one's polarity (+1 under an even number of negations, the left of ``->`` counting
    as one; -1 otherwise).

    rho is non-decreasing in a predicate's value of polarity +1 and non-increasing in one of
    -1 (every operator of the semantics is min, max or negation of its arguments), so the
    formula's rho with ``bound_j`` the predicate's lower bound (+1) or upper bound (-1) at
    each sample is a lower bound of rho over every trace inside those bounds. A predicate
    with a side ``abs(e)`` is first split into two without it (:func:`without_abs`).
    """
    leaves: list[Predicate] = []
    polarity: list[int] = []

    def visit(node: Formula, sign: int) -> Formula:
        if isinstance(node, Predicate) and (split := without_abs(node)) is not node:
            return visit(split, sign)
        if isinstance(node, Predicate):
            leaves.append(node)
            polarity.append(sign)
            return Predicate(Var(f"bound_{len(leaves) - 1}"), ">=", Const(0.0))
        if isinstance(node, Not):
            return Not(visit(node.arg, -sign))
        if isinstance(node, Implies):
            return Implies(visit(node.left, -sign), visit(node.right, sign))
        changes = {
            f.name: visit(value, sign)
            for f in dataclasses.fields(node)
            if isinstance(value := getattr(node, f.name), Formula)
        }
        return dataclasses.replace(node, **changes)

    return visit(formula, 1), leaves, polarity


def without_abs(predicate: Predicate) -> Formula:
    """A predicate with a side ``abs(e)`` as the formula of the same rho without it, or the
    predicate itself: ``r - |e| = min(r - e, r + e)`` and ``|e| - r = max(e - r, -e - r)``,
    so ``abs(e) <= r`` is ``e <= r and -e <= r`` and ``abs(e) >= r`` is ``e >= r or
    -e >= r`` (one side at a time; :func:`bound_formula` visits the halves again). immrax has
    no inclusion of abs (QuadRotor-v0's ``abs(x3 - 1) <= s``): an abs inside a larger
    expression stays, and immrax raises ``NotImplementedError`` on it.
    """
    smaller = predicate.op in ("<", "<=")  # rho = right - left
    for side in ("left", "right"):
        expr = getattr(predicate, side)
        if isinstance(expr, Abs):
            halves = [
                dataclasses.replace(predicate, **{side: arg}) for arg in (expr.arg, Neg(expr.arg))
            ]
            # |e| on rho's negative side (left of <=, right of >=): the minimum
            return And(*halves) if smaller == (side == "left") else Or(*halves)
    return predicate


def rho_lower_bound(
    bounded: Formula,
    polarity: Sequence[int],
    predicate_low: np.ndarray,
    predicate_high: np.ndarray,
    dt: float,
) -> np.ndarray:
    """A lower bound of rho at t = 0 per box from the predicates' bounds (B, T, L)."""
    signals = {
        f"bound_{j}": predicate_low[..., j] if sign > 0 else predicate_high[..., j]
        for j, sign in enumerate(polarity)
    }
    return np.atleast_1d(np.asarray(robustness(bounded, signals, dt), dtype=float))


def uniform_partition(low: np.ndarray, high: np.ndarray, pieces: int) -> list[tuple[Any, Any]]:
    """``pieces`` equal parts along every side of non-zero width: pieces^d boxes."""
    free = np.flatnonzero(low < high)
    edges = [np.linspace(low[i], high[i], pieces + 1) for i in free]
    boxes = []
    for index in itertools.product(range(pieces), repeat=free.size):
        lo, hi = low.copy(), high.copy()
        for axis, k in zip(free, index, strict=True):
            e = edges[list(free).index(axis)]
            lo[axis], hi[axis] = e[k], e[k + 1]
        boxes.append((lo, hi))
    return boxes


def bisect(low: np.ndarray, high: np.ndarray, scale: np.ndarray) -> list[tuple[Any, Any]]:
    """The two halves of a box across its widest side relative to ``scale`` (X0's sides)."""
    relative = np.where(scale > 0, (high - low) / np.where(scale > 0, scale, 1.0), 0.0)
    axis = int(np.argmax(relative))
    mid = (low[axis] + high[axis]) / 2
    left_high, right_low = high.copy(), low.copy()
    left_high[axis], right_low[axis] = mid, mid
    return [(low, left_high), (right_low, high)]


def _speculate(
    roots: list[tuple[Any, Any]], scale: np.ndarray, refine: bool
) -> tuple[list[tuple[Any, Any]], dict[int, tuple[int, int]]]:
    """The roots, then (when refining) their halves, quarters, ... breadth first while the
    call has room (:data:`CHUNK`): the call costs the same padded with copies, and a root
    that is not proven then needs no call of its own for its halves. Measured on a 2 x 32
    ACC learner on the published X0: 15 calls and 8 falsification rounds became 7 and 3.

    :return: the boxes and, per box that was split, the indices of its two halves.
    """
    nodes = list(roots)
    children: dict[int, tuple[int, int]] = {}
    frontier = list(range(len(nodes))) if refine else []
    while frontier:
        grown = []
        for i in frontier:
            if len(nodes) + 2 > CHUNK:
                return nodes, children
            children[i] = (len(nodes), len(nodes) + 1)
            nodes.extend(bisect(*nodes[i], scale))
            grown.extend(children[i])
        frontier = grown
    return nodes, children


def _resolve(
    roots: int,
    nodes: list[tuple[Any, Any]],
    children: dict[int, tuple[int, int]],
    margins: list[float | None],
) -> tuple[list[tuple[Any, Any, float]], list[tuple[Any, Any, float | None]]]:
    """Split the first ``roots`` boxes of a call into proven boxes and open ones: a box that
    is not proven stands for its two halves where they were in the call too."""
    proven, open_boxes = [], []
    stack = list(range(roots))
    while stack:
        i = stack.pop()
        lo, hi = nodes[i]
        margin = margins[i]
        if margin is not None and margin > 0:
            proven.append((lo, hi, margin))
        elif i in children:
            stack.extend(children[i])
        else:
            open_boxes.append((lo, hi, margin))
    return proven, open_boxes


def simulation_starts(
    low: np.ndarray, high: np.ndarray, rng: np.random.Generator, uniform: int, corners: bool
) -> np.ndarray:
    """The starts the falsification tries in a box: its centre, its corners (over at most
    six free sides) if ``corners``, and ``uniform`` seeded uniform starts."""
    free = np.flatnonzero(low < high)
    starts = [(low + high) / 2]
    if corners and free.size <= 6:
        for corner in itertools.product((0, 1), repeat=free.size):
            point = low.copy()
            point[free] = np.where(np.array(corner, dtype=bool), high[free], low[free])
            starts.append(point)
    starts.extend(rng.uniform(low, high, size=(uniform, low.size)))
    return np.array(starts)


def falsify_boxes(
    policy: Policy,
    problem: Problem,
    boxes: Sequence[tuple[np.ndarray, np.ndarray]],
    previous_action: np.ndarray,
    rng: np.random.Generator,
    uniform: int = SIMULATED,
    corners: bool = True,
) -> list[tuple[np.ndarray, float]]:
    """The worst simulated start of each box and its rho (the project's own rollout)."""
    starts = [simulation_starts(lo, hi, rng, uniform, corners) for lo, hi in boxes]
    owner = np.repeat(np.arange(len(boxes)), [len(s) for s in starts])
    flat = np.concatenate(starts)
    rho = np.empty(len(flat))
    for i in range(0, len(flat), SIMULATION_BATCH):
        chunk = flat[i : i + SIMULATION_BATCH]
        prevs = np.tile(previous_action, (len(chunk), 1))
        traces = rollout(
            policy, problem, chunk, RolloutOptions(robustness=True), previous_actions=prevs
        )
        rho[i : i + len(chunk)] = [t.robustness for t in traces]
    rho = np.where(np.isnan(rho), -np.inf, rho)  # a NaN rho violates (stl.violated)
    worst = []
    for k in range(len(boxes)):
        index = np.flatnonzero(owner == k)
        j = index[int(np.argmin(rho[index]))]
        worst.append((flat[j], float(rho[j])))
    return worst


def verify(
    network: Network,
    policy: Policy,
    problem: Problem,
    x0: Box,
    *,
    partition: int | None = None,
    time_limit: float | None = None,
    seed: int = 0,
) -> Verification:
    """Verdicts on a partition of ``x0`` for the closed loop of ``network`` on ``problem``.

    :param network: the controller whose tubes are computed.
    :param policy: the same controller as the simulator runs it (falsification).
    :param problem: a problem with :attr:`~cegil_gym.problems.Problem.reachability`.
    :param x0: the initial set (inside the state box).
    :param partition: pieces per free side of a fixed uniform partition, no refinement.
    :param time_limit: seconds for the adaptive refinement (from X0 as one box).
    :param seed: seed of the falsification's uniform starts.
    :raises ProblemError: the problem has no reachability model.
    """
    if problem.reachability is None:
        raise ProblemError(f"problem {problem.id!r} gives no reachability model (Reachability)")
    from cegil_gym import reach  # the [verify] extra: JAX and immrax

    started = time.perf_counter()
    model = problem.reachability
    steps = model.steps or problem.episode_steps
    substeps = problem.substeps
    bounded, predicates, polarity = bound_formula(problem.spec.instantiate())
    signals = model.signals or problem.spec.signals
    previous_action = np.zeros(problem.action_dim)  # the env's and rollout's u_{-1}
    low = np.concatenate([x0.low, previous_action])
    high = np.concatenate([x0.high, previous_action])
    run = reach.make_reach(
        network,
        model.substep,
        substeps,
        [reach.predicate_function(p, signals) for p in predicates],
        problem.state_box.low,
        problem.state_box.high,
        low < high,
        steps,
    )
    n = problem.state_dim
    scale = high - low
    rng = np.random.default_rng(seed)
    pending = uniform_partition(low, high, partition or 1)
    done: list[BoxVerdict] = []
    first_call = None
    while pending:
        if time_limit is not None and time.perf_counter() - started > time_limit:
            break
        roots, pending = pending[:CHUNK], pending[CHUNK:]
        nodes, children = _speculate(roots, scale, refine=partition is None)
        padded = nodes + [nodes[-1]] * (CHUNK - len(nodes))
        call = time.perf_counter()
        tubes = run(np.array([b[0] for b in padded]), np.array([b[1] for b in padded]))
        first_call = first_call or time.perf_counter() - call
        lower = rho_lower_bound(
            bounded, polarity, tubes.predicate_low, tubes.predicate_high, problem.dt
        )
        margins = [float(m) if ok else None for m, ok in zip(lower, tubes.inside, strict=False)]
        proven, open_boxes = _resolve(len(roots), nodes, children, margins)
        done.extend(BoxVerdict(lo[:n], hi[:n], "proven", m) for lo, hi, m in proven)
        if not open_boxes:
            continue
        refining = partition is None
        worst = falsify_boxes(
            policy, problem, [(lo[:n], hi[:n]) for lo, hi, _ in open_boxes], previous_action, rng,
            SIMULATED_REFINING if refining else SIMULATED, corners=not refining,
        )  # fmt: skip
        for (lo, hi, m), (start, rho) in zip(open_boxes, worst, strict=True):
            if violated(rho):
                done.append(BoxVerdict(lo[:n], hi[:n], "falsified", m, start, rho))
            elif partition is None:
                pending.extend(bisect(lo, hi, scale))
            else:
                done.append(BoxVerdict(lo[:n], hi[:n], "unknown", m))
    if pending:  # the time is up: the centre of each box left is simulated, then unknown
        worst = falsify_boxes(
            policy, problem, [(lo[:n], hi[:n]) for lo, hi in pending], previous_action, rng,
            uniform=0, corners=False,
        )  # fmt: skip
        for (lo, hi), (start, rho) in zip(pending, worst, strict=True):
            bad = violated(rho)
            done.append(
                BoxVerdict(
                    lo[:n], hi[:n], "falsified" if bad else "unknown", None,
                    start if bad else None, rho if bad else None,
                )
            )  # fmt: skip
    return Verification(
        problem=problem.id,
        x0=x0,
        boxes=tuple(done),
        wall_time=time.perf_counter() - started,
        first_call=first_call or 0.0,
        steps=steps,
    )
