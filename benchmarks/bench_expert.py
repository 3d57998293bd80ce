"""Solve times of the NMPC expert, closed-loop traces per minute (fatrop/IPOPT, SX/MX, with and
without JIT), how often a cold solve fails at the states that imitation asks about, without
and with the expert's ladder of retries, how often fatrop's action is IPOPT's there, and how
often the trainer's expert fails a cold solve on the training margin: from the corners and
faces of X0 inflated by a training margin (``--margin``: the problem's default, or 0.05 of each
free side for a problem without one, :func:`benchmarks.bench_seeds.default_margin`), the set
the CEGIL loop samples with that margin.

Run: ``python -m benchmarks.bench_expert``; writes the "Expert (NMPC)" section of BENCHMARKS.md.
``python -m benchmarks.bench_expert --margin-only [--margin M] [--states N] [--problem ID]``
runs only the check on the training margin (N states, default 1,000: the 2^d corners of the
inflated X0's d free coordinates, 2^4 for the flying robot, the rest uniform on its faces;
about a minute) and writes its own "Expert on the training margin" section, with the problem's
id in its title for a problem other than the flying robot; such a problem has no "Expert
(NMPC)" section, so that section also gives its expert's warm solve time along closed loops.
``--quick`` (40 such states with ``--margin-only``, or the corners and 16 more where they are
more) writes nothing. Targets on a 2-core
machine: warm median <= 3 ms per step, one 15 s trace (38 steps)
<= 0.2 s; no failed cold solve with the ladder, at the learners' states and on the margin.

The learners whose rollouts give the failure benchmark its states are trained here by the
trainer itself at small settings (about a minute), so the figures rebuild on a clean machine.

One-off observations while tuning the solver options, 2026-12-13 (warm solves along the same
loops, not re-measured by this command): IPOPT's gradient scaling and MUMPS' scaling off saved
~0.3-0.5 ms per solve (kept); ``mu_strategy adaptive`` took 2.5 instead of 3.4 iterations but
each cost more, no gain (dropped); without the dual warm start IPOPT needed ~15 iterations
(~17 ms); gcc -O2 ran as fast as -O1 but compiled in ~50 s instead of ~18 s (-O1 kept), -O0
halved the gain.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
from joblib import Parallel, delayed

from benchmarks.common import QUICK_TRAINER_FLAGS, load_note, write_section
from cegil_gym import EPISODE_STEPS
from cegil_gym.experts import FATROP_LADDER, LADDER, Attempt, Rung
from cegil_gym.experts.nmpc import NMPC, SUCCESS_STATUSES, default_ladder, default_nlp_solver
from cegil_gym.flying_robot.expert import FlyingRobotMPC
from cegil_gym.problems import make_problem
from cegil_gym.rollout import rollout

X0_LOW = np.array([3.8, 3.8, -2.5, -1.6, -1.6, -0.8])
X0_HIGH = np.array([3.8, 3.8, 2.5, 1.6, 1.6, 0.8])
BOX_HIGH = np.r_[3.8, 3.8, X0_HIGH[2:], 1.0, 1.0]
"""Half-widths of the observation box centred on the origin that reaches X0: positions within
+-3.8, X0's angle and rates, any previous action."""
LEARNERS = {
    "early learner": ["--eps", "1.2", "--epochs", "10", "--k-max", "1", "--n-jobs", "1",
                      "--validation", "0", "--certificate", "1000"],
    "final learner": ["--eps", "0.6", "--budget", "200", "--epochs", "100",
                      "--neigh-budget", "32", "--k-max", "3", "--n-jobs", "1",
                      "--validation", "0", "--certificate", "1000"],
}  # fmt: skip
"""Trainer flags of the learners whose rollouts are solved: CEGIL's first network on the
quick epsilon-net (5 s), and the last of a three-iteration run (45 s). They run the paper's
loop (``--validation 0``), which the figures of BENCHMARKS.md were measured with; the small
certificate, which does not change the learner, spares the trainer's report the 10,000
starts it would draw without one (~5 s)."""
QUICK_LEARNERS = {"early learner": LEARNERS["early learner"], "final learner": QUICK_TRAINER_FLAGS}
"""``--quick``: the final learner of the quick two-iteration run instead."""
CANDIDATES: tuple[Rung, ...] = (
    FATROP_LADDER[0],
    Rung("zero guess", "zero"),
    Rung("1000 iterations", "cold", (("max_iter", 1000),)),
    Rung("adaptive mu", "cold", (("mu_strategy", "adaptive"),)),
    Rung("cg-penalty line search", "cold", (("line_search_method", "cg-penalty"),)),
    *LADDER,
)
"""Retries tried alone on the failed cold solves: another start (the last iterate, zero; the
cold, coasting guess is the first attempt's), more iterations, IPOPT's other settings, the
ladders'."""


