"""``falsify``: search the initial set for closed-loop traces that violate the requirement.

The objective is rho(Phi(p_bar)) at t = 0 of the learner's closed loop from x0 in X0, to be
minimised; a trace with rho < 0 is a counter-example. The budget is counted in simulations
(closed-loop episodes), as falsification tools are compared (ARCH-COMP). Candidates are
evaluated in batches through the vector env. Methods:

* ``global-nelder-mead`` (Breach's default): the corners of X0 and quasi-random Sobol points
  first, then Nelder-Mead from the best points found, each run restarted from the next best
  when it converges, several runs advanced together in batches;
* ``cmaes``: CMA-ES (the ``cma`` package) with one generation per batch;
* ``cross-entropy`` (the default): a rare-event search, batches drawn from kernels around
  the lowest-rho starts so far mixed with uniform starts (:func:`_cross_entropy`);
* ``random``: uniform sampling, the baseline.

The search runs on the free dimensions of X0 scaled to [0, 1]^d.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Generator, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import qmc
from tqdm.auto import tqdm

from cegil_gym.errors import ConfigurationError, ProblemError
from cegil_gym.problems import Box, Problem
from cegil_gym.rollout import Policy, RolloutOptions, Trajectory, rollout
from cegil_gym.stl import violated, worst_first

METHODS = ("cross-entropy", "global-nelder-mead", "cmaes", "random")
DEFAULT_METHOD = "cross-entropy"
"""The trainer's and the command line's falsifier (BENCHMARKS.md, "Falsification")."""


@dataclass(frozen=True)
class FalsificationResult:
    """What a falsification run found.

    :param counter_examples: every trace with rho < 0, worst (lowest rho) first.
    :param simulations: closed-loop simulations spent.
    :param starts: every initial state tried, (simulations, 6), in order.
    :param robustness: rho of each of them, (simulations,).
    """

    counter_examples: list[Trajectory]
    simulations: int
    starts: np.ndarray
    robustness: np.ndarray

    @property
    def min_robustness(self) -> float:
        """The lowest rho found (inf if nothing was simulated)."""
        return float(self.robustness.min()) if self.robustness.size else float("inf")


def from_unit(x0: Box, u: np.ndarray) -> np.ndarray:
    """Points of [0, 1]^d over X0's d free dimensions (n, d) -> states (n, dim) in X0."""
    free = ~x0.fixed
    states = np.tile(x0.low, (len(u), 1))
    states[:, free] += np.clip(u, 0.0, 1.0) * (x0.high - x0.low)[free]
    return states


def to_unit(x0: Box, states: np.ndarray) -> np.ndarray:
    """States (n, dim) in X0 -> their points of [0, 1]^d over X0's d free dimensions, (n, d);
    the inverse of :func:`from_unit`."""
    free = ~x0.fixed
    return (states[:, free] - x0.low[free]) / (x0.high - x0.low)[free]


class _Budget(Exception):
    """Raised inside an optimiser's callback when the budget or the requested count is hit."""


class _Objective:
    """Simulates batches of points of [0, 1]^d and keeps every start, rho and counter-example."""

    def __init__(
        self,
        policy: Policy,
        problem: Problem,
        params: Mapping[str, float] | None,
        budget: int,
        stop_after: int | None,
        bar: Any,
    ):
        self.policy, self.problem, self.x0, self.params = policy, problem, problem.x0, params
        self.budget, self.stop_after = budget, stop_after
        self.bar = bar
        self.free = ~self.x0.fixed
        self.starts: list[np.ndarray] = []
        self.rho: list[float] = []
        self.counter_examples: list[Trajectory] = []

    @property
    def used(self) -> int:
        return len(self.rho)

    @property
    def done(self) -> bool:
        enough = self.stop_after is not None and len(self.counter_examples) >= self.stop_after
        return enough or self.used >= self.budget

    def __call__(self, u: np.ndarray) -> np.ndarray:
        """rho of each point (n, d); only the points within the budget are simulated."""
        u = np.atleast_2d(u)[: self.budget - self.used]
        if len(u) == 0:
            raise _Budget
        options = RolloutOptions(robustness=True, params=self.params)
        trajectories = rollout(self.policy, self.problem, from_unit(self.x0, u), options)
        rho = np.array([t.robustness for t in trajectories])
        self.starts.extend(t.initial_state for t in trajectories)
        self.rho.extend(rho.tolist())
        bad = violated(rho)
        self.counter_examples.extend(t for t, v in zip(trajectories, bad, strict=True) if v)
        self.bar.update(len(rho))
        self.bar.set_postfix(cex=len(self.counter_examples), min_rho=f"{min(self.rho):.3g}")
        # A NaN rho (a violation: a non-finite signal, or an episode that left the state
        # box) is the searches' best lead, not a value their comparisons skip.
        return worst_first(rho)

    def result(self) -> FalsificationResult:
        cex = sorted(self.counter_examples, key=lambda t: worst_first(t.robustness))
        starts = np.array(self.starts).reshape(-1, self.x0.dim)
        return FalsificationResult(cex, self.used, starts, np.array(self.rho))


