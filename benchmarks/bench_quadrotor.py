"""The quadrotor: ARCH-COMP's published network vs the NMPC vs our CEGIL learner.

Run: ``python -m benchmarks.bench_quadrotor [--cegil-run DIR] [--samples N]
[--expert-samples M] [--quick]``; writes the "Quadrotor" section of BENCHMARKS.md (not with
``--quick``). Without ``--cegil-run`` it first trains the learner as a user would,
``python -m trainers.cegil_dagger --problem QuadRotor-v0`` on its defaults, and reports that
run's status, iterations, expert solves, wall time and certificate.

Every controller is judged on the same held-out uniform starts of X0 (seed
``trainers.certificate.HELD_OUT_SEED``), as :mod:`benchmarks.bench_acc` judges the ACC's and
with its ``judge`` and ``row``: the published network and the learner on all N, the NMPC on
the first M of them (a closed loop of the NMPC costs ~0.2 s). Per controller: violations of
Phi_QUAD(p_bar) (a NaN rho, from an episode that left the state box, is one), the minimum and
median rho, sigma (the volume of the False domain of its Pareto front over the expert's, both
mined from the traces of the M starts the expert ran from) and the episodes that left the
state box.

Then the speed of each controller at batch 1, as it would run on the quadrotor: the NMPC's
warm solve, and each network's step in the deployed form (its ONNX Runtime session on one
thread, ``trainers.policies.judging_form``), median over the steps of a few closed loops
from X0; the issue's goal is a learner >= 200x faster than the expert.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench_acc import judge, learner_run, row, run_line
from benchmarks.common import (
    layers_label,
    learner_layers,
    load_note,
    matmul_gflops,
    write_section,
)
from cegil_gym.deploy import ExportedPolicy
from cegil_gym.problems import Problem, make_problem
from cegil_gym.quadrotor.peers import quadrotor_peer
from cegil_gym.rollout import Policy, RolloutOptions, rollout
from trainers.certificate import HELD_OUT_SEED, uniform_starts
from trainers.config import flat_settings
from trainers.policies import judging_form, load_policy

PROBLEM_ID = "QuadRotor-v0"
EXPERT = "NMPC (the expert)"
PEER = "ARCH-COMP sigmoid network (3 x 64)"
LEARNER = "CEGIL learner (ours)"
CHUNK = 10_000
"""Starts a network's closed loops are simulated at a time: a trace is 501 x 12 floats, so
10,000 of them (and the vector env's substates) take ~1 GB, 100,000 would take ~10 GB."""
SPEED_GOAL = 200.0
"""The issue's goal for the learner's step at batch 1: this many times faster than the
expert's warm solve."""


class TimedPolicy:
    """``policy`` with the wall time of each warm ``predict`` call kept in ``warm``: every
    call but an episode's first, which for the expert is a cold solve.

    :param policy: the policy timed.
    """

    def __init__(self, policy: Policy):
        self.policy = policy
        self.warm: list[float] = []

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """``policy.predict``, timed."""
        start = time.perf_counter()
        out = self.policy.predict(observation, state, episode_start, deterministic)
        elapsed = time.perf_counter() - start
        if episode_start is None or not np.all(episode_start):
            self.warm.append(elapsed)
        return out


def warm_steps(policy: Policy, problem: Problem, starts: np.ndarray) -> np.ndarray:
    """The wall times (s) of ``policy``'s warm steps at batch 1 in its closed loops from
    ``starts``, one episode at a time in this process, as a controller on board runs."""
    timed = TimedPolicy(policy)
    rollout(timed, problem, starts, RolloutOptions(batched=False, catch=problem.expert_failures))
    return np.array(timed.warm)


def speed_table(steps: dict[str, tuple[str, np.ndarray]]) -> tuple[str, float]:
    """Per controller: its form, median us per warm step and the expert's median over its.

    :param steps: controller -> (its deployed form, its warm steps' wall times), the expert's
        first.
    :return: the table and the expert's median over the learner's.
    """
    expert = float(np.median(steps[EXPERT][1]))
    lines = [
        "| controller | deployed form | warm steps timed | us per step (median) | expert / this |",
        "|---|---|---:|---:|---:|",
    ]
    for name, (form, times) in steps.items():
        median = float(np.median(times))
        lines.append(
            f"| {name} | {form} | {len(times):,} | {1e6 * median:,.1f} | {expert / median:,.0f}x |"
        )
    return "\n".join(lines), expert / float(np.median(steps[LEARNER][1]))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cegil-run", type=Path, help="a QuadRotor run to judge (default: train)")
    parser.add_argument("--samples", type=int, default=100_000, help="held-out starts, N")
    parser.add_argument(
        "--expert-samples", type=int, default=1000, help="the first M of them the NMPC runs from"
    )
    parser.add_argument("--quick", action="store_true", help="a tiny run, no BENCHMARKS.md")
    args = parser.parse_args(argv)
    # The quick mode's chunks are smaller than its starts, so that it runs the chunked path.
    samples, expert_samples, chunk, loops = (
        (64, 8, 32, 2) if args.quick else (args.samples, args.expert_samples, CHUNK, 5)
    )
    if not 1 <= expert_samples <= samples:
        parser.error(f"--expert-samples must be in [1, {samples}], got {expert_samples}")
    load_before = os.getloadavg()[0]
    with contextlib.ExitStack() as stack:
        run_dir, code, wall = learner_run(PROBLEM_ID, args.cegil_run, args.quick, stack)
        report = json.loads((run_dir / "report.json").read_text())
        learner = judging_form(load_policy(run_dir / "policy.pt"))
    problem = make_problem(PROBLEM_ID)
    expert, peer = problem.make_expert(), quadrotor_peer()
    starts = uniform_starts(problem.x0, samples, np.random.default_rng(HELD_OUT_SEED))
    started = time.perf_counter()
    results = {EXPERT: judge(expert, problem, starts[:expert_samples], True)}
    expert_wall = time.perf_counter() - started
    for name, policy in ((PEER, peer), (LEARNER, learner)):
        results[name] = judge(policy, problem, starts, False, mined=expert_samples, chunk=chunk)
    expert_front = results[EXPERT]["front"]
    lines = [
        f"{samples:,} held-out uniform starts of X0 (seed {HELD_OUT_SEED}); the NMPC on the "
        f"first {expert_samples:,} ({expert_wall:.0f} s wall on 2 worker processes), every "
        f"sigma against its front from those {expert_samples:,}:",
        "",
        "| controller | violations | min rho | median rho | sigma | terminated episodes |",
        "|---|---:|---:|---:|---:|---:|",
        *(row(name, result, expert_front, terminated=True) for name, result in results.items()),
    ]
    failures = results[EXPERT]["failures"]
    if failures:
        lines.append(f"\nThe NMPC failed on {failures} of the starts (traces cut short).")
    layers = layers_label(learner_layers(flat_settings(report["config"])))
    onnx = "ONNX Runtime float32, 1 thread"
    timing = starts[:loops]
    steps = {
        EXPERT: ("IPOPT warm solve (QuadRotorMPC's defaults)", warm_steps(expert, problem, timing)),
        PEER: (
            f"3 x 64 sigmoid, {onnx}",
            warm_steps(
                ExportedPolicy.from_onnx(peer.network_form().to_onnx(), PEER), problem, timing
            ),
        ),
        LEARNER: (f"{layers}, {onnx} (`judging_form`)", warm_steps(learner, problem, timing)),
    }
    table, ratio = speed_table(steps)
    verdict = "met" if ratio >= SPEED_GOAL else "not met"
    speed = (
        f"**Speed at batch 1**: warm steps of {loops} closed loops from the first starts, in "
        f"this process; the host multiplied float32 matrices at {matmul_gflops():.0f} GFLOP/s "
        f"just after. The learner's step is {ratio:,.0f}x faster than the expert's: the "
        f"issue's goal (>= {SPEED_GOAL:.0f}x) is {verdict}.\n\n{table}"
    )
    body = "\n\n".join([run_line(run_dir, report, code, wall), "\n".join(lines), speed])
    print(body)
    if not args.quick:
        write_section(
            "Quadrotor",
            "ARCH-COMP AINNCS QUAD (`QuadRotor-v0`), Phi_QUAD(tau, s) = G[tau, 5](|x3 - 1| <= "
            "s) at p_bar = (5, 0.06). A violation: rho < 0 or NaN (an episode that left the "
            "state box, judged on its trace padded with NaN); min and median rho are those of "
            "the traces with a number. sigma: vol False of the controller's Pareto front over "
            "vol False of the NMPC's, both from the NMPC's starts (1: the expert's; larger: "
            "worse). The NMPC runs on fewer starts: its closed loops cost ~0.2 s each. The "
            "learner runs as the trainers judge it (`judging_form`: ONNX Runtime float32), the "
            "published network as published (float64, `quadrotor_peer()`). "
            f"{load_note(load_before)}.\n\n{body}",
            "python -m benchmarks.bench_quadrotor"
            + ("" if args.cegil_run is None else f" --cegil-run {args.cegil_run}")
            + ("" if args.samples == 100_000 else f" --samples {args.samples}")
            + ("" if args.expert_samples == 1000 else f" --expert-samples {args.expert_samples}"),
        )


if __name__ == "__main__":
    main()
