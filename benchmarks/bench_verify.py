"""Verification: ``python -m trainers.verify`` on the ACC, our learners beside ARCH-COMP's.

Run: ``python -m benchmarks.bench_verify [--cegil-run DIR] [--paper-run DIR] [--robot-run DIR]
[--time-limit S] [--quick]``; writes the "Verification" section of BENCHMARKS.md (the
``[verify]`` extra). The learners are the runs given, or else trained first as a user
would, with seeded trainer commands: ``python -m trainers.cegil_dagger --problem
AdaptiveCruise-v0 --seed 0`` (the ACC's default learner, 2 x 32), the same with ``--hidden
paper`` (the paper's 6 x 256), and ``--problem FlyingRobot-v0 --seed 0`` (the robot's).

Every controller goes through the same command as a user runs it, one subprocess each (its
own JAX compilation, timed): the two ARCH-COMP networks as ``.npz`` files
(:meth:`cegil_gym.adaptive_cruise.peers.AdaptiveCruisePeer.network_form`), the learners'
``policy.pt``. On the published X0 (ARCH-COMP's) the adaptive refinement runs until all is
proven or the time limit; on the training X0 every controller gets the same time limit.
``wall`` is the command's own (from the start of the analysis, JAX's compilation included);
``process`` adds Python's start and the imports.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks.common import (
    QUICK_TRAINER_FLAGS,
    layers_label,
    learner_layers,
    load_note,
    run_trainer,
    write_section,
)
from cegil_gym.adaptive_cruise.peers import acc_peer

PROBLEM_ID = "AdaptiveCruise-v0"


def verify(target: Path, x0: str, time_limit: float, problem: str = PROBLEM_ID) -> dict[str, Any]:
    """``python -m trainers.verify TARGET --json`` in a subprocess: its JSON, exit code and
    the process's wall time."""
    command = [sys.executable, "-m", "trainers.verify", str(target), "--problem", problem,
               "--x0", x0, "--time-limit", str(time_limit), "--json"]  # fmt: skip
    started = time.perf_counter()
    done = subprocess.run(command, check=False, capture_output=True, text=True)
    process = time.perf_counter() - started
    if done.returncode not in (0, 1):
        raise RuntimeError(f"{' '.join(command)} exited {done.returncode}: {done.stderr}")
    return {**json.loads(done.stdout), "exit": done.returncode, "process": process}


def row(name: str, result: dict[str, Any]) -> str:
    counts = result["counts"]
    margin = result["min_proven_margin"]
    return (
        f"| {name} | {result['proven_share']:.4f} | {result['falsified_share']:.4f} | "
        f"{counts['proven']:,} / {counts['falsified']:,} / {counts['unknown']:,} | "
        f"{'-' if margin is None else f'{margin:+.2f}'} | {result['wall_time']:.1f} s "
        f"({result['first_call']:.1f} s first call) | {result['process']:.1f} s |"
    )


def learner_line(name: str, run_dir: Path, trained: tuple[int, float] | None) -> str:
    """The run's status, size and certificate, from its report.json."""
    report = json.loads((run_dir / "report.json").read_text())
    last = report["iterations"][-1]
    cert = report.get("certificate")
    return (
        f'{name}: `{run_dir.name}` ({size_of(run_dir)}), "{last["status"]}" after '
        f"{last['iteration']} iterations"
        + ("" if trained is None else f", {trained[1] / 60:.1f} min wall (exit {trained[0]})")
        + (
            ""
            if cert is None
            else f"; certificate {cert['violations']} of {cert['samples']:,} held-out starts "
            f"violate, P(violation) <= {cert['upper_bound']:.1e} at 95%"
        )
        + "."
    )


def trained_run(
    given: Path | None, flags: Sequence[str], work: Path
) -> tuple[Path, tuple[int, float] | None]:
    """``given``, or a run of the trainer with ``flags`` (seed 0) into ``work``: the run's
    directory, and the exit code and wall time of the training it took (None: given)."""
    if given is not None:
        return given, None
    run_dir, code, wall = run_trainer([*flags, "--seed", "0"], work / "runs")
    return run_dir, (code, wall)


