"""Falsifiers on frozen closed loops, compared as in ARCH-COMP: ours vs uniform vs psy-taliro.

Run: ``python -m benchmarks.bench_falsify [--quick] [--policy PATH ...]``; writes the
"Falsification" section of BENCHMARKS.md (not with ``--quick``). The closed loops are those of
:data:`LOOPS`, each the last network of a seeded trainer run that is started on first use
(in a subprocess, as a user runs it) and kept at ``benchmarks/.cache/<name>.pt``:

* ``early_learner``: ``python -m trainers.cegil_dagger --eps 0.4 --k-max 1 --seed 0``
  (~2-3 min), CEGIL's iteration 1 (behaviour cloning on the epsilon-net data);
* ``iteration_3``: ``python -m trainers.cegil_dagger --k-max 3 --seed 0``, the default run
  stopped by k_max after iteration 3 (exit code 4);
* ``final``: ``python -m trainers.cegil_dagger --seed 0`` (~10 min), the default run.

``--policy PATH ...`` tests saved learners instead. ``--quick`` builds only the quick
two-iteration run's network (:data:`QUICK_LOOPS`, seconds), in a temporary directory.

Each tool gets 10 trials (seeds) of at most 300 simulations and stops at its first
counter-example (rho < 0); reported are the falsification rate and the mean and median
simulations to that first counter-example over the trials that falsified. psy-taliro's
``DualAnnealing`` and ``UniformRandom`` drive our simulator through a cost function whose value
is our robustness, searching the 4 free dimensions of X0; they simulate one start per call,
ours in batches, so only the simulation counts compare like with like. Goal: ours needs
<= 0.3x the simulations of uniform random.

Our global-nelder-mead simulates the 16 corners of X0's free dimensions first, which no other
tool gets. Its corner phase has a row of its own (deterministic, so one trial), and a column
counts the trials whose first counter-example was a corner: where it is not 0, the ratio
measures the corners, not the search. Beside each table: the loop's violating share and
*lift* (:class:`Landscape`), which says how far robustness can lead a search there, and our
tools' means over 100 trials.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

import cegil_gym  # noqa: F401  (registers the problems)
from benchmarks.common import QUICK_TRAINER_FLAGS, importable, run_trainer, write_section
from cegil_gym.problems import make_problem
from cegil_gym.rollout import Policy, rollout
from trainers import load_policy
from trainers.falsify import falsify, from_unit
from trainers.storage import atomic_write

CACHE = Path(__file__).resolve().parent / ".cache"
LOOPS: dict[str, list[str]] = {
    "early_learner": ["--eps", "0.4", "--k-max", "1", "--seed", "0"],
    "iteration_3": ["--k-max", "3", "--seed", "0"],
    "final": ["--seed", "0"],
}
"""The closed loops reported by default: name -> the flags of the seeded trainer run whose
last network it is, built into ``CACHE/<name>.pt`` on first use."""
QUICK_LOOPS = {"quick_run": [*QUICK_TRAINER_FLAGS, "--seed", "0"]}
"""``--quick``'s only closed loop: the quick two-iteration run's network, built in seconds."""
FINISHED = (0, 3, 4)
"""The trainer's exit codes of a run that ended: no counter-example, no new data, k_max."""
PROBLEM = make_problem("FlyingRobot-v0")
X0 = PROBLEM.x0
FREE = np.flatnonzero(~X0.fixed)
FREE_NAMES = tuple(PROBLEM.state_names[i] for i in FREE)
CORNERS = 2 ** len(FREE)
"""How many corners X0's free dimensions have: global-nelder-mead's first simulations."""
BASELINE = "ours, random (uniform)"
"""The tool every ratio is taken to."""
GOAL_TOOL = "ours, global-nelder-mead"
"""The tool the goal (<= 0.3x the mean simulations of uniform random) is set for."""
CORNER_ROW = f"corners of X0 (global-nelder-mead's first {CORNERS} simulations)"
"""The row of global-nelder-mead's corner phase alone."""
CORNER_PHASE = (GOAL_TOOL, CORNER_ROW)
"""The rows whose first :data:`CORNERS` simulations are the corners of X0."""
# A tool maps (policy, budget, seed) to the rho of each simulation, in the order it ran them.
Tool = Callable[[Policy, int, int], np.ndarray]