def _random(f: _Objective, rng: np.random.Generator, batch_size: int) -> None:
    d = int(f.free.sum())
    while not f.done:
        f(rng.uniform(size=(batch_size, d)))


def corners(d: int) -> np.ndarray:
    """The 2^d corners of [0, 1]^d, (2^d, d)."""
    return np.array(np.meshgrid(*[[0.0, 1.0]] * d, indexing="ij")).reshape(d, -1).T


def _global_nelder_mead(f: _Objective, rng: np.random.Generator, batch_size: int) -> None:
    d = int(f.free.sum())
    vertices = corners(d)
    # About a third of the budget for the global phase, a power of 2 to keep Sobol's balance.
    m = int(np.log2(max(batch_size, f.budget // 3 - len(vertices), 1)))
    sobol = qmc.Sobol(d, scramble=True, seed=rng).random_base2(m)
    phase1 = np.concatenate([vertices, sobol])
    for start in range(0, len(phase1), batch_size):
        if f.done:
            return
        f(phase1[start : start + batch_size])
    # Nelder-Mead from the best points in turn, several at a time (lockstep_width).
    seeds = to_unit(f.x0, np.array(f.starts))[np.argsort(worst_first(np.array(f.rho)))]
    _lockstep(f, iter(seeds), lockstep_width(f.budget - f.used))


LOCAL_RUNS = (8, 32)
"""The fewest and the most Nelder-Mead runs advanced together (:func:`lockstep_width`)."""
SIMULATIONS_PER_RUN = 40
"""The least that the lockstep phase's budget gives each of its runs on average."""


def lockstep_width(budget: int) -> int:
    """How many Nelder-Mead runs to advance together with ``budget`` simulations left.

    One batched simulation per step, so wider is faster, but each run gets fewer steps: between
    :data:`LOCAL_RUNS`, one run per :data:`SIMULATIONS_PER_RUN` of the budget (what lockstep
    and width changed: docs/design.md, "Why the defaults are what they are").
    """
    low, high = LOCAL_RUNS
    return int(np.clip(budget // SIMULATIONS_PER_RUN, low, high))


# A Nelder-Mead run as a coroutine: it yields the next point to simulate and is sent its rho.
_Run = Generator[np.ndarray, float, None]


def _simplex(centre: np.ndarray, size: float) -> np.ndarray:
    """A simplex of side ``size`` at ``centre``, pointing into [0, 1]^d."""
    steps = np.where(centre + size <= 1.0, size, -size)
    return np.vstack([centre, centre + np.diag(steps)])


def nelder_mead(
    x0: np.ndarray, size: float = 0.1, xatol: float = 1e-3, fatol: float = 1e-4
) -> _Run:
    """Nelder-Mead (standard coefficients 1, 2, 1/2, 1/2) in [0, 1]^d, as a coroutine.

    Yields each point to evaluate and receives its value through ``send``, so that many runs
    can share batched simulations. Points are clipped to the box, as SciPy's bounded
    Nelder-Mead does. Returns when the simplex is within ``xatol`` of its best vertex and
    the values within ``fatol`` of its best value (SciPy's test).

    :param x0: the start, a vertex of the first simplex of side ``size`` (pointing inwards).
    """
    simplex = _simplex(x0, size)
    values = np.empty(len(simplex))
    for i, vertex in enumerate(simplex):
        values[i] = yield vertex
    while True:
        order = np.argsort(values, kind="stable")
        simplex, values = simplex[order], values[order]
        if np.abs(simplex[1:] - simplex[0]).max() <= xatol and values[-1] - values[0] <= fatol:
            return
        centroid = simplex[:-1].mean(axis=0)
        worst = simplex[-1]
        reflected = np.clip(2 * centroid - worst, 0.0, 1.0)
        f_reflected = yield reflected
        if f_reflected < values[0]:
            expanded = np.clip(3 * centroid - 2 * worst, 0.0, 1.0)
            f_expanded = yield expanded
            if f_expanded < f_reflected:
                simplex[-1], values[-1] = expanded, f_expanded
            else:
                simplex[-1], values[-1] = reflected, f_reflected
        elif f_reflected < values[-2]:
            simplex[-1], values[-1] = reflected, f_reflected
        else:
            outside = f_reflected < values[-1]
            # Halfway to the unclipped reflection (outside) or to the worst vertex (inside).
            contracted = np.clip(
                centroid + (centroid - worst if outside else worst - centroid) / 2, 0.0, 1.0
            )
            f_contracted = yield contracted
            if f_contracted <= f_reflected if outside else f_contracted < values[-1]:
                simplex[-1], values[-1] = contracted, f_contracted
            else:  # shrink towards the best vertex
                for i in range(1, len(simplex)):
                    simplex[i] = (simplex[0] + simplex[i]) / 2
                    values[i] = yield simplex[i]


def _lockstep(f: _Objective, seeds: Iterator[np.ndarray], width: int) -> None:
    """Nelder-Mead from each seed in turn, ``width`` runs at a time; each step simulates the
    pending point of every run in one batch. A run gives way to the next seed when it
    converges or has spent 200 d simulations (SciPy's default cap)."""
    cap = 200 * int(f.free.sum())

    def start() -> list[tuple[_Run, np.ndarray, int]]:
        seed = next(seeds, None)
        if seed is None:
            return []
        run = nelder_mead(seed)
        return [(run, next(run), 1)]

    runs = [r for _ in range(width) for r in start()]
    while runs and not f.done:
        rho = f(np.array([point for _, point, _ in runs]))
        following = []
        for (run, _, spent), value in zip(runs, rho, strict=False):
            if spent < cap:
                try:
                    following.append((run, run.send(float(value)), spent + 1))
                    continue
                except StopIteration:
                    pass
            following.extend(start())
        runs = following


def _cmaes(f: _Objective, rng: np.random.Generator, batch_size: int) -> None:
    import cma

    d = int(f.free.sum())
    while not f.done:
        es = cma.CMAEvolutionStrategy(
            rng.uniform(0.2, 0.8, d),
            0.3,
            {
                "bounds": [0.0, 1.0],
                "popsize": batch_size,
                "seed": int(rng.integers(2**31)),
                "verbose": -9,
            },
        )
        while not (f.done or es.stop()):
            candidates = np.array(es.ask())
            rho = f(candidates)
            if len(rho) < len(candidates):
                return
            es.tell(list(candidates), rho.tolist())


def _cross_entropy(f: _Objective, rng: np.random.Generator, batch_size: int) -> None:
    """The cross-entropy method with a kernel density of the elite and a defensive share.

    Rare violations of a nearly good network are needles: rho jumps from about +1 to -25 at
    their edge, so no search that descends rho leads into them, and one that converges onto
    rho's minimum spends its budget beside them. What rho does tell is the neighbourhood:
    the violating starts lie within about 0.1 (X0 scaled to [0, 1]^d) of the lowest-rho
    starts (docs/design.md, "The falsifier"). So each batch after a first Latin hypercube is
    drawn (Rubinstein's cross-entropy method, as S-TaLiRo's, with a non-parametric density)
    from a mixture: :data:`EXPLORATION` of it uniform over X0 (a defensive share, so that no
    region is ever left unsampled), the rest Gaussian kernels around starts drawn from the
    elite, the :data:`ELITE` share of every start simulated so far with the lowest rho (at
    least :data:`SMALLEST_ELITE`); a kernel's scale per dimension is the elite's spread,
    within :data:`KERNEL_SCALE`. Once a counter-example is found it is among the elite, and
    the kernels sample its neighbourhood for more.
    """
    d = int(f.free.sum())
    f(qmc.LatinHypercube(d, seed=rng).random(batch_size))
    uniform = round(EXPLORATION * batch_size)
    tried = np.zeros((0, d))  # every start so far in [0, 1]^d, extended by each new batch
    while not f.done:
        tried = np.concatenate([tried, to_unit(f.x0, np.array(f.starts[len(tried) :]))])
        elite = np.argsort(worst_first(np.array(f.rho)), kind="stable")
        elite = elite[: max(SMALLEST_ELITE, int(ELITE * f.used))]
        scale = np.clip(tried[elite].std(axis=0), *KERNEL_SCALE)
        centres = tried[rng.choice(elite, batch_size - uniform)]
        kernels = _reflect(centres + scale * rng.standard_normal(centres.shape))
        f(np.concatenate([kernels, rng.uniform(size=(uniform, d))]))


ELITE = 0.02
"""Share of the starts simulated so far, those of lowest rho, around which the kernels sample."""
SMALLEST_ELITE = 8
KERNEL_SCALE = (0.03, 0.1)
"""The least and the most standard deviation of the kernels in X0 scaled to [0, 1]^d; 0.1 is
the distance within which the violating starts of seed 0's rare networks lay from the
lowest-rho starts."""
EXPLORATION = 0.25
"""Share of each batch drawn uniformly from X0."""


def _reflect(u: np.ndarray) -> np.ndarray:
    """Points folded back into [0, 1] at its faces (a symmetric proposal stays symmetric)."""
    folded = np.mod(u, 2.0)
    return np.where(folded > 1.0, 2.0 - folded, folded)


_SEARCH: dict[str, Callable[[_Objective, np.random.Generator, int], None]] = {
    "cross-entropy": _cross_entropy,
    "global-nelder-mead": _global_nelder_mead,
    "cmaes": _cmaes,
    "random": _random,
}


def falsify(
    policy: Policy,
    problem: Problem,
    *,
    params: Mapping[str, float] | None = None,
    budget: int = 300,
    method: str = DEFAULT_METHOD,
    batch_size: int = 64,
    stop_after: int | None = None,
    seed: int | Sequence[int] = 0,
    progress: bool = False,
) -> FalsificationResult:
    """Minimise rho(Phi(params)) of ``policy``'s closed loop over the problem's X0.

    :param policy: the controller under test (any object with SB3's ``predict``).
    :param problem: the plant, X0 (its fixed dimensions stay fixed) and the requirement.
    :param params: the valuation (default p_bar).
    :param budget: the most closed-loop simulations to spend.
    :param method: one of :data:`METHODS`.
    :param batch_size: candidates simulated together (vector env).
    :param stop_after: stop once this many counter-examples are found (default: spend the
        budget).
    :param seed: seeds the search's draws (an int or a sequence of ints, as NumPy takes).
    :param progress: show a progress bar over the simulations.
    :return: every falsifying trace, worst first, and the simulations used.
    """
    if method not in _SEARCH:
        raise ConfigurationError(
            f"unknown falsification method {method!r}; expected one of {METHODS}"
        )
    if budget < 1 or batch_size < 1:
        raise ConfigurationError(
            f"budget and batch_size must be >= 1, got {budget} and {batch_size}"
        )
    if problem.x0.fixed.all():
        raise ProblemError("X0 has no free dimension to search")
    with tqdm(total=budget, desc=f"falsify ({method})", unit="sim", disable=not progress) as bar:
        objective = _Objective(policy, problem, params, budget, stop_after, bar)
        with contextlib.suppress(_Budget):
            _SEARCH[method](objective, np.random.default_rng(seed), batch_size)
    return objective.result()
