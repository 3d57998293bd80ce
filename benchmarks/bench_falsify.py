"""Falsifiers on frozen closed loops, compared as in ARCH-COMP: ours vs uniform vs psy-taliro.

Run: ``python -m benchmarks.bench_falsify [--quick] [--policy PATH ...]``; writes the
"Falsification" section of BENCHMARKS.md (not with ``--quick``). The closed loops are those of
:data:`LOOPS`, each the last network of a seeded trainer run that is started on first use
(in a subprocess, as a user runs it) and kept at ``benchmarks/.cache/<name>.pt``. The
flying robot's are networks of the run that the old default falsifier (global-nelder-mead,
no final search) took on seed 0, the run in which the validation found what that falsifier
missed:

* ``early_learner``, CEGIL's iteration 1 (behaviour cloning on the epsilon-net data):
  ``python -m trainers.cegil_dagger --eps 0.4 --k-max 1 --seed 0 --method global-nelder-mead``;
* ``iteration_3``, the default run stopped by k_max after iteration 3 (exit code 4):
  ``python -m trainers.cegil_dagger --k-max 3 --seed 0 --method global-nelder-mead``;
* ``iteration_5``, a rare loop: that run's falsifier found nothing in iteration 6, its
  validation 3 of 16,384 starts (at c86319d):
  ``python -m trainers.cegil_dagger --k-max 5 --seed 0 --method global-nelder-mead``;
* ``iteration_6``, rarer: the falsifier and the 100,000-start validation find nothing after
  iteration 6, the final search (20,000 simulations) 131 counter-examples; it is the final
  network of ``python -m trainers.cegil_dagger --seed 0 --method global-nelder-mead
  --final-search 0``, in which 1,000,000 fresh uniform starts find none (at c86319d):
  ``python -m trainers.cegil_dagger --k-max 6 --seed 0 --method global-nelder-mead``;
* ``acc_iteration_1``, the adaptive cruise control's first network:
  ``python -m trainers.cegil_dagger --problem AdaptiveCruise-v0 --k-max 1 --seed 0``.

Which loop is how rare depends on the path the seeded runs take (the commit, the host): the
section prints each loop's violating share as measured. ``--policy PATH ...`` tests saved
learners of the flying robot instead.
``--quick`` builds only the quick two-iteration run's network (:data:`QUICK_LOOPS`, seconds),
in a temporary directory.

The default falsifier and uniform random get :data:`TRIALS` trials (seeds), the other two of
ours :data:`BASELINE_TRIALS`, each stopping at its first counter-example (rho < 0) or at the
trainer's budget of 2,000 simulations; the first counter-example's position in the order
simulated is the trial's "sims", a failure counts as the 2,000. FR is the share of trials
with a counter-example within the budget, and *cells* the distinct state-grid cells that the
counter-examples start in when the search spends the whole 2,000 (:data:`CELL_TRIALS`
trials): fixAndMerge's budget goes to new cells. psy-taliro's ``DualAnnealing`` and
``UniformRandom`` drive our simulator through a cost function whose value is our robustness,
searching the free dimensions of X0, one start per call; they get :data:`PEER_TRIALS` trials
(each of their simulations costs a whole closed loop of Python calls). Goal:
the default falsifier needs <= 0.3x the mean simulations of uniform random, with an FR at
2,000 at least uniform's, on every loop where uniform needs >= 100 on average.

Our global-nelder-mead simulates the corners of X0's free dimensions first, which no other
tool gets. Its corner phase has a row of its own (deterministic, so one trial), and a column
counts the trials whose first counter-example was a corner. Beside each table: the loop's
violating share and *lift* (:class:`Landscape`), which says how far robustness can lead a
search there.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from itertools import chain
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

import cegil_gym  # noqa: F401  (registers the problems)
from benchmarks.common import QUICK_TRAINER_FLAGS, importable, run_trainer, write_section
from cegil_gym.problems import Problem, make_problem
from cegil_gym.rollout import Policy, RolloutOptions, rollout
from trainers import load_policy
from trainers.cegil_dagger import config_from_flags
from trainers.certificate import judge, uniform_starts
from trainers.config import Config, Falsify
from trainers.falsify import DEFAULT_METHOD, falsify, to_unit
from trainers.grid import StateGrid
from trainers.policies import judging_form
from trainers.storage import atomic_write

CACHE = Path(__file__).resolve().parent / ".cache"
OLD_DEFAULT = ["--seed", "0", "--method", "global-nelder-mead"]
"""The flying robot's seed-0 run with the falsifier that was the default before
cross-entropy: the run whose networks the rare loops are."""
LOOPS: dict[str, list[str]] = {
    "early_learner": ["--eps", "0.4", "--k-max", "1", *OLD_DEFAULT],
    "iteration_3": ["--k-max", "3", *OLD_DEFAULT],
    "iteration_5": ["--k-max", "5", *OLD_DEFAULT],
    "iteration_6": ["--k-max", "6", *OLD_DEFAULT],
    "acc_iteration_1": ["--problem", "AdaptiveCruise-v0", "--k-max", "1", "--seed", "0"],
}
"""The closed loops reported by default: name -> the flags of the seeded trainer run whose
last network it is, built into ``CACHE/<name>.pt`` on first use."""
QUICK_LOOPS = {"quick_run": [*QUICK_TRAINER_FLAGS, "--seed", "0"]}
"""``--quick``'s only closed loop: the quick two-iteration run's network, built in seconds."""
FINISHED = (0, 3, 4)
"""The trainer's exit codes of a run that ended: no counter-example, no new data, k_max."""
BUDGET = Falsify.budget
"""The trainer's falsification budget: every trial's cap."""
TRIALS, BASELINE_TRIALS, CELL_TRIALS, PEER_TRIALS = 100, 20, 5, 3
"""Trials per tool to the first counter-example: the default falsifier's and uniform
random's, global-nelder-mead's and CMA-ES's, psy-taliro's; and trials of ours over the whole
budget (cells)."""
SHARE_STARTS = 100_000
"""Uniform starts that measure a loop's violating share and lift."""
BASELINE = "ours, random (uniform)"
"""The tool every ratio is taken to."""
GOAL_TOOL = f"ours, {DEFAULT_METHOD}"
"""The default falsifier, whose goal is <= 0.3x the mean simulations of uniform random."""
NELDER_MEAD = "ours, global-nelder-mead"
CORNER_ROW = "corners of X0 (global-nelder-mead's first simulations)"
"""The row of global-nelder-mead's corner phase alone."""
CORNER_PHASE = (NELDER_MEAD, CORNER_ROW)
"""The rows whose first simulations are the corners of X0."""


