"""Cost of one control step: the NMPC expert vs the imitation network, in torch and deployed.

Run: ``python -m benchmarks.bench_controller [--quick] [--policy PATH]``; writes the
"Controller cost" section of BENCHMARKS.md (not with ``--quick``). The expert's steps are warm
solves along its own closed loops (the whole ``predict`` call); the learner's are the same
observations, one at a time (batch 1) and 1,000 at a time, through SB3's ``predict``, through
``trainers.policies.act`` and through ``predict`` of the two exports of ``trainers.export``
(``cegil_gym.deploy.ExportedPolicy``: ONNX Runtime, NumPy). The learner is the paper's network
(6 x 256 ReLU), untrained unless ``--policy`` names a saved one: its weights do not change its
cost. Goals: a deployable path at <= 30 us per batch-1 step and >= 200x faster than the
trainer's NMPC.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from benchmarks.bench_expert import run_trace, starts
from benchmarks.common import load_note, median_time, write_section
from cegil_gym.deploy import OPSET, Network
from cegil_gym.flying_robot.expert import FlyingRobotMPC
from trainers import load_policy
from trainers.export import check_actions, export_bytes, network_of
from trainers.policies import act, make_policy

BATCH = 1000
"""Observations per call of the batched rows."""
TRAINER = "expert, NMPC (the trainer's default)"
"""The row of the expert that the trainer runs, the goals' reference."""
GOAL_MS, GOAL_RATIO = 0.030, 200
"""A deployable batch-1 step: at most 30 us, and at least 200x faster than the trainer's NMPC."""