@dataclass(frozen=True)
class Trials:
    """One tool's trials on one closed loop.

    :param first: per trial, the simulations spent up to and including the first
        counter-example; 0 if the trial did not falsify within the budget.
    :param wall_s: wall time of each trial, s.
    """

    first: np.ndarray
    wall_s: np.ndarray

    @property
    def falsified(self) -> np.ndarray:
        return self.first[self.first > 0]

    def head(self, n: int) -> Trials:
        """The first ``n`` trials (seeds 0 to n - 1)."""
        return Trials(self.first[:n], self.wall_s[:n])


@dataclass(frozen=True)
class Loop:
    """A closed loop to falsify: its saved network and, for the text, where it comes from."""

    name: str
    path: Path
    origin: str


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
             f"the last network of `{trainer_command(flags)}`")
        for name, flags in loops.items()
    ]  # fmt: skip


def saved_loops(paths: Sequence[Path]) -> list[Loop]:
    """The closed loops of learners saved elsewhere (``--policy``)."""
    return [Loop(path.name, path, f"the saved learner `{path}`") for path in paths]


def ours(method: str) -> Tool:
    """``trainers.falsify.falsify`` with ``method``, stopping at the first counter-example."""

    def run(policy: Policy, budget: int, seed: int) -> np.ndarray:
        result = falsify(policy, PROBLEM, budget=budget, method=method, stop_after=1, seed=seed)
        return result.robustness

    return run


def psy_taliro(optimizer_name: str) -> Tool:
    """A psy-taliro optimizer searching X0's free dimensions, its cost our rho at t = 0."""

    def run(policy: Policy, budget: int, seed: int) -> np.ndarray:
        import staliro
        from staliro import optimizers

        @staliro.costfunc
        def cost(inputs: staliro.Inputs) -> float:
            state = X0.low.copy()
            state[FREE] = [inputs.static[name] for name in FREE_NAMES]
            return rollout(policy, PROBLEM, state[None], robustness=True)[0].robustness

        options = staliro.TestOptions(
            runs=1,
            iterations=budget,
            seed=seed + 1,  # psy-taliro wants a positive seed
            static_inputs={
                name: (X0.low[i], X0.high[i]) for name, i in zip(FREE_NAMES, FREE, strict=True)
            },
        )
        # min_cost stops the search at the first cost below 0, a counter-example.
        optimizer = getattr(optimizers, optimizer_name)(min_cost=0.0)
        (result,) = staliro.staliro(cost, optimizer, options)
        return np.array([evaluation.cost for evaluation in result.evaluations])

    return run


PSY_TALIRO_MISSING = "psy-taliro is not installed (`pip install .[bench]`)"


def psy_taliro_installed() -> bool:
    """Whether psy-taliro imports here: its rows are in the tables only then."""
    return importable("staliro")


def tools() -> dict[str, Tool]:
    """Every tool to compare; psy-taliro's only if it is installed (``pip install .[bench]``)."""
    found: dict[str, Tool] = {
        GOAL_TOOL: ours("global-nelder-mead"),
        "ours, cmaes": ours("cmaes"),
        BASELINE: ours("random"),
    }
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
        "simulation per call, searching theta, x1dot, x2dot, thetadot over X0); ours simulate "
        "batches of 64 in the vector env, so wall times do not compare like with like. "
    )


def run_trials(tool: Tool, policy: Policy, budget: int, trials: int) -> Trials:
    """``trials`` seeded runs of ``tool``; simulations past the budget do not count."""
    first, wall = [], []
    for seed in range(trials):
        start = time.perf_counter()
        rho = tool(policy, budget, seed)[:budget]
        wall.append(time.perf_counter() - start)
        hits = np.flatnonzero(rho < 0)
        first.append(hits[0] + 1 if hits.size else 0)
    return Trials(np.array(first), np.array(wall))


def corner_phase(policy: Policy) -> Trials:
    """global-nelder-mead's first :data:`CORNERS` simulations, the corners of X0 in the order
    it simulates them, as one trial: the same at every seed (which draws only later points)."""
    return run_trials(ours("global-nelder-mead"), policy, CORNERS, 1)


def from_corners(trials: Trials) -> int:
    """How many of the trials of a row of :data:`CORNER_PHASE` found their first
    counter-example among the corners, its first :data:`CORNERS` simulations."""
    return int(((trials.first > 0) & (trials.first <= CORNERS)).sum())


