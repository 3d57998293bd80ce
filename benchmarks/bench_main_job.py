"""Wall time of the main job, ``python -m trainers.cegil_dagger`` on its defaults.

Run: ``python -m benchmarks.bench_main_job [--quick]``; writes the "Main job" section of
BENCHMARKS.md, beside the paper's figure (about 120 minutes for 6 iterations on an 8-core
Intel i7-10700). The job runs as a user runs it, in a subprocess, into ``--output-dir`` (a
temporary folder by default; keep it to pass to ``bench_learning --cegil-run``). The final
policy is then checked by ``python -m trainers.evaluate`` (the run's held-out certificate
starts plus the corners of X0).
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

from benchmarks.common import QUICK_TRAINER_FLAGS, load_note, run_trainer, write_section

PAPER_MINUTES = 120.0


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a tiny run, no BENCHMARKS.md")
    parser.add_argument("--output-dir", type=Path, help="keep the run here (default: discard)")
    args = parser.parse_args(argv)
    with contextlib.ExitStack() as stack:
        output = args.output_dir or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        load_before = os.getloadavg()[0]
        run_dir, code, wall = run_trainer(QUICK_TRAINER_FLAGS if args.quick else [], output)
        rows = json.loads((run_dir / "report.json").read_text())["iterations"]
        check = subprocess.run(
            [sys.executable, "-m", "trainers.evaluate", str(run_dir),
             *(["--samples", "64"] if args.quick else [])],
            check=False, capture_output=True, text=True,
        )  # fmt: skip
        if check.returncode not in (0, 1):  # 1: violations found, a result to report
            raise RuntimeError(f"trainers.evaluate failed on {run_dir}:\n{check.stderr}")
    last = rows[-1]
    settings = "quick flags" if args.quick else "defaults"
    solves = sum(r["expert_solves"] for r in rows)
    table = "\n".join([
        "| run | iterations | final status | exit code | expert solves | wall |",
        "|---|---:|---|---:|---:|---:|",
        f"| this machine, {settings} | {last['iteration']} | {last['status']} | {code} | "
        f"{solves:,} | {wall / 60:.1f} min |",
        f"| paper (8-core i7-10700) | 6 | - | - | - | ~{PAPER_MINUTES:.0f} min |",
    ])  # fmt: skip
    print(table)
    print(f"trainers.evaluate: {check.stdout.strip()}")
    if not args.quick:  # a tiny run's wall time says nothing beside the paper's full one
        ratio = PAPER_MINUTES * 60 / wall
        print(f"ratio paper / ours: {ratio:.1f}x")
        # The last iteration trains only if it found new data; sigma is the final policy's.
        final_sigma = next(r["sigma"] for r in reversed(rows) if r["sigma"] is not None)
        per_iteration = ", ".join(f"{r['wall_time']:.0f}" for r in rows)
        write_section(
            "Main job",
            f"{table}\n\nPaper / ours: {ratio:.1f}x less wall time on 2 "
            f"cores instead of 8. Seconds per iteration: {per_iteration} (the wall time "
            "above adds start-up and the final report). The final policy, by "
            f"`python -m trainers.evaluate RUN_DIR`: {check.stdout.strip()}. The run: falsifier "
            f"min rho {_signed(last['min_robustness'])} over {last['simulations']:,} simulations, "
            f"sigma {final_sigma:.3f} against the expert. {load_note(load_before)}.",
            "python -m benchmarks.bench_main_job"
            + (f" --output-dir {args.output_dir}" if args.output_dir else ""),
        )


def _signed(value: float | None) -> str:
    return "-" if value is None else f"{value:+.3f}"


if __name__ == "__main__":
    main()