@dataclass(frozen=True)
class VariantResult:
    """Timings of one expert variant.

    :param build_s: construction time (including the JIT cache lookup or compilation).
    :param cold_ms: per-step solve times without warm start, ms, shape (2, n): wall, CPU.
    :param warm_ms: per-step solve times warm-started along the closed loop, ms, (2, n).
    :param trace_s: wall time of each whole closed-loop trace through the env, s.
    :param iterations: mean IPOPT iterations per warm and per cold solve.
    """

    build_s: float
    cold_ms: np.ndarray
    warm_ms: np.ndarray
    trace_s: np.ndarray
    iterations: tuple[float, float]


def starts(n: int, seed: int = 0) -> np.ndarray:
    """``n`` states drawn uniformly from X0."""
    return np.random.default_rng(seed).uniform(X0_LOW, X0_HIGH, size=(n, 6))


def run_trace(expert: FlyingRobotMPC, env: gym.Env, x0: np.ndarray) -> list[np.ndarray]:
    """One 38-step closed loop of the expert in the env; returns its observations."""
    obs, _ = env.reset(options={"initial_state": x0})
    expert.reset()
    observations = []
    for _ in range(EPISODE_STEPS):
        observations.append(obs)
        action, _ = expert.predict(obs)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return observations


@dataclass(frozen=True)
class ColdSolves:
    """Cold solves of a sequence of observations, one entry per observation.

    :param actions: the normalised actions, (n, 2).
    :param ms: wall and CPU time of each solve, all its attempts, ms, shape (2, n).
    :param iterations: IPOPT iterations of each solve, all its attempts, (n,).
    :param attempts: each solve's attempts.
    """

    actions: np.ndarray
    ms: np.ndarray
    iterations: np.ndarray
    attempts: list[tuple[Attempt, ...]]

    @property
    def failed(self) -> np.ndarray:
        """Whether each solve's last attempt failed."""
        return np.array([a[-1].status not in SUCCESS_STATUSES for a in self.attempts], dtype=bool)

    @property
    def retried(self) -> np.ndarray:
        """Whether each solve went down the ladder."""
        return np.array([len(a) > 1 for a in self.attempts], dtype=bool)

    def rescues(self, part: slice = slice(None)) -> Counter:
        """How many solves of ``part`` each rung rescued (the expert's ``stats.rescues``)."""
        rescued = self.retried[part] & ~self.failed[part]
        return Counter(a[-1].name for a, r in zip(self.attempts[part], rescued, strict=True) if r)

    @staticmethod
    def concat(parts: Sequence[ColdSolves]) -> ColdSolves:
        """The solves of ``parts`` one after the other."""
        return ColdSolves(
            np.concatenate([p.actions for p in parts]),
            np.concatenate([p.ms for p in parts], axis=1),
            np.concatenate([p.iterations for p in parts]),
            [a for p in parts for a in p.attempts],
        )

    def with_rows(self, rows: np.ndarray, other: ColdSolves) -> ColdSolves:
        """A copy whose ``rows`` are ``other``'s solves of the same observations."""
        actions, ms, iterations = self.actions.copy(), self.ms.copy(), self.iterations.copy()
        actions[rows], ms[:, rows], iterations[rows] = other.actions, other.ms, other.iterations
        attempts = list(self.attempts)
        for row, a in zip(rows, other.attempts, strict=True):
            attempts[row] = a
        return ColdSolves(actions, ms, iterations, attempts)


