"""How the main job's cost grows from the 4-coordinate problems to the 12-state quadrotor.

Run: ``python -m benchmarks.bench_growth [--seeds 0 1 2 3 4] [--dir PROBLEM=DIR ...]
[--quick]``; writes the "Cost growth across problems" section of BENCHMARKS.md. For each
registered problem and seed it reads the problem's default main-job run
(``python -m trainers.cegil_dagger --problem ID --seed S``) from that problem's ``--dir``
(:func:`~benchmarks.bench_seeds.finished_run`); a seed without one is run there first, as
``bench_seeds`` runs it (:func:`~benchmarks.common.run_trainer`), so that the command
rebuilds its inputs on a clean machine. A problem without ``--dir`` runs its seeds in a
temporary directory. ``--quick`` runs nothing: it tables the seeds that are finished and
writes no BENCHMARKS.md.

Everything is read from each run's ``report.json``: the problem's size (state dimension,
free coordinates of X0, starts of the first iteration's expert traces), the loop's work
(iterations, expert solves, dataset, state-grid cells visited), the wall time per phase and
the run's certificate. Per problem the table gives the median over seeds and the min-max;
then each problem's median expert solves and wall against the flying robot's.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import work
from benchmarks.bench_seeds import finished_run
from benchmarks.common import iterations_wall, run_trainer, write_section
from cegil_gym.problems import Box, list_problems
from trainers.config import Config, flat_settings
from trainers.grid import NET, get_init_samples

REFERENCE = Config.problem
"""The problem the others are measured against: the paper's flying robot, the default."""
PHASES = (*work.UNITS, "writing")
"""The timed phases of an iteration (``report.json``'s ``phases``), all that the iteration
line shows."""


def growth_row(run_dir: Path) -> dict[str, Any]:
    """One run's size, work, wall and certificate, from its ``report.json``.

    The initial starts are the first iteration's design, :func:`get_init_samples` again on the
    run's settings (the trainer records their number nowhere, and the design is deterministic);
    a run made before the Sobol design started from the epsilon-net. Cells visited are the
    last iteration's (the count is cumulative), None for a run that did not record them.
    """
    report = json.loads((run_dir / "report.json").read_text())
    rows, config = report["iterations"], flat_settings(report["config"])
    x0, training = (Box(report[k]["low"], report[k]["high"]) for k in ("x0", "training_x0"))
    starts = get_init_samples(
        training, np.asarray(config["eps"]), config.get("init_samples", NET), config["seed"]
    )
    phases = {p: sum(r["phases"].get(p, 0.0) for r in rows) for p in PHASES}
    return {
        "problem": config["problem"],
        "seed": config["seed"],
        "run": run_dir.name,
        "status": rows[-1]["status"],
        "state_dim": x0.dim,
        "free": int((~x0.fixed).sum()),
        "initial_starts": len(starts),
        "iterations": rows[-1]["iteration"],
        "solves": sum(r["expert_solves"] for r in rows),
        "dataset": rows[-1]["dataset_size"],
        "visited": rows[-1].get("visited_cells"),
        "phases": phases,
        "wall": iterations_wall(rows),
        "certificate": report.get("certificate"),
    }


def count(value: float) -> str:
    """A count, or the median of an even number of counts (which may end in .5)."""
    return f"{value:,.0f}" if float(value).is_integer() else f"{value:,.1f}"


def spread(values: Sequence[float], fmt: Callable[[float], str] = count) -> str:
    """``median (min-max)`` of ``values``, the median alone when they are all equal; "-" for
    none (a figure no run recorded)."""
    if not values:
        return "-"
    median = fmt(statistics.median(values))
    if min(values) == max(values):
        return median
    return f"{median} ({fmt(min(values))}-{fmt(max(values))})"


def certificate_cell(rows: Sequence[dict[str, Any]]) -> str:
    """The certificates of a problem's runs: violations (median, min-max) of their samples,
    and the largest upper bound on the violating fraction at its confidence; a run the
    trainer left without one (a run here that failed) is counted apart."""
    certs = [r["certificate"] for r in rows if r["certificate"]]
    missing = f"; {len(rows) - len(certs)} without one" if len(certs) < len(rows) else ""
    if not certs:
        return "none"
    worst = max(certs, key=lambda c: c["upper_bound"])
    return (
        f"{spread([c['violations'] for c in certs])} of {worst['samples']:,}; "
        f"bound <= {worst['upper_bound']:.1e} ({100 * worst['confidence']:.4g}%){missing}"
    )


