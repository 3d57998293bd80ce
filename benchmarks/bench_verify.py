"""Verification: ``python -m trainers.verify`` on the ACC, our learners beside ARCH-COMP's.

Run: ``python -m benchmarks.bench_verify [--cegil-run DIR] [--small-run DIR] [--robot-run DIR]
[--time-limit S] [--quick]``; writes the "Verification" section of BENCHMARKS.md (the
``[verify]`` extra). ``--robot-run DIR`` adds the proven share of a flying robot run (none is
trained here). Without ``--cegil-run`` / ``--small-run`` it first trains the ACC learners as
a user would, with seeded trainer commands: ``python -m trainers.cegil_dagger --problem
AdaptiveCruise-v0 --seed 0`` (the paper's 6 x 256 network) and the same with ``--hidden
32,32``.

Every controller goes through the same command as a user runs it, one subprocess each (its
own JAX compilation, timed): the two ARCH-COMP networks as ``.npz`` files
(:meth:`cegil_gym.peers.AdaptiveCruisePeer.network_form`), the learners' ``policy.pt``. On
the published X0 (ARCH-COMP's) the adaptive refinement runs until all is proven or the time
limit; on the training X0 every controller gets the same time limit. ``wall`` is the
command's own (from the start of the analysis, JAX's compilation included); ``process`` adds
Python's start and the imports.
"""

from __future__ import annotations

import argparse
import contextlib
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

from benchmarks.common import QUICK_TRAINER_FLAGS, load_note, run_trainer, write_section
from cegil_gym.peers import acc_peer

PROBLEM_ID = "AdaptiveCruise-v0"
SMALL = "32,32"
"""The small learner's hidden layers (``--hidden``)."""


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
    hidden = report["config"].get("hidden") or "the paper's 6 x 256"
    return (
        f'{name}: `{run_dir.name}` (hidden {hidden}), "{last["status"]}" after '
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


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cegil-run", type=Path, help="an ACC run of the default size")
    parser.add_argument("--small-run", type=Path, help=f"an ACC run with --hidden {SMALL}")
    parser.add_argument(
        "--robot-run", type=Path, help="a FlyingRobot-v0 run: its X0's proven share too"
    )
    parser.add_argument(
        "--time-limit", type=float, default=60.0, help="seconds per controller and X0"
    )
    parser.add_argument("--quick", action="store_true", help="a tiny run, no BENCHMARKS.md")
    args = parser.parse_args(argv)
    time_limit = 5.0 if args.quick else args.time_limit
    load_before = os.getloadavg()[0]
    with contextlib.ExitStack() as stack:
        work = Path(stack.enter_context(tempfile.TemporaryDirectory()))
        runs: dict[str, tuple[Path, tuple[int, float] | None]] = {}
        quick = list(QUICK_TRAINER_FLAGS) if args.quick else []
        for name, given, extra in [
            ("CEGIL learner (6 x 256, the default)", args.cegil_run, []),
            (f"CEGIL learner ({SMALL.replace(',', ' x ')})", args.small_run, ["--hidden", SMALL]),
        ]:
            if given is not None:
                runs[name] = (given, None)
                continue
            flags = ["--problem", PROBLEM_ID, "--seed", "0", *extra, *quick]
            run_dir, code, wall = run_trainer(flags, work / f"run_{extra_tag(extra)}")
            runs[name] = (run_dir, (code, wall))
        targets: dict[str, Path] = {}
        for short, label in [("relu", "ReLU 5 x 20"), ("tanh", "tanh 3 x 20")]:
            path = work / f"arch_{short}.npz"
            path.write_bytes(acc_peer(short).network_form().to_npz())
            targets[f"ARCH-COMP {label}"] = path
        for name, (run_dir, _) in runs.items():
            path = work / f"{len(targets)}_policy.pt"
            shutil.copy(run_dir / "policy.pt", path)  # the run's report.json stays as it was
            targets[name] = path
        tables = []
        for x0, title in [("published", "published X0"), ("training", "training X0")]:
            results = {name: verify(path, x0, time_limit) for name, path in targets.items()}
            tables.append(
                "\n".join(
                    [
                        f"**{title}** (time limit {time_limit:g} s each):",
                        "",
                        "| controller | proven share | falsified share | boxes proven / "
                        "falsified / unknown | smallest margin | wall | process |",
                        "|---|---:|---:|---:|---:|---:|---:|",
                        *(row(name, r) for name, r in results.items()),
                    ]
                )
            )
        if args.robot_run is not None:
            path = work / "robot_policy.pt"
            shutil.copy(args.robot_run / "policy.pt", path)
            result = verify(path, "training", time_limit, "FlyingRobot-v0")
            tables.append(
                "\n".join(
                    [
                        f"**FlyingRobot-v0, its X0** (15.2 s horizon, time limit {time_limit:g} "
                        f"s; {learner_line('the learner', args.robot_run, None)}):",
                        "",
                        "| controller | proven share | falsified share | boxes proven / "
                        "falsified / unknown | smallest margin | wall | process |",
                        "|---|---:|---:|---:|---:|---:|---:|",
                        row("CEGIL learner (6 x 256)", result),
                    ]
                )
            )
        lines = [learner_line(name, run_dir, trained) for name, (run_dir, trained) in runs.items()]
    body = "\n\n".join([" ".join(lines), *tables])
    print(body)
    if not args.quick:
        write_section(
            "Verification",
            "Sound reach tubes of the closed loop over the 5 s horizon (`python -m "
            'trainers.verify`, docs/design.md "Verification"): a box is proven when a lower '
            "bound of rho(Phi(p_bar)) over its tubes is > 0, falsified when a simulated "
            "trace from it violates. Shares are of X0's volume; margins in m. "
            f"{load_note(load_before)}.\n\n{body}",
            "python -m benchmarks.bench_verify"
            + ("" if args.cegil_run is None else f" --cegil-run {args.cegil_run}")
            + ("" if args.small_run is None else f" --small-run {args.small_run}")
            + ("" if args.robot_run is None else f" --robot-run {args.robot_run}")
            + ("" if args.time_limit == 60.0 else f" --time-limit {args.time_limit:g}"),
        )


def extra_tag(extra: Sequence[str]) -> str:
    """A directory name for a trainer's extra flags."""
    return "-".join(e.strip("-").replace(",", "x") for e in extra) or "default"


if __name__ == "__main__":
    main()