def solve_cold(expert: NMPC, observations: np.ndarray) -> ColdSolves:
    """Each observation solved without a warm start (``episode_start``), in turn."""
    n, iterations, attempts = len(observations), [], []
    actions = np.empty((n, expert._solvers.layout.inputs.shape[1]))
    stats = expert.stats
    start = (stats.solves, stats.retried, Counter(stats.rescues))
    for row, obs in enumerate(observations):
        before = stats.iterations
        actions[row] = expert.predict(obs, episode_start=True)[0]
        iterations.append(stats.iterations - before)
        attempts += expert.last_attempts
    times = [stats.solve_times[-n:], stats.solve_cpu_times[-n:]] if n else [[], []]
    solves = ColdSolves(actions, 1e3 * np.array(times), np.array(iterations), attempts)
    assert stats.solves - start[0] == n, "one solve per observation"
    assert stats.retried - start[1] == solves.retried.sum(), "stats.retried"
    assert Counter(stats.rescues) - start[2] == solves.rescues(), "stats.rescues"
    return solves


def cold_solves(expert: NMPC, observations: np.ndarray, n_jobs: int) -> ColdSolves:
    """:func:`solve_cold` over ``n_jobs`` loky workers, in chunks, in order."""
    chunks = np.array_split(observations, 8 * n_jobs)
    with Parallel(n_jobs=n_jobs) as parallel:
        return ColdSolves.concat(parallel(delayed(solve_cold)(expert, c) for c in chunks))


SOLVES_HEADER = (
    "| states | solves | expert | failures | retried, rescued by | iterations median / p99 / "
    "max | ms median / p99 / max (wall) | CPU ms median / p99 |",
    "|---|---:|---|---:|---|---:|---:|---:|",
)
"""The header of a table of :func:`solves_row` rows."""


def solves_row(states: str, expert: str, solves: ColdSolves, part: slice = slice(None)) -> str:
    """One row of a cold-solve table (:data:`SOLVES_HEADER`): the solves of ``part`` of the
    ``states`` set by the ``expert``; failures with their share, the retried solves and how
    many each rung rescued, iterations and wall and CPU times (all attempts of a solve)."""
    retried = solves.retried[part]
    rescued = ", ".join(f"{k}: {v}" for k, v in solves.rescues(part).items())
    count = len(solves.iterations[part])
    failures = int(solves.failed[part].sum())
    iters = np.percentile(solves.iterations[part], [50, 99, 100])
    wall = np.percentile(solves.ms[0, part], [50, 99, 100])
    cpu = np.percentile(solves.ms[1, part], [50, 99])
    return (
        f"| {states} | {count:,} | {expert} | {failures} ({failures / count:.2%}) | "
        f"{int(retried.sum())}{f' ({rescued})' if rescued else ''} | "
        f"{' / '.join(f'{i:.0f}' for i in iters)} | "
        f"{' / '.join(f'{t:.1f}' for t in wall)} | {' / '.join(f'{t:.1f}' for t in cpu)} |"
    )


def learner_observations(flags: list[str], n: int, folder: Path, seed: int) -> np.ndarray:
    """``n`` observations of a learner's closed loops from uniform starts in X0.

    The learner is trained by the trainer with ``flags``; the observations are drawn without
    replacement from all the steps of twice as many rollouts as ``n`` needs at 38 steps each
    (early learners leave the state box and end sooner).
    """
    from trainers import cegil_dagger
    from trainers.policies import load_policy

    cegil_dagger.main([*flags, "--output-dir", str(folder), "--no-progress"])
    (policy,) = folder.glob("*/policy.pt")
    x0 = starts(2 * math.ceil(n / EPISODE_STEPS), seed)
    traces = rollout(load_policy(policy), make_problem("FlyingRobot-v0"), x0)
    observations = np.concatenate([t.observations for t in traces])
    rng = np.random.default_rng(seed)
    return observations[rng.choice(len(observations), n, replace=False)]


