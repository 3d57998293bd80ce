"""Cost of one control step: the NMPC expert vs the imitation network at batch 1.

Run: ``python -m benchmarks.bench_controller [--quick] [--policy PATH]``; writes the
"Controller cost" section of BENCHMARKS.md (not with ``--quick``). The expert's steps are warm
solves along its own closed loops (the whole ``predict`` call); the learner's are the same
observations, one at a time, through SB3's ``predict``, through ``trainers.policies.act`` and
through plain NumPy matmuls. The learner is the paper's network (6 x 256 ReLU), untrained
unless ``--policy`` names a saved one: its weights do not change its cost. Goal: the expert
costs >= 100x the learner.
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
from torch import nn

from benchmarks.bench_expert import run_trace, starts
from benchmarks.common import load_note, median_time, write_section
from cegil_gym.experts import FlyingRobotMPC
from trainers import load_policy
from trainers.policies import ImitationPolicy, act, make_policy


def numpy_forward(policy: ImitationPolicy) -> Callable[[np.ndarray], np.ndarray]:
    """The deployed action of ``policy`` as NumPy matmuls, free of torch's per-op dispatch.

    :return: a function of observations (..., obs_dim) -> float32 actions in the action box.
    """
    if policy.activation_fn is not nn.ReLU:
        raise ValueError(f"numpy_forward needs ReLU hidden layers, got {policy.activation_fn}")
    mean = policy.normalizer.mean.cpu().numpy()
    std = policy.normalizer.std.cpu().numpy()
    layers = [
        (m.weight.detach().cpu().numpy().T.copy(), m.bias.detach().cpu().numpy())
        for m in policy.mlp
        if isinstance(m, nn.Linear)
    ]
    low, high = policy.action_space.low, policy.action_space.high

    def forward(obs: np.ndarray) -> np.ndarray:
        h = (np.asarray(obs, dtype=np.float32) - mean) / std
        for weight, bias in layers[:-1]:
            h = np.maximum(h @ weight + bias, 0.0)
        weight, bias = layers[-1]
        squashed = np.tanh(h @ weight + bias)
        return np.clip(low + 0.5 * (squashed + 1.0) * (high - low), low, high)

    return forward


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


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, no BENCHMARKS.md")
    parser.add_argument("--policy", type=Path, help="a saved learner (default: untrained 6x256)")
    args = parser.parse_args(argv)
    n_traces = 1 if args.quick else 10
    load_before = os.getloadavg()[0]
    experts: dict[str, dict] = {"SX (the trainer's)": {}}
    if not args.quick:  # a JIT library compiles for ~20-40 s when it is not cached
        experts["SX + JIT"] = {"jit": True}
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
    forward = numpy_forward(policy)
    mismatch = np.abs(forward(observations) - act(policy, observations)).max()
    steps = {
        "learner, SB3 predict": lambda obs: policy.predict(obs, deterministic=True),
        "learner, trainers.policies.act": lambda obs: act(policy, obs),
        "learner, NumPy matmuls": forward,
    }
    learner_ms = {name: 1e3 * learner_step(step, observations) for name, step in steps.items()}

    lines = [
        "| controller | median ms / step | "
        + " | ".join(f"{name.removeprefix('expert, ')} / this" for name in expert_ms)
        + " |",
        "|---|---:|" + "---:|" * len(expert_ms),
    ]
    for name, ms in {**expert_ms, **learner_ms}.items():
        ratios = " | ".join(f"{reference / ms:,.1f}x" for reference in expert_ms.values())
        lines.append(f"| {name} | {ms:.4f} | {ratios} |")
    learner = f"`{args.policy.name}`" if args.policy else "the paper's network, 6 x 256 ReLU"
    body = (
        f"Expert: warm solves along {n_traces} closed loops from seeded random starts in X0 "
        f"(steps 2-38, {len(observations)} steps; wall time of the whole `predict` call, horizon "
        f"30, JIT library from the disk cache). Learner: {learner}, one observation per call on "
        f"the same observations, median of 7 passes. NumPy and `act` agree to {mismatch:.1e}. "
        f"Goal: expert / learner >= 100x. {load_note(load_before)}.\n\n" + "\n".join(lines)
    )
    print(body)
    if not args.quick:
        command = "python -m benchmarks.bench_controller"
        write_section(
            "Controller cost", body, command + (f" --policy {args.policy}" if args.policy else "")
        )


if __name__ == "__main__":
    main()