def table(title: str, results: dict[str, dict[str, Any]]) -> str:
    """One X0's table: a line per controller."""
    return "\n".join(
        [
            f"{title}:",
            "",
            "| controller | proven share | falsified share | boxes proven / falsified / unknown "
            "| smallest margin | wall | process |",
            "|---|---:|---:|---:|---:|---:|---:|",
            *(row(name, r) for name, r in results.items()),
        ]
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cegil-run", type=Path, help="an ACC run of the default size")
    parser.add_argument("--paper-run", type=Path, help="an ACC run with --hidden paper")
    parser.add_argument("--robot-run", type=Path, help="a FlyingRobot-v0 run of the default")
    parser.add_argument(
        "--time-limit", type=float, default=60.0, help="seconds per controller and X0"
    )
    parser.add_argument("--quick", action="store_true", help="tiny runs, no BENCHMARKS.md")
    args = parser.parse_args(argv)
    time_limit = 5.0 if args.quick else args.time_limit
    load_before = os.getloadavg()[0]
    quick = list(QUICK_TRAINER_FLAGS) if args.quick else []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        runs: dict[str, tuple[Path, tuple[int, float] | None]] = {}
        for kind, given, extra in [
            ("the default", args.cegil_run, []),
            ("the paper's", args.paper_run, ["--hidden", "paper"]),
        ]:
            run_dir, trained = trained_run(given, [*quick, "--problem", PROBLEM_ID, *extra], work)
            runs[f"CEGIL learner ({size_of(run_dir)}, {kind})"] = (run_dir, trained)
        robot_dir, robot_trained = trained_run(
            args.robot_run, [*quick, "--problem", "FlyingRobot-v0"], work
        )
        targets: dict[str, Path] = {}
        for short, label in [("relu", "ReLU 5 x 20"), ("tanh", "tanh 3 x 20")]:
            path = work / f"arch_{short}.npz"
            path.write_bytes(acc_peer(short).network_form().to_npz())
            targets[f"ARCH-COMP {label}"] = path
        for name, (run_dir, _) in runs.items():
            path = work / f"{len(targets)}_policy.pt"
            shutil.copy(run_dir / "policy.pt", path)  # the run's report.json stays as it was
            targets[name] = path
        tables = [
            table(
                f"**{title}** (time limit {time_limit:g} s each)",
                {name: verify(path, x0, time_limit) for name, path in targets.items()},
            )
            for x0, title in [("published", "published X0"), ("training", "training X0")]
        ]
        robot_policy = work / "robot_policy.pt"
        shutil.copy(robot_dir / "policy.pt", robot_policy)
        tables.append(
            table(
                f"**FlyingRobot-v0, its X0** (15.2 s horizon, time limit {time_limit:g} s; "
                f"{learner_line('the learner', robot_dir, robot_trained)})",
                {
                    f"CEGIL learner ({size_of(robot_dir)})": verify(
                        robot_policy, "training", time_limit, "FlyingRobot-v0"
                    )
                },
            )
        )
        lines = [learner_line(name, run_dir, trained) for name, (run_dir, trained) in runs.items()]
    body = "\n\n".join([" ".join(lines), *tables])
    print(body)
    if not args.quick:
        write_section(
            "Verification",
            "Sound reach tubes of the closed loop over the requirement's horizon (`python -m "
            'trainers.verify`, docs/design.md "Verification"): a box is proven when a lower '
            "bound of rho(Phi(p_bar)) over its tubes is > 0, falsified when a simulated "
            "trace from it violates. Shares are of X0's volume; margins in the requirement's "
            f"units (the ACC's: m). {load_note(load_before)}.\n\n{body}",
            "python -m benchmarks.bench_verify"
            + ("" if args.cegil_run is None else f" --cegil-run {args.cegil_run}")
            + ("" if args.paper_run is None else f" --paper-run {args.paper_run}")
            + ("" if args.robot_run is None else f" --robot-run {args.robot_run}")
            + ("" if args.time_limit == 60.0 else f" --time-limit {args.time_limit:g}"),
        )


def size_of(run_dir: Path) -> str:
    """The run's learner size, ``2 x 32``, from its report.json."""
    return layers_label(learner_layers(json.loads((run_dir / "report.json").read_text())["config"]))


if __name__ == "__main__":
    main()