def failure_states(n: int, learners: dict[str, list[str]]) -> dict[str, np.ndarray]:
    """The failure benchmark's observations: ``n / 4`` from each of the two ``learners`` (by
    their trainer flags), ``n / 2`` in the box."""
    with tempfile.TemporaryDirectory() as tmp:
        states = {
            name: learner_observations(flags, n // 4, Path(tmp) / str(seed), seed)
            for seed, (name, flags) in enumerate(learners.items(), start=3)
        }
    box = np.random.default_rng(5).uniform(-BOX_HIGH, BOX_HIGH, size=(n // 2, len(BOX_HIGH)))
    return {**states, "box around the origin and X0": box}


def failure_tables(
    n: int, learners: dict[str, list[str]], n_jobs: int
) -> tuple[str, str, str, int]:
    """Cold solves at the failure benchmark's states without and with the ladder, each
    candidate rung alone on the solves that failed, and the default expert's actions against
    IPOPT's; (the three tables, failures with ladder).

    One pass solves every state with the ladder. A solve that succeeds at its first attempt
    is the same solver call as without the ladder, so only the retried states are solved again
    with ``ladder=()`` to give the figures without it.
    """
    states = failure_states(n, learners)
    observations = np.concatenate(list(states.values()))
    after = cold_solves(FlyingRobotMPC(on_failure="flag"), observations, n_jobs)
    rows = np.flatnonzero(after.retried)
    alone = solve_cold(FlyingRobotMPC(ladder=(), on_failure="flag"), observations[rows])
    assert alone.failed.all(), "a retried state solved without the ladder"
    before = after.with_rows(rows, alone)
    ipopt = cold_solves(FlyingRobotMPC(on_failure="flag", solver="ipopt"), observations, n_jobs)

    table = list(SOLVES_HEADER)
    bounds = np.cumsum([0, *(len(s) for s in states.values())])
    sets = {name: slice(a, b) for name, a, b in zip(states, bounds[:-1], bounds[1:], strict=True)}
    sets["all"] = slice(None)
    solver = default_nlp_solver()
    passes = {f"{solver}, no ladder": before, f"{solver}, ladder": after, "ipopt, ladder": ipopt}
    for name, part in sets.items():
        for label, solves in passes.items():
            table.append(solves_row(name, label, solves, part))
            print(table[-1], flush=True)

    reference = FlyingRobotMPC(tol=1e-10, max_iter=3000, ladder=(), solver="ipopt")
    tight = solve_cold(reference, observations[rows])
    candidates = [
        "| rung, alone | start | IPOPT options | rescued | its iterations median / max "
        "| max abs action error |",
        "|---|---|---|---:|---:|---:|",
    ]
    ladder = default_ladder(solver)
    for rung in CANDIDATES:
        solves = solve_cold(FlyingRobotMPC(ladder=(rung,), on_failure="flag"), observations[rows])
        ok = ~solves.failed
        its = [a[-1].iterations for a, good in zip(solves.attempts, ok, strict=True) if good]
        error = np.abs(solves.actions - tight.actions)[ok]
        options = ", ".join(f"{k} {v}" for k, v in rung.ipopt) or "the expert's tol, max_iter"
        kept = " (in the default ladder)" if rung in ladder else ""
        candidates.append(
            f"| {rung.name}{kept} | {rung.guess} | {options} | {int(ok.sum())} / {len(rows)} | "
            + (f"{np.median(its):.0f} / {max(its)} | {error.max():.1e} |" if its else "- | - |")
        )
        print(candidates[-1], flush=True)
    return (
        "\n".join(table),
        "\n".join(candidates),
        agreement_table(after, ipopt, sets),
        int(after.failed.sum()),
    )


def agreement_table(default: ColdSolves, ipopt: ColdSolves, sets: dict[str, slice]) -> str:
    """How often the default expert's cold action is IPOPT's at the same state, per set."""
    table = [
        "| states | solves | same action as IPOPT's (max abs difference <= 1e-4) "
        "| largest difference | ms median, default / IPOPT (wall) |",
        "|---|---:|---:|---:|---:|",
    ]
    difference = np.abs(default.actions - ipopt.actions).max(axis=1)
    for name, part in sets.items():
        same = int((difference[part] <= 1e-4).sum())
        count = len(difference[part])
        table.append(
            f"| {name} | {count:,} | {same:,} ({same / count:.2%}) | "
            f"{difference[part].max():.2g} | {np.median(default.ms[0, part]):.1f} / "
            f"{np.median(ipopt.ms[0, part]):.1f} |"
        )
        print(table[-1], flush=True)
    return "\n".join(table)


ROBOT = "FlyingRobot-v0"
"""The problem of the full benchmark, and of ``--margin-only`` unless ``--problem`` says."""
MARGIN_SEED = 6
"""Seed of the face draws of :func:`margin_states`."""


def margin_states(
    n: int, margin: float, seed: int = MARGIN_SEED, problem_id: str = ROBOT
) -> np.ndarray:
    """``n`` observations on the faces and corners of the problem's X0 inflated by
    ``margin`` (:meth:`~cegil_gym.problems.Problem.with_margin`, the set the trainer's
    ``--margin`` samples), each with a zero previous action, as a reset gives: first the 2^d
    corners of its d free coordinates (:func:`trainers.falsify.corners` order), then points
    drawn uniformly on its faces (one free coordinate at its low or high end, each face
    equally likely, the others uniform), from ``default_rng(seed)``.

    :param problem_id: the registered problem whose X0 is inflated.
    :raises ValueError: ``n`` smaller than the corners' count.
    """
    from benchmarks.bench_landscape import face_starts  # imports torch: not in the workers
    from trainers.falsify import corners, from_unit

    problem = make_problem(problem_id)
    x0 = problem.with_margin(margin).x0
    d = int((~x0.fixed).sum())
    if n < 2**d:
        raise ValueError(f"{n} states cannot hold the {2**d} corners of X0's {d} free sides")
    u = np.concatenate([corners(d), face_starts(d, n - 2**d, np.random.default_rng(seed))])
    return np.hstack([from_unit(x0, u), np.zeros((n, problem.action_dim))])


def margin_check(n: int, margin: float, n_jobs: int, problem_id: str = ROBOT) -> tuple[str, int]:
    """Cold solves of :func:`margin_states` by the trainer's expert with its ladder, as
    :func:`failure_tables` solves its states; (a paragraph that says what was solved, with
    its one-row table, failures)."""
    problem = make_problem(problem_id)
    x0 = problem.with_margin(margin).x0
    free = [name for name, fixed in zip(problem.state_names, x0.fixed, strict=True) if not fixed]
    corner_count = 2 ** len(free)
    observations = margin_states(n, margin, problem_id=problem_id)
    trainer = problem.expert(**problem.env_kwargs, on_failure="flag")
    solves = cold_solves(trainer, observations, n_jobs)
    expert = f"{trainer.solver}, ladder"
    row = solves_row("faces and corners of the inflated X0", expert, solves)
    print(row, flush=True)
    failures = int(solves.failed.sum())
    sides = ", ".join(
        f"{name} {low:+.4g} .. {high:+.4g}"
        for name, low, high in zip(problem.state_names, x0.low, x0.high, strict=True)
        if name in free
    )
    fixed = ", ".join(
        f"{name} = {low:g}"
        for name, low, fixed_ in zip(problem.state_names, x0.low, x0.fixed, strict=True)
        if fixed_
    )
    text = (
        f"Cold solves on the training margin: {n:,} states of X0 inflated by {margin:g} of each "
        f"free side (`problem.with_margin({margin:g}).x0`, the set that the trainer's "
        f"`--margin {margin:g}` samples; {sides}; {fixed} fixed), previous action zero, as a "
        f"reset gives: all {corner_count} corners of its {len(free)} free coordinates "
        f"({', '.join(free)}), then {n - corner_count:,} drawn uniformly on its "
        f"{2 * len(free)} faces (one free coordinate at its low or high end, each face equally "
        f"likely, the others uniform; seed {MARGIN_SEED}). Each is solved cold "
        f"(`episode_start=True`) by the trainer's expert ({trainer_expert(trainer)}) with its "
        f'ladder (`{type(trainer).__name__}(on_failure="flag")`) in {n_jobs} loky workers, so '
        "wall times include sharing the cores; iterations and times of a solve count all its "
        "attempts. "
        f"Target: 0 failures, {'met' if failures == 0 else 'not met'} "
        f"({failures} of {n:,} failed).\n\n" + "\n".join([*SOLVES_HEADER, row])
    )
    return text, failures


def margin_command(args: argparse.Namespace, default_margin: float) -> str:
    """The command line that reproduces a run with ``args`` (flags at their default left out)."""
    flags = ["--margin-only"] if args.margin_only else []
    if args.problem != ROBOT:
        flags += ["--problem", args.problem]
    if args.margin != default_margin:
        flags += ["--margin", f"{args.margin:g}"]
    if args.states is not None:
        flags += ["--states", str(args.states)]
    return " ".join(["python -m benchmarks.bench_expert", *flags])


def measure(expert_kwargs: dict, n_traces: int) -> VariantResult:
    """Warm solves and trace times along closed loops, then cold solves of the same states."""
    start = time.perf_counter()
    expert = FlyingRobotMPC(**expert_kwargs)
    build_s = time.perf_counter() - start
    env = gym.make("FlyingRobot-v0")
    trace_s, observations = [], []
    for x0 in starts(n_traces):
        start = time.perf_counter()
        observations += run_trace(expert, env, x0)[1:]  # the first step of a trace is cold
        trace_s.append(time.perf_counter() - start)
    times = np.array([expert.stats.solve_times, expert.stats.solve_cpu_times])
    warm_times = times.reshape(2, n_traces, EPISODE_STEPS)[:, :, 1:].reshape(2, -1)
    warm_iters = expert.stats.iterations / expert.stats.solves
    assert expert.stats.warm_solves == warm_times.shape[1], "warm start not taken in the env"

    cold = solve_cold(FlyingRobotMPC(**expert_kwargs), np.array(observations))
    return VariantResult(
        build_s=build_s,
        cold_ms=cold.ms,
        warm_ms=1e3 * warm_times,
        trace_s=np.array(trace_s),
        iterations=(warm_iters, float(cold.iterations.mean())),
    )


def run_traces(expert: FlyingRobotMPC, x0s: np.ndarray) -> int:
    """A joblib task: closed loops from several starts, in a worker's own env."""
    env = gym.make("FlyingRobot-v0")
    for x0 in x0s:
        run_trace(expert, env, x0)
    return len(x0s)


def traces_per_minute(expert: FlyingRobotMPC, n_jobs: int, n_traces: int) -> float:
    """Closed-loop traces per minute with ``n_jobs`` loky workers, one task per trace.

    Each task carries the pickled expert, as the trainer's labelling does; a worker builds the
    solvers at its first unpickle and reuses them. A warm-up round first starts the workers and
    builds there, so the figure counts neither process start-up nor that first build.
    """
    with Parallel(n_jobs=n_jobs) as parallel:
        parallel(delayed(run_traces)(expert, x0[None]) for x0 in starts(2 * n_jobs, seed=2))
        start = time.perf_counter()
        done = sum(parallel(delayed(run_traces)(expert, x0[None]) for x0 in starts(n_traces, 1)))
    return 60 * done / (time.perf_counter() - start)


DEFAULT = "fatrop, MX + JIT (the default where gcc is)"


def trainer_expert(expert: NMPC | None = None) -> str:
    """What the trainer's expert (default ``FlyingRobotMPC()``) runs on this machine."""
    expert = FlyingRobotMPC() if expert is None else expert
    config = expert._config
    expand = config.get("expand", True)  # an expert without the option builds SX
    form = "SX" if expand or (expand is None and not config["jit"]) else "MX"
    compiled = f"{form} + JIT" if config["jit"] else f"{form}, interpreted: no gcc"
    return f"{expert.solver}, {compiled}, max_iter {config['max_iter']}"


WARM_TRACES = 5
"""Closed loops of :func:`warm_steps` (``--quick``: 2)."""


def warm_steps(problem_id: str, n_traces: int, seed: int = 0) -> str:
    """A sentence on the trainer's expert's warm solves along ``n_traces`` closed loops from
    uniform starts of X0 through the env: every step but each loop's first (cold) one."""
    problem = make_problem(problem_id)
    expert = problem.make_expert()
    env = gym.make(problem.env_id, **problem.env_kwargs)
    rng = np.random.default_rng(seed)
    warm_ms, warm_cpu_ms, iterations, steps = [], [], 0, 0
    for x0 in rng.uniform(problem.x0.low, problem.x0.high, (n_traces, problem.state_dim)):
        obs, _ = env.reset(options={"initial_state": x0})
        for step in range(problem.episode_steps):
            before = expert.stats.iterations
            action, _ = expert.predict(obs, episode_start=step == 0)
            if step > 0:
                warm_ms.append(1e3 * expert.stats.solve_times[-1])
                warm_cpu_ms.append(1e3 * expert.stats.solve_cpu_times[-1])
                iterations += expert.stats.iterations - before
                steps += 1
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    assert expert.stats.warm_solves == steps, "warm start not taken in the env"
    return (
        f"Warm solves of the trainer's expert ({trainer_expert(expert)}): {steps:,} steps of "
        f"{n_traces} closed loops from uniform starts of X0 (seed {seed}) through "
        f'`gymnasium.make("{problem.env_id}")`, each loop\'s first, cold, step left out: median '
        f"{np.median(warm_ms):.2f} ms per step (p95 {np.percentile(warm_ms, 95):.2f}) wall, "
        f"{np.median(warm_cpu_ms):.2f} ms CPU (p95 {np.percentile(warm_cpu_ms, 95):.2f}), "
        f"{iterations / steps:.1f} IPOPT iterations a solve."
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--quick", action="store_true", help="fewer traces and states, no BENCHMARKS.md"
    )
    from benchmarks.bench_seeds import default_margin as shell_margin  # torch: not in workers

    parser.add_argument(
        "--problem",
        default=ROBOT,
        help=f"the problem of --margin-only (default {ROBOT}; the full benchmark is the robot's)",
    )
    parser.add_argument(
        "--margin-only",
        action="store_true",
        help='only the cold solves on the training margin; writes the "Expert on the training '
        'margin" section',
    )
    parser.add_argument(
        "--margin",
        type=float,
        default=None,
        help="the training margin of those states (default the problem's, or 0.05: "
        "benchmarks.bench_seeds.default_margin)",
    )
    parser.add_argument(
        "--states",
        type=int,
        default=None,
        help="states on the training margin (default 1,000; --quick: 40, or the 2^d corners "
        "and 16 more where they are more)",
    )
    args = parser.parse_args(argv)
    if args.problem != ROBOT and not args.margin_only:
        parser.error(f"--problem {args.problem} needs --margin-only")
    problem = make_problem(args.problem)
    default_margin = shell_margin(problem)
    if args.margin is None:
        args.margin = default_margin
    corner_count = 2 ** int((~problem.with_margin(args.margin).x0.fixed).sum())
    quick_n = max(40, corner_count + 16)
    margin_n = args.states if args.states is not None else quick_n if args.quick else 1_000
    load_before = os.getloadavg()[0]
    if args.margin_only:
        text, _ = margin_check(margin_n, args.margin, n_jobs=2, problem_id=args.problem)
        if args.problem != ROBOT:  # the robot's warm solves are the "Expert (NMPC)" section's
            text += "\n\n" + warm_steps(args.problem, 2 if args.quick else WARM_TRACES)
        body = f"{text}\n\n{load_note(load_before)} (wall times grow with it, CPU times less)."
        print(body)
        if not args.quick:
            command = margin_command(args, default_margin)
            title = "Expert on the training margin"
            write_section(title if args.problem == ROBOT else f"{title} ({args.problem})", body,
                          command)  # fmt: skip
        return
    n_traces = 3 if args.quick else 10
    n_states = 200 if args.quick else 20_000
    variants = {
        "IPOPT, SX": {"solver": "ipopt", "expand": True, "jit": False},
        "IPOPT, SX without ladder": {"solver": "ipopt", "expand": True, "jit": False, "ladder": ()},
        "IPOPT, SX + JIT": {"solver": "ipopt", "expand": True, "jit": True},
        "IPOPT, MX": {"solver": "ipopt", "expand": False, "jit": False},
        "IPOPT, MX + JIT": {"solver": "ipopt", "expand": False, "jit": True},
        "fatrop, SX": {"solver": "fatrop", "expand": True, "jit": False},
        DEFAULT: {"solver": "fatrop", "expand": False, "jit": True},
    }
    table = [
        "| variant | build s | warm median ms | warm p95 ms | cold median ms | cold p95 ms "
        "| iters/solve in loop / cold | trace median s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    meets_solve, meets_trace = [], []
    for name, kwargs in variants.items():
        r = measure(kwargs, n_traces)
        if np.median(r.warm_ms[0]) <= 3:
            meets_solve.append(name)
        if np.median(r.trace_s) <= 0.2:
            meets_trace.append(name)
        cells = [
            f"{np.percentile(t[0], q):.2f} / {np.percentile(t[1], q):.2f}"
            for t in (r.warm_ms, r.cold_ms)
            for q in (50, 95)
        ]
        table.append(
            f"| {name} | {r.build_s:.2f} | {' | '.join(cells)} | {r.iterations[0]:.1f} / "
            f"{r.iterations[1]:.1f} | {np.median(r.trace_s):.3f} |"
        )
        print(table[-1], flush=True)

    rates = ["| variant | n_jobs | traces/min |", "|---|---:|---:|"]
    for name in ("IPOPT, SX", "IPOPT, MX + JIT", DEFAULT):
        expert = FlyingRobotMPC(**variants[name])
        for n_jobs in (1, 2):
            rate = traces_per_minute(expert, n_jobs, 4 * n_traces)
            rates.append(f"| {name} | {n_jobs} | {rate:,.0f} |")
            print(rates[-1], flush=True)

    learners = QUICK_LEARNERS if args.quick else LEARNERS
    failures, candidates, agreement, remaining = failure_tables(n_states, learners, n_jobs=2)
    margin_text, margin_failures = margin_check(margin_n, args.margin, n_jobs=2)

    body = (
        f"{n_traces} closed loops from seeded random starts in X0 through "
        '`gymnasium.make("FlyingRobot-v0")`, horizon 30, tol 1e-6. Warm: steps 2-38 of each '
        "loop, warm-started from the shifted previous solution (primal and dual; fatrop ignores "
        "the dual). Cold: the same states solved again without a warm start (the solver's "
        "defaults, coasting guess). Solve times are wall / CPU time of the solver call "
        "(`stats.solve_times`, `stats.solve_cpu_times`); "
        "a trace is the wall time of the whole 38-step loop (solves, env steps, Python). JIT "
        "libraries come from the disk cache (build s: loading it). Targets: "
        "warm median <= 3 ms, trace <= 0.2 s.\n\n"
        + "\n".join(table)
        + f"\n\nTraces per minute ({4 * n_traces} traces, one joblib task each carrying the "
        "pickled expert; a worker builds its solvers once, in a warm-up round):\n\n"
        + "\n".join(rates)
        + f"\n\nCold solves at the states that imitation asks about: {n_states // 4:,} "
        "observations from the closed loops of each of two learners that the trainer trains "
        "here (CEGIL's first network on the quick epsilon-net, `"
        + " ".join(learners["early learner"])
        + "`, and the last network of `"
        + " ".join(learners["final learner"])
        + f"`; rollouts from uniform starts in X0, observations drawn from all their steps), "
        f"and {n_states // 2:,} uniform observations in the box centred on the origin that "
        "reaches X0 (x1, x2 within +-3.8, X0's angle and rates, any previous action). Each is "
        f"solved cold (`episode_start=True`) by the trainer's expert ({trainer_expert()}) in 2 "
        "loky workers, so wall times include sharing the cores. Ladder: the solver's default "
        f"(fatrop: `FATROP_LADDER`, {', '.join(r.name for r in FATROP_LADDER)}; IPOPT: `LADDER`, "
        f"{', '.join(r.name for r in LADDER)}); a solve that succeeds at its first "
        "attempt is the same solver call without it, so the figures without the ladder are "
        "that pass with the retried states solved again with `ladder=()`. Iterations and times "
        "of a solve count all its attempts; the IPOPT rows solve the same states with "
        '`solver="ipopt"` and its ladder.\n\n'
        + failures
        + "\n\nThe default expert's cold actions against IPOPT's at the same states (both local "
        "solvers of the same NLP, from the same coasting guess; where they differ, they settled "
        "in different local minima):\n\n"
        + agreement
        + "\n\nEach rung alone after the default expert's failed first attempt, on those states "
        "(a rung runs IPOPT with its options); its iterations "
        "over the rescued ones; the action error against an IPOPT tol 1e-10 solve (max_iter 3000) "
        "of the same state:\n\n"
        + candidates
        + "\n\nThe shifted plan is not a candidate: a cold solve has none (`episode_start` drops "
        "it). The IPOPT SX rows above with and without the ladder time the same solves: none of "
        "those failed, so the ladder never ran there.\n\n"
        + margin_text
        + f"\n\nWarm median <= 3 ms (wall): {', '.join(meets_solve) or 'none'}. "
        f"Trace <= 0.2 s: {', '.join(meets_trace) or 'none'}. "
        f"Failed cold solves with the ladder: {remaining} (target 0); on the training margin: "
        f"{margin_failures} (target 0). "
        f"{load_note(load_before)} (wall times grow with it, CPU times less)."
    )
    print(body)
    if not args.quick:
        write_section("Expert (NMPC)", body, margin_command(args, default_margin))


if __name__ == "__main__":
    main()