@dataclass(frozen=True)
class Search:
    """One search's simulations in the order it ran them: rho (n,) and starts (n, dim)."""

    robustness: np.ndarray
    starts: np.ndarray


# A tool maps (policy, problem, budget, seed, stop at the first counter-example) to a Search.
Tool = Callable[[Policy, Problem, int, int, bool], Search]


@dataclass(frozen=True)
class Trials:
    """One tool's trials on one closed loop.

    :param first: per trial, the simulations spent up to and including the first
        counter-example; 0 if the trial did not falsify within ``cap``.
    :param cap: the most simulations a trial could spend.
    :param wall_s: wall time of each trial, s.
    :param cells: per whole-budget trial, the distinct grid cells its counter-examples start
        in (None: not measured for this tool).
    """

    first: np.ndarray
    cap: int
    wall_s: np.ndarray
    cells: np.ndarray | None = None

    @property
    def sims(self) -> np.ndarray:
        """Simulations to the first counter-example, a failed trial counted as the cap."""
        return np.where(self.first > 0, self.first, self.cap)

    def fr_at(self, budget: int) -> float:
        """Share of the trials that falsified within ``budget`` simulations."""
        return float(((self.first > 0) & (self.first <= budget)).mean())


@dataclass(frozen=True)
class Loop:
    """A closed loop to falsify: its saved network, its problem and where it comes from."""

    name: str
    path: Path
    origin: str
    config: Config

    @cached_property
    def problem(self) -> Problem:
        return make_problem(self.config.problem, **self.config.problem_kwargs)

    @cached_property
    def grid(self) -> StateGrid:
        """The trainer's state grid of this problem (fixAndMerge's cells)."""
        return StateGrid(self.problem.state_box, self.config.state_eps)


