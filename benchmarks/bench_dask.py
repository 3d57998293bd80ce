"""Nominal expert traces per minute with joblib and on a Dask LocalCluster, the per-task
overhead of the cluster, and what k machines should give.

Run from the repository root: ``python -m benchmarks.bench_dask``; writes the "Expert on a Dask
cluster" section of BENCHMARKS.md. The same seeded starts of X0 go through
:func:`cegil_gym.rollout.rollout` (``batched=False``, as ``simNominal`` runs them) with joblib
``n_jobs`` = 1 and 2 and with ``--scheduler local:2``'s executor; each pool first runs a warm-up
round, so that no figure counts process start-up or a worker's solver build.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable, Sequence

import numpy as np

from benchmarks.common import load_note, median_time, write_section
from cegil_gym.executors import IN_PROCESS, DaskExecutor, Executor, JoblibExecutor, connect
from cegil_gym.flying_robot.problem import SETTINGS
from cegil_gym.problems import Problem, make_problem
from cegil_gym.rollout import RolloutOptions, Trajectory, rollout
from trainers.grid import get_init_samples

LOCAL_WORKERS = 2
MACHINES = (1, 2, 4, 8, 16)
NEIGH_BATCH = SETTINGS["neigh_budget"]
"""Traces of one fixAndMerge at the flying robot's default ``--neigh-budget``."""


def _no_op(*task: object) -> list[Trajectory]:
    """A task that simulates nothing: what scheduling, transfer and unpickling cost."""
    return []


