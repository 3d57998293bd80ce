"""Wall time of the main job, ``python -m trainers.cegil_dagger`` on its defaults.

Run: ``python -m benchmarks.bench_main_job [--quick]``; writes the "Main job" section of
BENCHMARKS.md, beside the paper's figure (about 120 minutes for 6 iterations on an 8-core
Intel i7-10700). The job runs as a user runs it, in a subprocess, into a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from benchmarks.common import QUICK_TRAINER_FLAGS, write_section

PAPER_MINUTES = 120.0


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="a tiny run, no BENCHMARKS.md")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as output:
        command = [sys.executable, "-m", "trainers.cegil_dagger", "--output-dir", output,
                   "--no-progress", *(QUICK_TRAINER_FLAGS if args.quick else [])]  # fmt: skip
        started = time.perf_counter()
        code = subprocess.run(command, check=False).returncode
        wall = time.perf_counter() - started
        (run_dir,) = Path(output).iterdir()
        rows = json.loads((run_dir / "report.json").read_text())["iterations"]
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
    print(f"ratio paper / ours: {PAPER_MINUTES * 60 / wall:.1f}x")
    if not args.quick:
        per_iteration = ", ".join(f"{r['wall_time']:.0f}" for r in rows)
        write_section(
            "Main job",
            f"{table}\n\nPaper / ours: {PAPER_MINUTES * 60 / wall:.1f}x less wall time on 2 "
            f"cores instead of 8. Seconds per iteration: {per_iteration} (the wall time "
            "above adds start-up and the final report).",
            "python -m benchmarks.bench_main_job",
        )


if __name__ == "__main__":
    main()
