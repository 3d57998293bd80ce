"""The adaptive cruise control: ARCH-COMP's published networks vs the NMPC vs our CEGIL learner.

Run: ``python -m benchmarks.bench_acc [--cegil-run DIR] [--samples N] [--quick]``; writes the
"Adaptive cruise control" section of BENCHMARKS.md. Without ``--cegil-run`` it first trains
the learner as a user would, ``python -m trainers.cegil_dagger --problem AdaptiveCruise-v0``
on its defaults, and reports that run's status, iterations and wall time.

Every controller is judged on the same held-out starts (``samples`` i.i.d. uniform starts of
each initial set, seed ``trainers.certificate.HELD_OUT_SEED``): the published X0 of the
benchmark and the wider training X0. Per controller and set: violations of Phi(p_bar), the
minimum and median robustness, and sigma, the ratio of the volume of the False domain of its
Pareto front to the expert's, both mined from the traces of those starts (1: as good as the
NMPC; larger: worse).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.common import QUICK_TRAINER_FLAGS, load_note, run_trainer, write_section
from cegil_gym.adaptive_cruise.env import PUBLISHED_X0_HIGH, PUBLISHED_X0_LOW
from cegil_gym.adaptive_cruise.peers import acc_peer
from cegil_gym.executors import IN_PROCESS, JoblibExecutor
from cegil_gym.problems import Box, Problem, make_problem
from cegil_gym.rollout import Policy, RolloutOptions, judged_states, rollout
from cegil_gym.stl import violated
from cegil_gym.stl.mining import ParetoFront, mine_front, similarity_from_fronts
from trainers.certificate import HELD_OUT_SEED, uniform_starts
from trainers.config import flat_settings
from trainers.policies import load_policy

PROBLEM_ID = "AdaptiveCruise-v0"


def judge(
    policy: Policy,
    problem: Problem,
    starts: np.ndarray,
    expert: bool,
    mined: int | None = None,
    chunk: int | None = None,
) -> dict[str, Any]:
    """rho of each closed loop and the Pareto front of the traces (the expert one at a time),
    an episode that left the state box judged on its NaN-padded trace (``judged_states``).

    :param mined: mine the front from the traces of the first ``mined`` starts only (None:
        all), the starts the expert ran from where it runs on fewer.
    :param chunk: simulate at most this many starts at a time (None: all at once), so that
        memory holds one chunk's traces and the mined ones, not every trace.
    :return: ``rho`` (N,), ``front``, ``failures`` (traces the expert cut short) and
        ``terminated`` (episodes that left the state box).
    """
    options = RolloutOptions(batched=not expert, robustness=True, catch=problem.expert_failures)
    executor = JoblibExecutor(2) if expert else IN_PROCESS
    mined = len(starts) if mined is None else mined
    size = max(1, len(starts) if chunk is None else chunk)
    rho: list[float] = []
    kept: list[np.ndarray] = []
    failures = terminated = 0
    for begin in range(0, len(starts), size):
        traces = rollout(policy, problem, starts[begin : begin + size], options, executor=executor)
        rho.extend(t.robustness for t in traces)
        kept.extend(judged_states(t, problem) for t in traces[: max(0, mined - begin)])
        failures += sum(t.failure is not None for t in traces)
        terminated += sum(t.terminated for t in traces)
    front = mine_front(problem.spec, kept, problem.dt)
    return {"rho": np.array(rho), "front": front, "failures": failures, "terminated": terminated}


def row(
    name: str, result: dict[str, Any], expert_front: ParetoFront, terminated: bool = False
) -> str:
    """One controller's table row: violations (rho < 0 or NaN), min and median rho, sigma,
    and with ``terminated`` the episodes that left the state box.

    A NaN rho (an episode that left the state box, judged past its exit) counts as a
    violation and is left out of the min and median, which it has no place in.
    """
    rho = result["rho"]
    sigma = similarity_from_fronts(expert_front, result["front"])
    return (
        f"| {name} | {int(violated(rho).sum())} of {len(rho):,} | {np.nanmin(rho):+.2f} | "
        f"{np.nanmedian(rho):+.2f} | {sigma:.3f} |"
        + (f" {result['terminated']:,} |" if terminated else "")
    )


def learner_run(
    problem_id: str, given: Path | None, quick: bool, stack: contextlib.ExitStack
) -> tuple[Path, int | None, float | None]:
    """The learner's run: ``given``, else one trained here as a user would (the trainer's
    defaults, or the quick modes' tiny run), in a temporary directory that ``stack`` removes.

    :return: the run directory, the trainer's exit code and its wall time (s), both None for
        a given run.
    """
    if given is not None:
        return given, None, None
    output = Path(stack.enter_context(tempfile.TemporaryDirectory()))
    return run_trainer(["--problem", problem_id, *(QUICK_TRAINER_FLAGS if quick else [])], output)


def run_line(run_dir: Path, report: dict[str, Any], code: int | None, wall: float | None) -> str:
    """The learner's run in one sentence: its status, iterations, expert solves, wall time
    (if trained here) and certificate."""
    last = report["iterations"][-1]
    cert = report.get("certificate")
    return (
        f'The learner: `{run_dir.name}`, "{last["status"]}" after {last["iteration"]} '
        f"iterations, {sum(r['expert_solves'] for r in report['iterations']):,} expert solves"
        + ("" if wall is None else f", {wall / 60:.1f} min wall (exit {code})")
        + (
            ""
            if cert is None
            else f"; its certificate: {cert['violations']} of {cert['samples']:,} "
            f"held-out starts violate, P(violation) <= {cert['upper_bound']:.1e} at 95%"
        )
        + "."
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cegil-run", type=Path, help="an ACC run to judge (default: train one)")
    parser.add_argument("--samples", type=int, default=1000, help="held-out starts per set")
    parser.add_argument("--quick", action="store_true", help="a tiny run, no BENCHMARKS.md")
    args = parser.parse_args(argv)
    samples = 16 if args.quick else args.samples
    load_before = os.getloadavg()[0]
    with contextlib.ExitStack() as stack:
        run_dir, code, wall = learner_run(PROBLEM_ID, args.cegil_run, args.quick, stack)
        report = json.loads((run_dir / "report.json").read_text())
        torch.set_num_threads(flat_settings(report["config"])["torch_threads"])
        learner = load_policy(run_dir / "policy.pt")
        training = make_problem(PROBLEM_ID)
        sets = {
            "published X0": dataclasses.replace(
                training, x0=Box(PUBLISHED_X0_LOW, PUBLISHED_X0_HIGH)
            ),
            "training X0": training,
        }
        controllers: dict[str, tuple[Policy, bool]] = {
            "NMPC (the expert)": (training.make_expert(), True),
            "ARCH-COMP ReLU network (5 x 20)": (acc_peer("relu"), False),
            "ARCH-COMP tanh network (3 x 20)": (acc_peer("tanh"), False),
            "CEGIL learner (ours)": (learner, False),
        }
        tables = []
        for set_name, problem in sets.items():
            starts = uniform_starts(problem.x0, samples, np.random.default_rng(HELD_OUT_SEED))
            results = {
                name: judge(policy, problem, starts, expert)
                for name, (policy, expert) in controllers.items()
            }
            expert_front = results["NMPC (the expert)"]["front"]
            lines = [
                f"**{set_name}** ({samples:,} held-out uniform starts, seed {HELD_OUT_SEED}):",
                "",
                "| controller | violations | min rho | median rho | sigma |",
                "|---|---:|---:|---:|---:|",
                *(row(name, result, expert_front) for name, result in results.items()),
            ]
            failures = results["NMPC (the expert)"]["failures"]
            if failures:
                lines.append(f"\nThe NMPC failed on {failures} of the starts (traces cut short).")
            tables.append("\n".join(lines))
    body = "\n\n".join([run_line(run_dir, report, code, wall), *tables])
    print(body)
    if not args.quick:
        write_section(
            "Adaptive cruise control",
            "ARCH-COMP AINNCS ACC (`AdaptiveCruise-v0`), Phi(d_default, t_gap) = G[0,5](d_rel - "
            "t_gap v_ego >= d_default) at p_bar = (10, 1.4). sigma: vol False of the "
            "controller's Pareto front over vol False of the NMPC's, both from the same starts "
            f"(1: the expert's; larger: worse). {load_note(load_before)}.\n\n{body}",
            "python -m benchmarks.bench_acc"
            + ("" if args.cegil_run is None else f" --cegil-run {args.cegil_run}")
            + ("" if args.samples == 1000 else f" --samples {args.samples}"),
        )


if __name__ == "__main__":
    main()