def trainer_command(flags: Sequence[str]) -> str:
    """The command line of the trainer run that ``flags`` name, as the text cites it."""
    return " ".join(["python -m trainers.cegil_dagger", *flags])


def build_loop(name: str, flags: Sequence[str], directory: Path) -> Path:
    """``directory/<name>.pt``: the last network of the trainer run of ``flags``, which is
    started first if that file is missing.

    The run goes to a temporary directory; its network is copied under a temporary name and
    renamed, so a build that fails or is interrupted leaves no network behind.
    """
    path = directory / f"{name}.pt"
    if path.exists():
        return path
    directory.mkdir(parents=True, exist_ok=True)
    print(f"building closed loop {name}: {trainer_command(flags)}", flush=True)
    with tempfile.TemporaryDirectory(prefix=f"bench_falsify_{name}_") as runs:
        run_dir, code, _ = run_trainer(flags, Path(runs))
        if code not in FINISHED:
            raise RuntimeError(f"`{trainer_command(flags)}` exited {code}: no network is kept")
        with atomic_write(path) as fh:
            fh.write((run_dir / "policy.pt").read_bytes())
    return path


def built_loops(loops: dict[str, list[str]], directory: Path) -> list[Loop]:
    """The closed loops of ``loops`` (name -> trainer flags), built into ``directory``."""
    return [
        Loop(name, build_loop(name, flags, directory),
             f"the last network of `{trainer_command(flags)}`", config_from_flags(flags))
        for name, flags in loops.items()
    ]  # fmt: skip


def saved_loops(paths: Sequence[Path]) -> list[Loop]:
    """The closed loops of flying-robot learners saved elsewhere (``--policy``)."""
    config = config_from_flags([])
    return [Loop(path.name, path, f"the saved learner `{path}`", config) for path in paths]


def ours(method: str) -> Tool:
    """``trainers.falsify.falsify`` with ``method``."""

    def run(policy: Policy, problem: Problem, budget: int, seed: int, first: bool) -> Search:
        stop_after = 1 if first else None
        result = falsify(
            policy, problem, budget=budget, method=method, stop_after=stop_after, seed=seed
        )
        return Search(result.robustness, result.starts)

    return run


def psy_taliro(optimizer_name: str) -> Tool:
    """A psy-taliro optimizer searching X0's free dimensions, its cost our rho at t = 0."""

    def run(policy: Policy, problem: Problem, budget: int, seed: int, first: bool) -> Search:
        import staliro
        from staliro import optimizers

        x0 = problem.x0
        free = np.flatnonzero(~x0.fixed)
        names = [problem.state_names[i] for i in free]
        starts: list[np.ndarray] = []

        @staliro.costfunc
        def cost(inputs: staliro.Inputs) -> float:
            state = x0.low.copy()
            state[free] = [inputs.static[name] for name in names]
            starts.append(state)
            return rollout(policy, problem, state[None], RolloutOptions(robustness=True))[
                0
            ].robustness

        options = staliro.TestOptions(
            runs=1,
            iterations=budget,
            seed=seed + 1,  # psy-taliro wants a positive seed
            static_inputs={
                name: (x0.low[i], x0.high[i]) for name, i in zip(names, free, strict=True)
            },
        )
        # min_cost stops the search at the first cost below 0, a counter-example.
        optimizer = getattr(optimizers, optimizer_name)(**({"min_cost": 0.0} if first else {}))
        (result,) = staliro.staliro(cost, optimizer, options)
        rho = np.array([evaluation.cost for evaluation in result.evaluations])
        return Search(rho, np.array(starts[: len(rho)]))

    return run


PSY_TALIRO_MISSING = "psy-taliro is not installed (`pip install .[bench]`)"


def psy_taliro_installed() -> bool:
    """Whether psy-taliro imports here: its rows are in the tables only then."""
    return importable("staliro")


OURS = (DEFAULT_METHOD, "global-nelder-mead", "cmaes", "random")
"""Our tools, the default first and uniform random (the baseline) last."""