def overhead(
    executor: DaskExecutor, payload: tuple[object, ...], tasks: int
) -> tuple[float, float]:
    """Seconds per no-op task carrying ``payload`` (a chunk's arguments): one task at a time
    (the round trip a worker waits for if nothing is queued), and ``tasks`` at once
    (what the scheduler sustains)."""
    latency = median_time(lambda: list(executor.map(_no_op, [payload])), repeats=tasks // 4)
    pipelined = median_time(lambda: list(executor.map(_no_op, [payload] * tasks)), repeats=3)
    return latency, pipelined / tasks


def traces_per_minute(
    simulators: dict[str, Callable[[np.ndarray], object]], starts: np.ndarray, repeats: int
) -> dict[str, float]:
    """Median traces per minute of each ``simulate(starts)``, after a warm-up round each; the
    repeats take turns, so that a change of the machine's load hits every executor alike."""
    for simulate in simulators.values():
        simulate(starts[: 2 * LOCAL_WORKERS])
    seconds: dict[str, list[float]] = {name: [] for name in simulators}
    for _ in range(repeats):
        for name, simulate in simulators.items():
            seconds[name].append(median_time(lambda s=simulate: s(starts), repeats=1))
    return {name: 60 * len(starts) / float(np.median(t)) for name, t in seconds.items()}


def batch_minutes(traces: int, workers: int, task_size: int, seconds_per_trace: float) -> float:
    """Minutes of one rollout of ``traces`` expert traces on ``workers`` worker processes,
    chunked as :func:`cegil_gym.rollout.rollout` chunks them (whole waves of chunks)."""
    tasks = min(math.ceil(traces / task_size), 4 * workers)
    waves = math.ceil(tasks / workers)
    return waves * math.ceil(traces / tasks) * seconds_per_trace / 60


def projection(
    rate: float, task_size: int, pipelined: float, default_starts: int
) -> tuple[list[str], int]:
    """Rows of what k machines like this one (``LOCAL_WORKERS`` workers each) should give.

    Each machine adds its measured LocalCluster ``rate`` until the scheduler, at ``pipelined``
    seconds per task, is the limit. Returns the rows and the most workers that still scale.
    """
    seconds_per_trace = LOCAL_WORKERS * 60 / rate  # one worker process's, under this load
    capacity = 60 * task_size / pipelined  # traces per minute the scheduler can hand out
    rows = []
    for k in MACHINES:
        workers = k * LOCAL_WORKERS
        expected = min(k * rate, capacity)
        net, neigh = (
            batch_minutes(n, workers, task_size, seconds_per_trace)
            for n in (default_starts, NEIGH_BATCH)
        )
        rows.append(f"| {k} | {workers} | {expected:,.0f} | {net:.1f} | {60 * neigh:.0f} |")
    return rows, int(capacity / (60 / seconds_per_trace))


def measure(problem: Problem, starts: np.ndarray, repeats: int, no_ops: int) -> dict[str, float]:
    """Traces per minute on each executor, and the cluster's per-task overhead (``no_ops``
    no-op tasks)."""
    expert = problem.make_expert()

    options = RolloutOptions(batched=False, catch=problem.expert_failures)

    def on(executor: Executor) -> Callable[[np.ndarray], object]:
        return lambda s: rollout(expert, problem, s, options, executor=executor)

    with connect(f"local:{LOCAL_WORKERS}") as executor:
        simulators = {
            "joblib 1": on(IN_PROCESS),
            "joblib 2": on(JoblibExecutor(2)),
            "dask": on(executor),
        }
        figures = traces_per_minute(simulators, starts, repeats)
        for name, rate in figures.items():
            print(f"{name}: {rate:,.0f} traces/min", flush=True)
        chunk = slice(executor.task_size)
        payload = (expert, problem, starts[chunk], np.zeros((executor.task_size, 2)),
                   problem.episode_steps, False, problem.expert_failures)  # fmt: skip
        figures["latency"], figures["pipelined"] = overhead(executor, payload, no_ops)
    return figures


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer traces, no BENCHMARKS.md")
    args = parser.parse_args(argv)
    n_traces, repeats, no_ops = (6, 1, 20) if args.quick else (40, 3, 200)
    problem = make_problem("FlyingRobot-v0")
    starts = np.random.default_rng(0).uniform(problem.x0.low, problem.x0.high, (n_traces, 6))
    load_before = os.getloadavg()[0]
    started = time.perf_counter()
    f = measure(problem, starts, repeats, no_ops)
    task_size = DaskExecutor.task_size
    serial_trace = 60 / f["joblib 1"]
    share = f["latency"] / (task_size * serial_trace)
    default_starts = len(get_init_samples(problem.x0, 0.3))
    rows, scaling_workers = projection(f["dask"], task_size, f["pipelined"], default_starts)

    body = (
        f"{n_traces} seeded uniform starts of X0, 38-step expert traces (`rollout(..., "
        "batched=False)`, as simNominal runs them), the same starts on every executor, median "
        f"of {repeats} taken in turns after a warm-up round:\n\n"
        "| executor | worker processes | traces/min |\n|---|---:|---:|\n"
        f"| joblib `--n-jobs 1` (in-process) | 1 | {f['joblib 1']:,.0f} |\n"
        f"| joblib `--n-jobs 2` | 2 | {f['joblib 2']:,.0f} |\n"
        f"| Dask `--scheduler local:{LOCAL_WORKERS}` | {LOCAL_WORKERS} | {f['dask']:,.0f} |\n\n"
        f"Per-task overhead on the LocalCluster, a no-op task carrying a chunk's arguments (the "
        f"expert, the problem, {task_size} starts): {1e3 * f['latency']:.1f} ms one at a time, "
        f"{1e3 * f['pipelined']:.1f} ms per task when many are queued. Against a chunk of "
        f"{task_size} traces ({1e3 * serial_trace:.0f} ms each here, serially) that is "
        f"{100 * share:.1f}% of the solve time at worst (target < 5%: "
        f"{'met' if share < 0.05 else 'NOT met'}).\n\n"
        f"What k machines like this one should give, each running `dask worker ADDRESS "
        f"--nworkers {LOCAL_WORKERS} --nthreads 1`: each adds the LocalCluster's rate above until "
        f"the scheduler, at {1e3 * f['pipelined']:.1f} ms a task, hands out tasks no faster "
        f"(about {scaling_workers:,} worker processes at this trace time); times of one rollout "
        f"as rollout chunks it ({task_size}+ traces a task, at most 4 tasks a worker), the "
        f"default run's epsilon-net ({default_starts} traces) and one fixAndMerge at "
        f"`--neigh-budget {NEIGH_BATCH}`:\n\n"
        "| machines | worker processes | traces/min | epsilon-net, min | fixAndMerge, s |\n"
        "|---:|---:|---:|---:|---:|\n" + "\n".join(rows) + "\n\n"
        "Only the expert's phase (`expert` in the iteration line) scales so; training, "
        "falsification and validation stay on the trainer's machine. A fixAndMerge of "
        f"{NEIGH_BATCH} traces is cut into at most {math.ceil(NEIGH_BATCH / task_size)} tasks, "
        "so workers beyond that many idle in it. The projection assumes machines as loaded as "
        "this one was, and a network whose round trip stays far below a trace's time. "
        f"{load_note(load_before)}; the 2 cores are shared, so 2 worker processes get less than "
        f"2 cores. Benchmark wall time {time.perf_counter() - started:.0f} s."
    )
    print(body)
    if not args.quick:
        write_section("Expert on a Dask cluster", body, "python -m benchmarks.bench_dask")


if __name__ == "__main__":
    main()
