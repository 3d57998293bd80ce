"""How the trainer's work shares a host: each job alone and beside one busy process, same run.

Run: ``python -m benchmarks.bench_contention [--run DIR] [--repeats N] [--quick]``; writes the
"Sharing the host" section of BENCHMARKS.md (not with ``--quick``). Two jobs, each run as a
user runs it (a subprocess, defaults otherwise):

- the 100,000-start validation of a finished run's final network, ``python -m
  trainers.evaluate RUN --seed 20261215 --samples 100000`` (``--run``: the default main job's
  seed-0 run; else one is trained here first), on its worker processes and, for reference,
  in its own process with ``--n-jobs 1`` (evaluate's path until 514d02a, OpenBLAS's threads
  on every core);
- a first iteration, ``python -m trainers.cegil_dagger --k-max 1 --certificate 0 --seed 0``
  (the epsilon-net's expert traces and the first fit).

Each alone, then beside one process that spins on a core (``python -c "while True: pass"``),
alternately, ``--repeats`` times; the table gives median walls and the ratio. Two cores
shared by the job's two workers and the spinner would cost a fair 1.5x; the goals are
<= 1.6x for the validation and <= 2x for the first iteration.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from benchmarks.common import QUICK_TRAINER_FLAGS, load_note, run_trainer, write_section
from trainers.environment import usable_cores

GOALS = {"validation": 1.6, "first iteration": 2.0}
"""The largest wall ratio, beside one busy process to alone, that each job may take."""
VERDICTS = {0, 1, 3, 4}
"""Exit codes of a job that ran to its end: evaluate's clean (0) or violated (1), the
trainer's statuses (trainers.cegil_dagger.EXIT_CODES)."""
FRESH_SEED = 20261215
"""The validation's starts: not the run's certificate's (12345)."""


def timed(command: Sequence[str], busy: bool) -> float:
    """Wall time (s) of ``command`` run to its end, beside a spinning process if ``busy``.

    :raises RuntimeError: it crashed (an exit code other than the verdicts' 0, 1, 3, 4).
    """
    spinner = (
        subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
    )  # fmt: skip
    try:
        started = time.perf_counter()
        code = subprocess.run(command, stdout=subprocess.DEVNULL).returncode
        wall = time.perf_counter() - started
    finally:
        if spinner is not None:
            spinner.kill()
            spinner.wait()
    if code not in VERDICTS:
        raise RuntimeError(f"{' '.join(command)} ended with exit code {code}")
    return wall


def alone_and_busy(command: Sequence[str], repeats: int) -> tuple[float, float]:
    """Median walls of ``command`` alone and beside a busy process, alternating the two."""
    walls: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(repeats):
        for busy in (False, True):
            walls[busy].append(timed(command, busy))
    return float(np.median(walls[False])), float(np.median(walls[True]))


def row(job: str, command: Sequence[str], alone: float, busy: float) -> str:
    """A job's line; a job without a goal is a reference (the path the default replaced)."""
    ratio = busy / alone
    goal = GOALS.get(job)
    verdict = "-" if goal is None else f"<= {goal}x: {'met' if ratio <= goal else 'missed'}"
    shown = " ".join(command).replace(sys.executable, "python")
    return f"| {job} | `{shown}` | {alone:.1f} | {busy:.1f} | {ratio:.2f}x | {verdict} |"


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--run", type=Path, help="a finished default run (default: train one)")
    parser.add_argument("--repeats", type=int, default=3, help="alone/busy pairs per job")
    parser.add_argument("--quick", action="store_true", help="tiny jobs, no BENCHMARKS.md")
    args = parser.parse_args(argv)
    load_before = os.getloadavg()[0]
    quick = list(QUICK_TRAINER_FLAGS) if args.quick else []
    repeats = 1 if args.quick else args.repeats
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = args.run or run_trainer([*quick, "--seed", "0"], Path(tmp) / "runs")[0]
        samples = "256" if args.quick else "100000"
        validation = [sys.executable, "-m", "trainers.evaluate", str(run_dir),
                      "--seed", str(FRESH_SEED), "--samples", samples]  # fmt: skip
        jobs = {
            "validation": validation,
            "validation in one process (before 514d02a)": [*validation, "--n-jobs", "1"],
            "first iteration": [sys.executable, "-m", "trainers.cegil_dagger", *quick,
                                "--k-max", "1", "--certificate", "0", "--seed", "0",
                                "--no-progress", "--output-dir", str(Path(tmp) / "first")],
        }  # fmt: skip
        lines = [
            "| job | command | alone, s | beside one busy process, s | ratio | goal |",
            "|---|---|---:|---:|---:|---|",
        ]
        for job, command in jobs.items():
            alone, busy = alone_and_busy(command, repeats)
            lines.append(row(job, command, alone, busy))
    body = (
        f"Median of {repeats} alternating pairs, {usable_cores()} usable cores; the busy "
        "process spins on one core for the whole of each job's busy run. "
        f"Run: `{run_dir.name}`. {load_note(load_before)}.\n\n" + "\n".join(lines)
    )
    print(body)
    if not args.quick:
        command = "python -m benchmarks.bench_contention" + (
            f" --run {args.run}" if args.run else ""
        )
        write_section("Sharing the host", body, command)


if __name__ == "__main__":
    main()