def tools() -> dict[str, Tool]:
    """Every tool to compare; psy-taliro's only if it is installed (``pip install .[bench]``)."""
    found: dict[str, Tool] = {f"ours, {method}": ours(method) for method in OURS[:-1]}
    found[BASELINE] = ours("random")
    if psy_taliro_installed():
        found["psy-taliro DualAnnealing"] = psy_taliro("DualAnnealing")
        found["psy-taliro UniformRandom"] = psy_taliro("UniformRandom")
    else:
        print(f"{PSY_TALIRO_MISSING}: its rows are skipped", file=sys.stderr)
    return found


def peers_text() -> str:
    """The section's sentence on psy-taliro: how it is driven, or that it was skipped."""
    if not psy_taliro_installed():
        return f"{PSY_TALIRO_MISSING}, so its rows are skipped. "
    return (
        "psy-taliro 3.x optimizers drive our simulator (cost = our rho at t = 0, one "
        "simulation per call, searching the free dimensions of X0); ours simulate "
        "batches of 64 in the vector env, so wall times do not compare like with like. "
    )


def run_trials(tool: Tool, policy: Policy, problem: Problem, cap: int, trials: int) -> Trials:
    """``trials`` seeded runs of ``tool``, each to its first counter-example or ``cap``."""
    first, wall = [], []
    for seed in range(trials):
        start = time.perf_counter()
        rho = tool(policy, problem, cap, seed, True).robustness[:cap]
        wall.append(time.perf_counter() - start)
        hits = np.flatnonzero(rho < 0)
        first.append(hits[0] + 1 if hits.size else 0)
    return Trials(np.array(first), cap, np.array(wall))


def cells_found(tool: Tool, loop: Loop, policy: Policy, budget: int, trials: int) -> np.ndarray:
    """Per seeded run of ``tool`` over the whole ``budget``: the distinct cells of the loop's
    state grid that its counter-examples start in."""
    counts = []
    for seed in range(trials):
        search = tool(policy, loop.problem, budget, seed, False)
        cex = search.starts[:budget][search.robustness[:budget] < 0]
        counts.append(len(np.unique(loop.grid.keys(cex))) if len(cex) else 0)
    return np.array(counts)


def corner_phase(policy: Policy, problem: Problem) -> Trials:
    """global-nelder-mead's first simulations, the corners of X0 in the order it simulates
    them, as one trial: the same at every seed (which draws only later points)."""
    n = corner_count(problem)
    return run_trials(ours("global-nelder-mead"), policy, problem, n, 1)


def corner_count(problem: Problem) -> int:
    """How many corners X0's free dimensions have: global-nelder-mead's first simulations."""
    return 2 ** int((~problem.x0.fixed).sum())


def from_corners(trials: Trials, problem: Problem) -> int:
    """How many of the trials of a row of :data:`CORNER_PHASE` found their first
    counter-example among the corners, its first simulations."""
    return int(((trials.first > 0) & (trials.first <= corner_count(problem))).sum())


@dataclass(frozen=True)
class Landscape:
    """How the closed loop's robustness over X0 looks to a falsifier, from uniform starts.

    :param share: share of the starts that violate (uniform sampling needs 1 / share
        simulations on average).
    :param violations: how many of the starts violate.
    :param lift: share of violating starts within :data:`NEAR` (in X0 scaled to [0, 1]^d) of
        the lowest-rho 1% of the non-violating starts, over ``share``: how much more often
        the neighbourhood of a near miss violates than X0 at large.
    """

    share: float
    violations: int
    lift: float


NEAR = 0.1


