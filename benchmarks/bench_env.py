"""Steps per second of FlyingRobot-v0 (single, through gymnasium.make) and its vector twin.

Run: ``python -m benchmarks.bench_env`` (``--quick``: fewer steps, prints only); writes the
"Environment" section of BENCHMARKS.md.
Targets on a 2-core machine: single >= 10,000 steps/s; vector >= 500,000 env-steps/s at 8192.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import gymnasium as gym
import numpy as np

import cegil_gym  # noqa: F401  (registers the env)
from benchmarks.common import median_time, write_section


def single_env_rate(steps: int) -> float:
    """Env-steps per second of one env made by ``gymnasium.make`` (with its default wrappers)."""
    env = gym.make("FlyingRobot-v0")
    actions = np.random.default_rng(0).uniform(-0.2, 0.2, (steps, 2)).astype(np.float32)

    def run() -> None:
        env.reset(seed=0)
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()

    return steps / median_time(run)


def vector_env_rate(num_envs: int, steps: int) -> float:
    """Env-steps per second of the vector entry point with ``num_envs`` robots."""
    envs = gym.make_vec(
        "FlyingRobot-v0", num_envs=num_envs, vectorization_mode="vector_entry_point"
    )
    actions = np.random.default_rng(0).uniform(-0.2, 0.2, (num_envs, 2)).astype(np.float32)
    envs.reset(seed=0)

    def run() -> None:
        for _ in range(steps):
            envs.step(actions)

    return num_envs * steps / median_time(run)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer steps, no BENCHMARKS.md")
    args = parser.parse_args(argv)
    steps = 2_000 if args.quick else 20_000
    single = single_env_rate(steps)
    rows = [("single env, gymnasium.make", 1, single, 10_000)]
    for n in (1024, 8192):
        rows.append(("vector env", n, vector_env_rate(n, 5 if args.quick else 40), 500_000))
    table = ["| env | N | env-steps/s | target | ratio to single |", "|---|---:|---:|---:|---:|"]
    for name, n, rate, target in rows:
        table.append(f"| {name} | {n} | {rate:,.0f} | {target:,} | {rate / single:.1f}x |")
    print("\n".join(table))
    if not args.quick:
        write_section(
            "Environment",
            "Median of 5 repeats.\n\n" + "\n".join(table),
            "python -m benchmarks.bench_env",
        )


if __name__ == "__main__":
    main()
