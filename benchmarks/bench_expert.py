"""Solve times of the NMPC expert and closed-loop traces per minute (SX/MX, with/without JIT).

Run: ``python -m benchmarks.bench_expert``; writes the "Expert (NMPC)" section of BENCHMARKS.md.
Targets on a 2-core machine: warm median <= 3 ms per step, one 15 s trace (38 steps) <= 0.2 s.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from joblib import Parallel, delayed

from benchmarks.common import load_note, write_section
from cegil_gym import EPISODE_STEPS
from cegil_gym.experts import FlyingRobotMPC

X0_LOW = np.array([3.8, 3.8, -2.5, -1.6, -1.6, -0.8])
X0_HIGH = np.array([3.8, 3.8, 2.5, 1.6, 1.6, 0.8])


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

    cold = FlyingRobotMPC(**expert_kwargs)
    for obs in observations:
        cold.predict(obs, episode_start=True)
    return VariantResult(
        build_s=build_s,
        cold_ms=1e3 * np.array([cold.stats.solve_times, cold.stats.solve_cpu_times]),
        warm_ms=1e3 * warm_times,
        trace_s=np.array(trace_s),
        iterations=(warm_iters, cold.stats.iterations / cold.stats.solves),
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer traces, no BENCHMARKS.md")
    args = parser.parse_args()
    n_traces = 3 if args.quick else 10
    variants = {
        "SX": {"expand": True},
        "SX + JIT": {"expand": True, "jit": True},
        "MX": {"expand": False},
        "MX + JIT": {"expand": False, "jit": True},
    }
    load_before = os.getloadavg()[0]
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
    for name in ("SX", "SX + JIT"):
        expert = FlyingRobotMPC(**variants[name])
        for n_jobs in (1, 2):
            rate = traces_per_minute(expert, n_jobs, 4 * n_traces)
            rates.append(f"| {name} | {n_jobs} | {rate:,.0f} |")
            print(rates[-1], flush=True)

    body = (
        f"{n_traces} closed loops from seeded random starts in X0 through "
        '`gymnasium.make("FlyingRobot-v0")`, horizon 30, tol 1e-6. Warm: steps 2-38 of each '
        "loop, warm-started from the shifted previous solution (primal and dual). Cold: the same "
        "states solved again without a warm start (IPOPT defaults, coasting guess). Solve times "
        "are wall / CPU time of the solver call (`stats.solve_times`, `stats.solve_cpu_times`); "
        "a trace is the wall time of the whole 38-step loop (solves, env steps, Python). JIT "
        "libraries come from the disk cache (a first build compiles for ~20-40 s). Targets: "
        "warm median <= 3 ms, trace <= 0.2 s.\n\n"
        + "\n".join(table)
        + f"\n\nTraces per minute ({4 * n_traces} traces, one joblib task each carrying the "
        "pickled expert; a worker builds its solvers once, in a warm-up round):\n\n"
        + "\n".join(rates)
        + f"\n\nWarm median <= 3 ms (wall): {', '.join(meets_solve) or 'none'}. "
        f"Trace <= 0.2 s: {', '.join(meets_trace) or 'none'}. "
        f"{load_note(load_before)} (wall times grow with it, CPU times less).\n\n"
        "Tried while tuning (warm solves, same loops): IPOPT's gradient scaling and MUMPS' "
        "scaling off saves ~0.3-0.5 ms per solve (kept); `mu_strategy adaptive` takes 2.5 "
        "instead of 3.4 iterations but each costs more, no gain (dropped); without dual warm "
        "start IPOPT needs ~15 iterations (~17 ms); gcc -O2 runs as fast as -O1 but compiles "
        "in ~50 s instead of ~18 s (-O1 kept), -O0 halves the gain."
    )
    print(body)
    if not args.quick:
        write_section("Expert (NMPC)", body, "python -m benchmarks.bench_expert")


if __name__ == "__main__":
    main()