def growth_table(problems: dict[str, list[dict[str, Any]]]) -> str:
    """One line per problem with runs: its size, work, walls (s) and certificates, each the
    median over its seeds and the min-max."""
    phases = [p for p in PHASES if any(r["phases"][p] for rows in problems.values() for r in rows)]
    lines = [
        "| problem | seeds | ended with no counter-example | state dimension | free "
        "coordinates of X0 | initial starts | iterations | expert solves | dataset size | "
        "state-grid cells visited | "
        + " | ".join(f"{p} s" for p in phases)
        + " | wall of the iterations s | certificate: violations; bound |",
        "|---|" + "---:|" * (10 + len(phases)) + "---|",
    ]
    for problem, rows in problems.items():
        if not rows:
            continue
        ended = sum(r["status"] == "No counter-example found." for r in rows)
        visited = [r["visited"] for r in rows if r["visited"] is not None]
        cells = [
            f"{len(rows)}",
            f"{ended} of {len(rows)}",
            *(spread([r[k] for r in rows]) for k in ("state_dim", "free", "initial_starts")),
            *(spread([r[k] for r in rows]) for k in ("iterations", "solves", "dataset")),
            spread(visited),
            *(spread([r["phases"][p] for r in rows], "{:,.1f}".format) for p in phases),
            spread([r["wall"] for r in rows], "{:,.0f}".format),
            certificate_cell(rows),
        ]
        lines.append(f"| {problem} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def relative_lines(problems: dict[str, list[dict[str, Any]]]) -> str:
    """Each problem's median expert solves and wall over the reference's (the flying robot)."""
    reference = problems.get(REFERENCE)
    if not reference:
        return f"No finished run of {REFERENCE}: nothing to measure the others against."

    def median(rows: Sequence[dict[str, Any]], key: str) -> float:
        return statistics.median(r[key] for r in rows)

    lines = [
        f"- {REFERENCE}, the reference: {median(reference, 'solves'):,.0f} expert solves and "
        f"{median(reference, 'wall'):,.0f} s of wall (medians over seeds)."
    ]
    for problem, rows in problems.items():
        if not rows or problem == REFERENCE:
            continue
        solves = median(rows, "solves") / median(reference, "solves")
        wall = median(rows, "wall") / median(reference, "wall")
        lines.append(
            f"- {problem}: {solves:.2f}x the expert solves and {wall:.2f}x the wall of "
            f"{REFERENCE} (medians over seeds)."
        )
    return "\n".join(lines)


def runs_table(problems: dict[str, list[dict[str, Any]]]) -> str:
    """Every run the table read: its directory, final status, work and wall."""
    lines = [
        "| problem | seed | run | final status | iterations | expert solves | wall of the "
        "iterations s |",
        "|---|---:|---|---|---:|---:|---:|",
    ]
    for problem, rows in problems.items():
        for r in rows:
            lines.append(
                f"| {problem} | {r['seed']} | {r['run']} | {r['status']} | {r['iterations']} | "
                f"{r['solves']:,} | {r['wall']:.0f} |"
            )
    return "\n".join(lines)


def parse_dirs(parser: argparse.ArgumentParser, items: Sequence[str]) -> dict[str, Path]:
    """``--dir PROBLEM=DIR`` arguments as {problem: directory}, each a registered problem."""
    dirs = {}
    for item in items:
        problem, sep, directory = item.partition("=")
        if not sep or not directory:
            parser.error(f"--dir takes PROBLEM=DIR, got {item!r}")
        if problem not in list_problems():
            parser.error(f"--dir names {problem!r}, not one of {', '.join(list_problems())}")
        dirs[problem] = Path(directory)
    return dirs


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument(
        "--dir", action="append", default=[], metavar="PROBLEM=DIR",
        help="a folder of PROBLEM's default runs (a missing seed is run there); default: "
        "a temporary one",
    )  # fmt: skip
    parser.add_argument(
        "--quick", action="store_true", help="only the finished runs, none run; no BENCHMARKS.md"
    )
    args = parser.parse_args(argv)
    dirs = parse_dirs(parser, args.dir)
    order = [REFERENCE, *(p for p in list_problems() if p != REFERENCE)]
    problems: dict[str, list[dict[str, Any]]] = {}
    with contextlib.ExitStack() as stack:
        for problem in order:
            flags = ["--problem", problem]
            output = dirs.get(problem)
            if output is None and not args.quick:
                output = Path(stack.enter_context(tempfile.TemporaryDirectory()))
            problems[problem] = []
            for seed in args.seeds:
                run_dir = finished_run(output, seed, flags) if output else None
                if run_dir is None and args.quick:
                    print(f"{problem} seed {seed}: no finished default run in {output}, skipped")
                    continue
                if run_dir is None:
                    print(f"{problem} seed {seed}: running it into {output}", flush=True)
                    run_dir, _, _ = run_trainer([*flags, "--seed", str(seed)], output)
                problems[problem].append(growth_row(run_dir))
    body = (
        "The default main job of each problem (`python -m trainers.cegil_dagger --problem ID "
        "--seed S`), read from its runs' report.json: the median over seeds, min-max in "
        "brackets. Initial starts: the first iteration's expert traces (the epsilon-net of "
        "X0, or the run's Sobol design). Walls: each phase and the sum of the iterations, "
        "summed over the run's iterations (start-up and the final certificate excluded). "
        "The runs were made on a shared host at different hours, beside other jobs; "
        "report.json records no host load, so the walls are as recorded. Iterations, expert "
        "solves, dataset sizes and cells visited are deterministic: a seed gives them again "
        f"on any host.\n\n{growth_table(problems)}\n\n{relative_lines(problems)}\n\n"
        f"The runs:\n\n{runs_table(problems)}"
    )
    print(body)
    if not args.quick:
        write_section(
            "Cost growth across problems",
            body,
            "python -m benchmarks.bench_growth"
            + (
                f" --seeds {' '.join(map(str, args.seeds))}"
                if args.seeds != [0, 1, 2, 3, 4]
                else ""
            )
            + "".join(f" --dir {p}={d}" for p, d in dirs.items()),
        )


if __name__ == "__main__":
    main()
