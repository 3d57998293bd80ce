"""Wall time of the main job, ``python -m trainers.cegil_dagger`` on its defaults.

Run: ``python -m benchmarks.bench_main_job [--quick]``; writes the "Main job" section of
BENCHMARKS.md, beside the paper's figure (about 120 minutes for 6 iterations on an 8-core
Intel i7-10700). The job runs as a user runs it, in a subprocess, into ``--output-dir`` (a
temporary folder by default; keep it to pass to ``bench_learning --cegil-run``), its stdout
and stderr redirected to a file, as a batch job's are. The section gives the wall time split
into the trainer's phases, the log's size and its warnings; the final policy is then checked by
``python -m trainers.evaluate`` on 10,000 fresh uniform starts of X0 (plus its corners).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from benchmarks.bench_seeds import FRESH_SEED
from benchmarks.common import QUICK_TRAINER_FLAGS, load_note, run_trainer, write_section

PAPER_MINUTES = 120.0


GOAL_MINUTES = 5.0
"""Issue 13's goal for the default run on a 2-core machine."""
FRESH_STARTS = 10_000
"""Uniform starts of X0 that judge the final policy, from ``bench_seeds.FRESH_SEED``: a set that
neither the run's falsifier, its validation nor its certificate draws."""


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a tiny run, no BENCHMARKS.md")
    parser.add_argument("--output-dir", type=Path, help="keep the run here (default: discard)")
    args = parser.parse_args(argv)
    with contextlib.ExitStack() as stack:
        output = args.output_dir or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        output.mkdir(parents=True, exist_ok=True)
        log = Path(stack.enter_context(tempfile.TemporaryDirectory())) / "trainer.log"
        load_before = os.getloadavg()[0]
        run_dir, code, wall = run_trainer(QUICK_TRAINER_FLAGS if args.quick else [], output, log)
        report = json.loads((run_dir / "report.json").read_text())
        check = subprocess.run(
            [sys.executable, "-m", "trainers.evaluate", str(run_dir), "--seed", str(FRESH_SEED),
             "--samples", str(64 if args.quick else FRESH_STARTS)],
            check=False, capture_output=True, text=True,
        )  # fmt: skip
        if check.returncode not in (0, 1):  # 1: violations found, a result to report
            raise RuntimeError(f"trainers.evaluate failed on {run_dir}:\n{check.stderr}")
        log_kb = log.stat().st_size / 1e3
        warnings = warning_lines(log.read_text())
    rows = report["iterations"]
    last = rows[-1]
    settings = "quick flags" if args.quick else "defaults"
    solves = sum(r["expert_solves"] for r in rows)
    table = "\n".join([
        "| run | iterations | final status | exit code | expert solves | wall | log | "
        "warnings |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
        f"| this machine, {settings} | {last['iteration']} | {last['status']} | {code} | "
        f"{solves:,} | {wall / 60:.1f} min | {log_kb:.1f} kB | {warnings} |",
        f"| paper (8-core i7-10700) | 6 | - | - | - | ~{PAPER_MINUTES:.0f} min | - | - |",
    ])  # fmt: skip
    phases = phase_table(rows, wall)
    print(table + "\n\n" + phases)
    print(f"trainers.evaluate: {check.stdout.strip()}")
    if args.quick:  # a tiny run's wall time says nothing beside the paper's full one
        return
    met = "met" if wall <= 60 * GOAL_MINUTES else "missed"
    certificate = report.get("certificate") or {}
    per_iteration = ", ".join(f"{r['wall_time']:.0f}" for r in rows)
    write_section(
        "Main job",
        f"The default run as a user starts it, stdout and stderr redirected to a file (`log`: "
        f"its size; `warnings`: its lines that hold a Python or Gymnasium warning). "
        f"Goal: <= {GOAL_MINUTES:g} min on this machine, {met}. Paper / ours: "
        f"{PAPER_MINUTES * 60 / wall:.1f}x less wall time, on {os.cpu_count()} cores instead of "
        f"8.\n\n{table}\n\nWhere the time goes, summed over the iterations (seconds per "
        f"iteration: {per_iteration}); start-up and the end are the wall time outside them "
        f"(building the expert, the certificate, report.md and its pictures):\n\n{phases}\n\n"
        f"The final policy on {FRESH_STARTS:,} fresh uniform starts of X0 (seed {FRESH_SEED}), "
        f"by `python -m trainers.evaluate RUN_DIR --seed {FRESH_SEED} --samples "
        f"{FRESH_STARTS}`: {check.stdout.strip()}. The run's own certificate (held-out seed "
        f"{certificate.get('seed', '-')}): {certificate.get('violations', '-')} of "
        f"{certificate.get('samples', 0):,} violate. {load_note(load_before)}.",
        "python -m benchmarks.bench_main_job"
        + (f" --output-dir {args.output_dir}" if args.output_dir else ""),
    )


def warning_lines(log: str) -> int:
    """Lines of a log that hold a Python warning (``UserWarning: ...``) or Gymnasium's
    ``WARN:``: what a clean log has none of."""
    return sum("Warning:" in line or "WARN:" in line for line in log.splitlines())


def phase_table(rows: list[dict], wall: float) -> str:
    """Seconds and share of the wall time of each phase, summed over the iterations."""
    totals: dict[str, float] = {}
    for row in rows:
        for name, seconds in row.get("phases", {}).items():
            totals[name] = totals.get(name, 0.0) + seconds
    totals["start-up and the end"] = wall - sum(r["wall_time"] for r in rows)
    lines = ["| phase | s | share |", "|---|---:|---:|"]
    lines += [f"| {name} | {t:.0f} | {t / wall:.0%} |" for name, t in totals.items()]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