@dataclass(frozen=True)
class Landscape:
    """How the closed loop's robustness over X0 looks to a falsifier, from uniform starts.

    :param share: share of the starts that violate (uniform sampling needs 1 / share
        simulations on average).
    :param lift: share of violating starts within :data:`NEAR` (in X0 scaled to [0, 1]^d) of
        the lowest-rho 1% of the non-violating starts, over ``share``: how much more often
        the neighbourhood of a near miss violates than X0 at large. A search guided by rho
        can beat uniform sampling by about this factor at most, once it has found a near miss.
    """

    share: float
    lift: float


NEAR = 0.1


def landscape(policy: Policy, n: int) -> Landscape:
    """The :class:`Landscape` of ``policy``'s closed loop from ``n`` seeded uniform starts."""
    u = np.random.default_rng(12345).uniform(size=(n, len(FREE)))
    traces = rollout(policy, PROBLEM, from_unit(X0, u), robustness=True)
    rho = np.array([t.robustness for t in traces])
    violates = rho < 0
    share = float(violates.mean())
    safe = np.flatnonzero(~violates)
    near_misses = safe[np.argsort(rho[safe])[: max(1, len(safe) // 100)]]
    neighbours = cKDTree(u).query_ball_point(u[near_misses], NEAR)
    around = np.setdiff1d(np.fromiter(chain.from_iterable(neighbours), int), near_misses)
    lift = float(violates[around].mean()) / share if share and around.size else float("nan")
    return Landscape(share, lift)


def _mean_ratio(results: dict[str, Trials], name: str) -> float:
    """Mean simulations to the first counter-example of ``name`` over the baseline's."""
    ours, base = results[name].falsified, results[BASELINE].falsified
    return ours.mean() / base.mean() if ours.size and base.size else float("inf")


def table(results: dict[str, Trials]) -> str:
    """The ARCH-COMP table of one closed loop, with ratios to our uniform random; the corners
    column only for the rows that simulate the corners (:data:`CORNER_PHASE`)."""
    base = results[BASELINE].falsified
    lines = [
        "| tool | FR | first cex at a corner | mean sims | median sims | mean / uniform "
        "| median / uniform | median wall s / trial |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in results.items():
        sims, n = r.falsified, len(r.first)
        if sims.size:
            mean, median = f"{sims.mean():.1f}", f"{np.median(sims):.1f}"
            ratio_mean = f"{_mean_ratio(results, name):.2f}x" if base.size else "-"
            ratio_median = f"{np.median(sims) / np.median(base):.2f}x" if base.size else "-"
        else:
            mean = median = ratio_mean = ratio_median = "-"
        corner = f"{from_corners(r)}/{n}" if name in CORNER_PHASE else "-"
        lines.append(
            f"| {name} | {sims.size}/{n} | {corner} | {mean} | {median} | {ratio_mean} "
            f"| {ratio_median} | {np.median(r.wall_s):.2f} |"
        )
    return "\n".join(lines)


def goal_note(results: dict[str, Trials]) -> str:
    """Whether the goal tool meets the goal on this loop, and whether its ratio measures the
    search or the corners, which the baselines never simulate."""
    ratio, goal = _mean_ratio(results, GOAL_TOOL), results[GOAL_TOOL]
    if not results[BASELINE].falsified.size:
        return (
            "Goal: not applicable, uniform random never falsified this loop, so there is no "
            "ratio to take."
        )
    verdict = "met" if ratio <= 0.3 else "not met"
    note = f"Goal (global-nelder-mead <= 0.3x uniform's mean sims): {verdict}, {ratio:.2f}x; "
    if cornered := from_corners(goal):
        return note + (
            f"its first counter-example was a corner of X0 in {cornered} of {len(goal.first)} "
            "trials (the corner row), which the baselines never simulate: the ratio does not "
            "measure the search."
        )
    return note + (
        "no trial's first counter-example was a corner: the ratio measures the search (after "
        f"the {CORNERS} corners it simulates first)."
    )


def many_trials(results: dict[str, Trials], budget: int) -> str:
    """Mean simulations to the first counter-example over each tool's trials, a failed trial
    counted as ``budget``: ten trials leave the mean ~30% uncertain on a 1% loop, and ours are
    cheap enough to run many more (psy-taliro's are not)."""
    trials = len(next(iter(results.values())).first)
    means = ", ".join(
        f"{name.removeprefix('ours, ')} {np.where(r.first > 0, r.first, budget).mean():.1f}"
        for name, r in results.items()
    )
    return (
        f"Over {trials} trials (seeds 0-{trials - 1}), ours, failures counted as {budget}: {means}."
    )


def falsify_loop(
    loop: Loop, trials: int, budget: int, share_n: int
) -> tuple[str, bool, bool, bool]:
    """Every tool's trials on one closed loop: (its text, whether the ratio is defined (the
    baseline falsified the loop), whether the goal is met, whether the goal tool's first
    counter-examples came from the corners)."""
    policy = load_policy(loop.path)
    view = landscape(policy, share_n)
    # Ours are cheap: 10x the trials, seeds 0-9 among them, so the table takes those.
    many = {
        name: run_trials(tool, policy, budget, (10 if name.startswith("ours") else 1) * trials)
        for name, tool in tools().items()
    }
    rows = {name: r.head(trials) for name, r in many.items()}
    results = {GOAL_TOOL: rows.pop(GOAL_TOOL), CORNER_ROW: corner_phase(policy), **rows}
    wide = {name: r for name, r in many.items() if len(r.first) > trials}
    if view.share:
        shape = (
            f"{100 * view.share:.1f}% of {share_n:,} uniform starts in X0 violate Phi(p_bar) "
            f"(uniform sampling then needs 1/p = {1 / view.share:.1f} simulations on average); "
            f"near misses lift the violating share {view.lift:.1f}x around them"
        )
    else:
        shape = f"none of {share_n:,} uniform starts in X0 violates Phi(p_bar)"
    text = (
        f"Closed loop `{loop.name}`, {loop.origin}: {shape}.\n\n"
        f"{table(results)}\n\n{many_trials(wide, budget)} {goal_note(results)}"
    )
    falsified = results[BASELINE].falsified.size > 0
    met = falsified and _mean_ratio(results, GOAL_TOOL) <= 0.3
    return text, falsified, met, from_corners(results[GOAL_TOOL]) > 0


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
    trials, budget, share_n = (2, 20, 64) if args.quick else (10, 300, 10_000)
    sections, rated, met, cornered = [], 0, 0, 0
    with tempfile.TemporaryDirectory(prefix="bench_falsify_") as scratch:
        for loop in closed_loops(args, Path(scratch)):
            text, falsified, goal, from_the_corners = falsify_loop(loop, trials, budget, share_n)
            print(text, flush=True)
            sections.append(text)
            rated += falsified
            met += goal
            cornered += goal and from_the_corners
    if args.quick:
        return
    write_section(
        "Falsification",
        f"{trials} trials (seeds 0-{trials - 1}) per tool, budget {budget} simulations, each "
        "trial stopping at its first counter-example (rho < 0). FR: trials that falsified; "
        "sims: simulations up to and including the first counter-example, over the trials "
        "that falsified; ratios to our uniform random in the same run (goal: <= 0.3x). "
        + peers_text()
        + f"Corners: global-nelder-mead simulates the {CORNERS} corners of X0's free dimensions "
        "first (then Sobol points, then Nelder-Mead); no other tool simulates them. The row "
        f'"{CORNER_ROW}" is that corner phase alone, the same at every seed, so one trial: '
        f"FR 1/1 if a corner violates, its sims the position (1 to {CORNERS}) of the first "
        'violating corner in the order global-nelder-mead simulates them. "first cex at a '
        'corner": the trials whose first counter-example was one of those corners; where it '
        "is not 0, the ratio measures the corners, not the search. "
        f"Lift: the share of violating starts within {NEAR} (X0 scaled to [0, 1]^4) of the "
        "lowest-rho 1% of the non-violating uniform starts, over the share in all of X0; about "
        "the most a search that descends rho can gain over uniform sampling once it has found "
        "a near miss. A closed loop named with a trainer command is the last network of that "
        "seeded run, which this benchmark starts on first use and keeps in "
        "benchmarks/.cache/<name>.pt: the same command rebuilds the same network. "
        f"The goal is met on {met} of the {rated} closed loops that uniform random falsifies "
        f"(of {len(sections)}), on {cornered} of them with "
        "first counter-examples from the corners (where the ratio does not measure the "
        "search).\n\n" + "\n\n".join(sections),
        "python -m benchmarks.bench_falsify"
        + (" --policy " + " ".join(map(str, args.policy)) if args.policy else ""),
    )


if __name__ == "__main__":
    main()