def landscape(policy: Policy, problem: Problem, n: int) -> Landscape:
    """The :class:`Landscape` of ``policy``'s closed loop from ``n`` seeded uniform starts."""
    starts = uniform_starts(problem.x0, n, np.random.default_rng(12345))
    rho = judge(policy, problem, starts).robustness
    u = to_unit(problem.x0, starts)
    violates = rho < 0
    share = float(violates.mean())
    safe = np.flatnonzero(~violates)
    near_misses = safe[np.argsort(rho[safe])[: max(1, len(safe) // 100)]]
    neighbours = cKDTree(u).query_ball_point(u[near_misses], NEAR)
    around = np.setdiff1d(np.fromiter(chain.from_iterable(neighbours), int), near_misses)
    lift = float(violates[around].mean()) / share if share and around.size else float("nan")
    return Landscape(share, int(violates.sum()), lift)


def _mean_ratio(results: dict[str, Trials], name: str) -> float:
    """Mean simulations to the first counter-example of ``name`` over the baseline's, each
    failure counted as its cap."""
    return results[name].sims.mean() / results[BASELINE].sims.mean()


def table(results: dict[str, Trials], problem: Problem, budget: int) -> str:
    """The ARCH-COMP table of one closed loop, with ratios to our uniform random; the corners
    column only for the rows that simulate the corners (:data:`CORNER_PHASE`)."""
    base = results[BASELINE]
    lines = [
        f"| tool | trials | FR at {budget:,} | first cex at a corner "
        "| mean sims | median sims | mean / uniform | median / uniform "
        f"| cells at {budget:,} | median wall s / trial |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in results.items():
        n = len(r.first)
        corner = f"{from_corners(r, problem)}/{n}" if name in CORNER_PHASE else "-"
        cells = "-" if r.cells is None else f"{r.cells.mean():.1f}"
        if r.cap < budget and not (r.first > 0).any():  # the corners, none violating: no count
            sims = "| - | - | - | - "
        else:
            median_ratio = np.median(r.sims) / np.median(base.sims)
            sims = (
                f"| {r.sims.mean():.1f} | {np.median(r.sims):.1f} "
                f"| {_mean_ratio(results, name):.2f}x | {median_ratio:.2f}x "
            )
        lines.append(
            f"| {name} | {n} | {r.fr_at(budget):.2f} | {corner} {sims}"
            f"| {cells} | {np.median(r.wall_s):.2f} |"
        )
    return "\n".join(lines)


@dataclass(frozen=True)
class Verdict:
    """The goal on one closed loop: whether it applies (uniform needs >= 100 simulations on
    average), and whether the default falsifier met it."""

    applies: bool
    met: bool
    text: str


def goal(results: dict[str, Trials], budget: int) -> Verdict:
    """<= 0.3x uniform's mean simulations and an FR at the trainer's budget >= uniform's."""
    base, ours_ = results[BASELINE], results[GOAL_TOOL]
    ratio = _mean_ratio(results, GOAL_TOOL)
    if base.sims.mean() < 100:
        return Verdict(False, False, (
            f"Goal: not applicable, uniform random needs {base.sims.mean():.1f} simulations "
            f"on average here (< 100); {DEFAULT_METHOD} {ratio:.2f}x."
        ))  # fmt: skip
    met = ratio <= 0.3 and ours_.fr_at(budget) >= base.fr_at(budget)
    return Verdict(True, met, (
        f"Goal ({DEFAULT_METHOD} <= 0.3x uniform's mean sims and FR at {budget:,} >= "
        f"uniform's): {'met' if met else 'not met'}, {ratio:.2f}x, FR {ours_.fr_at(budget):.2f} "
        f"against {base.fr_at(budget):.2f}."
    ))  # fmt: skip


def falsify_loop(loop: Loop, sizes: Sizes) -> tuple[str, Verdict]:
    """Every tool's trials on one closed loop: its text and the goal's verdict there."""
    policy = judging_form(load_policy(loop.path))
    view = landscape(policy, loop.problem, sizes.share_starts)
    results: dict[str, Trials] = {}
    for name, tool in tools().items():
        if name.startswith("ours"):
            trials = sizes.trials if name in (GOAL_TOOL, BASELINE) else sizes.baseline_trials
            r = run_trials(tool, policy, loop.problem, sizes.budget, trials)
            cells = cells_found(tool, loop, policy, sizes.budget, sizes.cell_trials)
            results[name] = Trials(r.first, r.cap, r.wall_s, cells)
        else:
            results[name] = run_trials(tool, policy, loop.problem, sizes.budget, sizes.peers)
        if name == NELDER_MEAD:
            results[CORNER_ROW] = corner_phase(policy, loop.problem)
    if view.share:
        shape = (
            f"{view.violations:,} of {sizes.share_starts:,} uniform starts in X0 "
            f"({100 * view.share:.3g}%) violate Phi(p_bar) (uniform sampling then needs "
            f"1/p = {1 / view.share:,.0f} simulations on average); near misses lift the "
            f"violating share {view.lift:.1f}x around them"
        )
    else:
        shape = f"none of {sizes.share_starts:,} uniform starts in X0 violates Phi(p_bar)"
    verdict = goal(results, sizes.budget)
    text = (
        f"Closed loop `{loop.name}` ({loop.problem.id}), {loop.origin}: {shape}.\n\n"
        f"{table(results, loop.problem, sizes.budget)}\n\n{verdict.text}"
    )
    return text, verdict


@dataclass(frozen=True)
class Sizes:
    """The trials and budgets of a benchmark run."""

    trials: int
    baseline_trials: int
    cell_trials: int
    peers: int
    budget: int
    share_starts: int


FULL = Sizes(TRIALS, BASELINE_TRIALS, CELL_TRIALS, PEER_TRIALS, BUDGET, SHARE_STARTS)
QUICK = Sizes(2, 2, 1, 1, 20, 64)


def closed_loops(args: argparse.Namespace, scratch: Path) -> list[Loop]:
    """The loops to falsify: ``--policy``'s, else :data:`QUICK_LOOPS` built in ``scratch``
    (``--quick``), else :data:`LOOPS` built in :data:`CACHE`."""
    if args.policy:
        return saved_loops(args.policy)
    return built_loops(QUICK_LOOPS, scratch) if args.quick else built_loops(LOOPS, CACHE)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, no BENCHMARKS.md")
    parser.add_argument(
        "--policy", type=Path, nargs="+", help="saved learners to test (default: LOOPS)"
    )
    args = parser.parse_args(argv)
    # As the trainer: more OpenMP threads than free cores made batched rollouts ~20x slower.
    torch.set_num_threads(1)
    sizes = QUICK if args.quick else FULL
    sections, verdicts = [], []
    with tempfile.TemporaryDirectory(prefix="bench_falsify_") as scratch:
        for loop in closed_loops(args, Path(scratch)):
            text, verdict = falsify_loop(loop, sizes)
            print(text, flush=True)
            sections.append(text)
            verdicts.append(verdict)
    if args.quick:
        return
    applies = [v for v in verdicts if v.applies]
    write_section(
        "Falsification",
        f"Per closed loop, the default falsifier and uniform random run {sizes.trials} trials "
        f"(seeds 0-{sizes.trials - 1}), global-nelder-mead and CMA-ES {sizes.baseline_trials}, "
        "each stopping at its first counter-example (rho < 0) or at the trainer's budget of "
        f"{sizes.budget:,} simulations; sims: the simulations up to and including the first "
        f"counter-example, a failed trial counted as {sizes.budget:,}; ratios to our uniform "
        f"random in the same run. FR at {sizes.budget:,}: the trials with a counter-example "
        "within the budget. Cells: the distinct state-grid cells (the trainer's gridFilter "
        f"grid) that the counter-examples start in when the search spends all {sizes.budget:,} "
        f"simulations, mean over {sizes.cell_trials} such trials (seeds 0-"
        f"{sizes.cell_trials - 1}). " + peers_text() + f"psy-taliro runs {sizes.peers} "
        f"trials, the search alone. Corners: global-nelder-mead "
        "simulates the corners of X0's free dimensions first; the corner row is that phase "
        'alone (one trial, deterministic), and "first cex at a corner" counts its trials '
        "whose first counter-example was a corner. Lift: the share of violating starts "
        f"within {NEAR} (X0 scaled to [0, 1]^d) of the lowest-rho 1% of the non-violating "
        "uniform starts, over the share in all of X0. A closed loop named with a trainer "
        "command is the last network of that seeded run, which this benchmark starts on first "
        "use and keeps in benchmarks/.cache/<name>.pt: the same command rebuilds it. "
        f"Goal ({DEFAULT_METHOD}, the default, <= 0.3x uniform's mean sims and FR at "
        f"{sizes.budget:,} >= uniform's, where uniform needs >= 100 on average): met on "
        f"{sum(v.met for v in applies)} of the {len(applies)} loops where it applies (of "
        f"{len(verdicts)}).\n\n" + "\n\n".join(sections),
        "python -m benchmarks.bench_falsify"
        + (" --policy " + " ".join(map(str, args.policy)) if args.policy else ""),
    )


if __name__ == "__main__":
    main()