def expert_steps(expert: FlyingRobotMPC, n_traces: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall times (s) of the expert's warm ``predict`` calls along closed loops, and their
    observations.

    The loops are run once through the env to record them, then replayed step by step, timing
    each call; the first step of a loop (a cold solve) is left out.
    """
    env = gym.make("FlyingRobot-v0")
    loops = [run_trace(expert, env, x0) for x0 in starts(n_traces)]
    warm_before = expert.stats.warm_solves
    times = []
    for observations in loops:
        expert.reset()
        for k, obs in enumerate(observations):
            start = time.perf_counter()
            expert.predict(obs)
            if k:
                times.append(time.perf_counter() - start)
    assert expert.stats.warm_solves - warm_before == len(times), "warm start not taken"
    return np.array(times), np.concatenate([loop[1:] for loop in loops])


def learner_step(step: Callable[[np.ndarray], object], observations: np.ndarray) -> float:
    """Median wall time (s) of one call of ``step`` at batch 1, over passes on the observations."""

    def one_pass() -> None:
        for obs in observations:
            step(obs)

    return median_time(one_pass, repeats=7) / len(observations)


def batch_call(step: Callable[[np.ndarray], object], batch: np.ndarray) -> float:
    """Median wall time (s) of one call of ``step`` on the whole ``batch``."""
    return median_time(lambda: step(batch), repeats=7, number=5)


def products_step(network: Network) -> Callable[[np.ndarray], object]:
    """One batch-1 step of only the network's matrix products (float32, NumPy): no scaling,
    bias, activation or call overhead, the arithmetic floor of any float32 path."""

    def step(obs: np.ndarray) -> None:
        h = obs.astype(np.float32)
        for weight in network.weights:
            h = h @ weight

    return step


def goals(batch1_ms: dict[str, float], trainer_ms: float, floor_ms: float) -> str:
    """Which deployable path meets the goals (<= 30 us at batch 1, >= 200x the trainer's NMPC),
    and how the ratio goal compares with the floor of the network's products."""
    name, ms = min(batch1_ms.items(), key=lambda item: item[1])
    met = ms <= GOAL_MS and trainer_ms / ms >= GOAL_RATIO
    return (
        f"Fastest deployable path at batch 1: {name.removeprefix('learner, ')}, "
        f"{1e3 * ms:.1f} us per step, {trainer_ms / ms:,.0f}x faster than the trainer's NMPC: "
        + ("it meets both goals" if met else "it misses a goal")
        + f" (<= {1e3 * GOAL_MS:g} us, >= {GOAL_RATIO}x). {GOAL_RATIO}x the NMPC is "
        f"{1e3 * trainer_ms / GOAL_RATIO:.1f} us; the network's matrix products alone take "
        f"{1e3 * floor_ms:.1f} us"
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, no BENCHMARKS.md")
    parser.add_argument("--policy", type=Path, help="a saved learner (default: untrained 6x256)")
    args = parser.parse_args(argv)
    n_traces = 1 if args.quick else 10
    load_before = os.getloadavg()[0]
    experts: dict[str, dict] = {"(the trainer's default)": {}}
    if not args.quick:
        experts["SX, interpreted"] = {"jit": False, "expand": True}
    expert_ms = {}
    for name, kwargs in experts.items():
        times, observations = expert_steps(FlyingRobotMPC(**kwargs), n_traces)
        expert_ms[f"expert, NMPC {name}"] = 1e3 * np.median(times)

    env = gym.make("FlyingRobot-v0")
    if args.policy is None:
        torch.manual_seed(0)
        policy = make_policy("imitation", env.observation_space, env.action_space)
    else:
        policy = load_policy(args.policy)
    policy.set_training_mode(False)
    # Every learner on one thread, as the ONNX Runtime session. On torch's default two threads
    # SB3's batch-1 predict took 4.0 ms at load 6.0, on one 0.30 ms at load 5.1 (measured).
    torch.set_num_threads(1)
    exports = {
        f"learner, {name} export, predict": export_bytes(policy, fmt)[1]
        for fmt, name in (("onnx", "ONNX Runtime"), ("numpy", "NumPy"))
    }
    mismatch = max(check_actions(policy, e, observations) for e in exports.values())
    steps = {
        "learner, SB3 predict (torch)": lambda obs: policy.predict(obs, deterministic=True),
        "learner, trainers.policies.act (torch)": lambda obs: act(policy, obs),
        **{name: exported.predict for name, exported in exports.items()},
    }
    floor = "learner, its matrix products alone (NumPy float32, the floor)"
    batch = np.resize(observations, (BATCH, observations.shape[1]))
    learner_ms = {name: 1e3 * learner_step(step, observations) for name, step in steps.items()}
    learner_ms[floor] = 1e3 * learner_step(products_step(network_of(policy)), observations)
    batch_ms = {name: 1e3 * batch_call(step, batch) for name, step in steps.items()}

    lines = [
        "| controller | batch 1: median ms / step | "
        + " | ".join(f"{name.removeprefix('expert, ')} / this" for name in expert_ms)
        + f" | batch {BATCH:,}: ms / call | us / observation |",
        "|---|---:|" + "---:|" * len(expert_ms) + "---:|---:|",
    ]
    for name, ms in {**expert_ms, **learner_ms}.items():
        ratios = " | ".join(f"{reference / ms:,.1f}x" for reference in expert_ms.values())
        batched = (
            f"{batch_ms[name]:.3f} | {1e3 * batch_ms[name] / BATCH:.2f}"
            if name in batch_ms
            else "- | -"
        )
        lines.append(f"| {name} | {ms:.4f} | {ratios} | {batched} |")
    learner = f"`{args.policy.name}`" if args.policy else "the paper's network, 6 x 256 ReLU"
    deployable = {name: learner_ms[name] for name in exports}
    verdict = goals(deployable, expert_ms[TRAINER], learner_ms[floor])
    body = (
        f"Expert: warm solves along {n_traces} closed loops from seeded random starts in X0 "
        f"(steps 2-38, {len(observations)} steps; wall time of the whole `predict` call, horizon "
        f"30, JIT library from the disk cache). Learner: {learner}, in torch and as its two "
        f"exports (`python -m trainers.export`: ONNX opset {OPSET} on one ONNX Runtime thread, "
        f"NumPy arrays), on the same observations: one per call (batch 1), median of 7 passes, "
        f"and {BATCH:,} per call (the observations repeated), median of 7 x 5 calls. The exports "
        f"and `act` agree to {mismatch:.1e}. {verdict}. "
        f"{load_note(load_before)}.\n\n" + "\n".join(lines)
    )
    print(body)
    if not args.quick:
        command = "python -m benchmarks.bench_controller"
        write_section(
            "Controller cost", body, command + (f" --policy {args.policy}" if args.policy else "")
        )


if __name__ == "__main__":
    main()
