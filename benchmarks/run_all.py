"""Run every benchmark present, one subprocess each, in order.

Run: ``python -m benchmarks.run_all [--quick]``; ``--quick`` is passed to each (tiny sizes, no
BENCHMARKS.md). A subprocess per benchmark keeps one's imports, threads and JIT builds from
skewing the next one's timings, and lets the others run if one fails. Exits 1 if any failed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

BENCHMARKS = (
    "bench_env",
    "bench_stl",
    "bench_expert",
    "bench_dask",
    "bench_falsify",
    "bench_controller",
    "bench_inference",
    "bench_acc",
    "bench_quadrotor",
    "bench_verify",
    "bench_learning",
    "bench_main_job",
    "bench_contention",
    "bench_seeds",
    "bench_growth",
)
"""Every benchmark module, in the order they run; missing ones are skipped."""
ROOT = Path(__file__).resolve().parent


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="tiny sizes, no BENCHMARKS.md")
    args = parser.parse_args(argv)
    failed = []
    for name in BENCHMARKS:
        if not (ROOT / f"{name}.py").exists():
            print(f"== {name}: not present, skipped", flush=True)
            continue
        command = [sys.executable, "-m", f"benchmarks.{name}", *(["--quick"] if args.quick else [])]
        print(f"== {' '.join(command[1:])}", flush=True)
        start = time.perf_counter()
        code = subprocess.run(command, cwd=ROOT.parent, check=False).returncode
        print(f"== {name}: exit {code} in {time.perf_counter() - start:.0f} s", flush=True)
        if code:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
