"""How reliably the main job succeeds: the default run on several seeds, each judged afresh.

Run: ``python -m benchmarks.bench_seeds [--seeds 0 1 2 3 4] [--quick] [--output-dir DIR]``;
writes the "Reliability across seeds" section of BENCHMARKS.md. Each seed runs
``python -m trainers.cegil_dagger --seed S`` as a user runs it (a subprocess, defaults
otherwise); its final policy is then judged on ``FRESH_SAMPLES`` uniform starts of X0 drawn
with ``FRESH_SEED``, a set that neither the run's falsifier, its validation nor its
certificate used, beside the run's own certificate from ``report.json``. With
``--output-dir``, a seed whose run there went to the end is judged, not run again.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from benchmarks.common import (
    QUICK_TRAINER_FLAGS,
    iterations_wall,
    load_note,
    run_trainer,
    write_section,
)
from cegil_gym.problems import make_problem
from trainers.cegil_dagger import EXIT_CODES
from trainers.certificate import certify
from trainers.policies import load_policy
from trainers.run import NO_COUNTER_EXAMPLE

FRESH_SEED = 20261215
"""Seed of the judging starts: not the held-out certificate's (12345), nor a run's streams."""
FRESH_SAMPLES = 10_000


def finished_run(output: Path, seed: int) -> Path | None:
    """A run of ``seed`` in ``output`` that went to the end (it has its certificate), if any:
    an interrupted benchmark goes on from the seeds it has not finished."""
    for run_dir in sorted(output.glob(f"*__cegil__{seed}__*")):
        report = run_dir / "report.json"
        if report.exists() and json.loads(report.read_text()).get("certificate"):
            return run_dir
    return None


def judge_run(run_dir: Path, samples: int, code: int | None = None) -> dict[str, Any]:
    """One row: the run's status and cost, its certificate, and the fresh starts' verdict.

    The wall time is :func:`~benchmarks.common.iterations_wall`, for a seed run here as for
    one found finished.

    :param code: the trainer's exit code; None (a run found finished): the one its final
        status maps to.
    """
    report = json.loads((run_dir / "report.json").read_text())
    rows, config = report["iterations"], report["config"]
    torch.set_num_threads(config["torch_threads"])
    # Runs made before the problem API name the env and its dynamics instead.
    problem_id = config.get("problem", config.get("env_id"))
    kwargs = config.get("problem_kwargs", {"dynamics": config.get("dynamics", "differential")})
    problem = make_problem(problem_id, **kwargs)
    fresh, _ = certify(load_policy(run_dir / "policy.pt"), problem, samples, seed=FRESH_SEED)
    return {
        "seed": config["seed"],
        "status": rows[-1]["status"],
        "code": EXIT_CODES[rows[-1]["status"]] if code is None else code,
        "iterations": rows[-1]["iteration"],
        "solves": sum(r["expert_solves"] for r in rows),
        "wall": iterations_wall(rows),
        "fresh": fresh,
        "certificate": report.get("certificate"),
    }


def table(rows: Sequence[dict[str, Any]]) -> str:
    samples = rows[0]["fresh"].samples
    lines = [
        "| seed | final status | exit | iterations | expert solves | wall of the iterations | "
        "violations, "
        f"{samples:,} fresh starts (min rho) | certificate: violations, bound (95%) |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        cert = r["certificate"]
        certified = (
            "-"
            if cert is None
            else f"{cert['violations']} of {cert['samples']:,}, {cert['upper_bound']:.1e}"
        )
        lines.append(
            f"| {r['seed']} | {r['status']} | {r['code']} | {r['iterations']} | "
            f"{r['solves']:,} | {r['wall'] / 60:.1f} min | {r['fresh'].violations} "
            f"({r['fresh'].rho_min:+.3f}) | {certified} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--quick", action="store_true", help="tiny runs, no BENCHMARKS.md")
    parser.add_argument("--output-dir", type=Path, help="keep the runs here (default: discard)")
    args = parser.parse_args(argv)
    samples = 64 if args.quick else FRESH_SAMPLES
    load_before = os.getloadavg()[0]
    rows = []
    with contextlib.ExitStack() as stack:
        output = args.output_dir or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        for seed in args.seeds:
            run_dir, code = finished_run(output, seed), None
            if run_dir is None:
                flags = [*(QUICK_TRAINER_FLAGS if args.quick else []), "--seed", str(seed)]
                run_dir, code, _ = run_trainer(flags, output)
            rows.append(judge_run(run_dir, samples, code))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    body = table(rows)
    print(body)
    succeeded = sum(
        r["code"] == EXIT_CODES[NO_COUNTER_EXAMPLE] and r["fresh"].violations == 0 for r in rows
    )
    summary = (
        f'{succeeded} of {len(rows)} seeds ended "{NO_COUNTER_EXAMPLE}" with no violation on '
        f"the {samples:,} fresh starts (seed {FRESH_SEED}, uniform in X0, used by no run)."
    )
    print(summary)
    if not args.quick:
        write_section(
            "Reliability across seeds",
            f"The default main job on each seed. {summary} The certificate is the run's own, "
            "on its held-out starts (seed 12345), written by the trainer to report.json. Wall: "
            "the sum of the run's iterations (report.json), without the start-up and the final "
            'certificate ("Main job" has those). '
            f"{load_note(load_before)}.\n\n{body}",
            "python -m benchmarks.bench_seeds"
            + (
                f" --seeds {' '.join(map(str, args.seeds))}"
                if args.seeds != [0, 1, 2, 3, 4]
                else ""
            )
            + (f" --output-dir {args.output_dir}" if args.output_dir else ""),
        )


if __name__ == "__main__":
    main()
