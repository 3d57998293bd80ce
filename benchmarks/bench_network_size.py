"""How large the learner must be: the default main job at several network sizes, seeds 0-4.

Run: ``python -m benchmarks.bench_network_size [--problems ID ...] [--sizes SIZE ...]
[--seeds 0 1 2 3 4] [--output-dir DIR] [--fresh N] [--quick]``; writes the "Network size"
section of BENCHMARKS.md (not with ``--quick``). Each (problem, size, seed) runs
``python -m trainers.cegil_dagger --problem ID --hidden SIZE --seed S`` as a user runs it
(defaults otherwise; SIZE ``paper`` is the paper's 6 x 256), into ``DIR/ID/SIZE``; a run
there that went to the end is judged, not run again
(:func:`benchmarks.bench_seeds.finished_run`). Each final network is judged on the same
``--fresh`` uniform starts of X0 (:data:`benchmarks.bench_seeds.FRESH_SEED`), beside the run's
own certificate, and its ONNX export timed at batch 1 (one ONNX Runtime thread, as
``bench_controller``). A size *holds* on a problem when every seed ended "No counter-example
found." with a clean certificate and no violating fresh start; the smallest size that holds
is the one to make the problem's default. A size's seeds stop at the first that does not hold
(the size cannot hold then, and a failing run costs ``--k-max`` iterations); ``--all-seeds``
runs every seed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from benchmarks.bench_controller import learner_step
from benchmarks.bench_seeds import finished_run, judge_run, run_problem
from benchmarks.common import (
    QUICK_TRAINER_FLAGS,
    layers_label,
    learner_layers,
    load_note,
    matmul_gflops,
    run_trainer,
    write_section,
)
from cegil_gym.problems import Problem
from trainers import load_policy
from trainers.cegil_dagger import EXIT_CODES
from trainers.config import HIDDEN_PRESETS, configure, parse_hidden
from trainers.export import export_bytes
from trainers.run import NO_COUNTER_EXAMPLE

PROBLEMS = ("FlyingRobot-v0", "AdaptiveCruise-v0")
SIZES = ("paper", "128,128,128,128", "64,64,64", "32,32")
"""From the paper's network (6 x 256) down to 2 x 32."""
FRESH = 10_000
"""Fresh uniform starts per final network: a tenth of the certificate, enough to tell a size
that fails often from one that holds; ``bench_seeds`` judges the defaults on 1,000,000."""
LATENCY_STARTS = 8
"""Closed loops whose observations time the ONNX export at batch 1."""


def layers(size: str) -> list[int]:
    """The hidden layer sizes of ``size`` (``--hidden``'s form: ``32,32`` or a preset)."""
    parsed = parse_hidden(size)
    return HIDDEN_PRESETS[parsed] if isinstance(parsed, str) else parsed


def default_layers(problem_id: str) -> list[int]:
    """The learner's size when no ``--hidden`` is given: the problem's, else the paper's."""
    return learner_layers(configure({"problem": problem_id})[0].flat())


def size_label(size: str, default: Sequence[int]) -> str:
    """``128,128`` as ``2 x 128``; `` (default)`` when it is ``default``'s layers."""
    widths = layers(size)
    return layers_label(widths) + (" (default)" if widths == list(default) else "")


def onnx_batch1_ms(run_dir: Path, problem: Problem) -> float:
    """Median ms of one batch-1 ``predict`` of the run's ONNX export, on observations of the
    final network's closed loops from seeded starts (one thread, as deployed)."""
    policy = load_policy(run_dir / "policy.pt")
    _, exported = export_bytes(policy, "onnx")
    env = gym.make(problem.env_id, **problem.env_kwargs)
    rng = np.random.default_rng(0)
    observations = []
    for _ in range(LATENCY_STARTS):
        x0 = rng.uniform(problem.x0.low, problem.x0.high)
        obs, _ = env.reset(options={"initial_state": x0})
        for _ in range(problem.episode_steps):
            observations.append(obs)
            obs, *_ = env.step(exported.predict(obs)[0])
    torch.set_num_threads(1)
    return 1e3 * learner_step(exported.predict, np.array(observations))


def run_row(run_dir: Path, code: int | None, samples: int) -> dict[str, Any]:
    """:func:`benchmarks.bench_seeds.judge_run`'s row, with the phases' wall, the final
    network's sigma and its ONNX latency."""
    row = judge_run(run_dir, samples, code)
    config = json.loads((run_dir / "report.json").read_text())["config"]
    phases: dict[str, float] = {}
    for r in row["report_iterations"]:
        for name, seconds in r.get("phases", {}).items():
            phases[name] = phases.get(name, 0.0) + seconds
    sigmas = [r["sigma"] for r in row["report_iterations"] if r.get("sigma") is not None]
    row.update(
        phases=phases,
        sigma=sigmas[-1] if sigmas else None,
        onnx_ms=onnx_batch1_ms(run_dir, run_problem(config)),
    )
    return row


def holds(row: Mapping[str, Any]) -> bool:
    """The run ended "No counter-example found." with a clean certificate and no violating
    fresh start."""
    cert = row["certificate"]
    return (
        row["code"] == EXIT_CODES[NO_COUNTER_EXAMPLE]
        and cert is not None
        and cert["violations"] == 0
        and row["fresh"].violations == 0
    )


def seeds_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """One line per (size, seed)."""
    phase_names = sorted({name for r in rows for name in r["phases"]})
    lines = [
        "| size | seed | final status | iterations | expert solves | wall of the iterations | "
        + " | ".join(f"{name} s" for name in phase_names)
        + f" | certificate | violations, {rows[0]['fresh'].samples:,} fresh starts (min rho) "
        "| sigma | ONNX batch 1 ms |",
        "|---|---:|---|---:|---:|---:|" + "---:|" * len(phase_names) + "---:|---:|---:|---:|",
    ]
    for r in rows:
        cert = r["certificate"]
        certified = "-" if cert is None else f"{cert['violations']} of {cert['samples']:,}"
        sigma = "-" if r["sigma"] is None else f"{r['sigma']:.3f}"
        lines.append(
            f"| {r['size']} | {r['seed']} | {r['status']} | {r['iterations']} | "
            f"{r['solves']:,} | {r['wall'] / 60:.1f} min | "
            + " | ".join(f"{r['phases'].get(name, 0.0):.0f}" for name in phase_names)
            + f" | {certified} | {r['fresh'].violations} ({r['fresh'].rho_min:+.3f}) | {sigma} "
            f"| {r['onnx_ms']:.4f} |"
        )
    return "\n".join(lines)


def sizes_table(rows: Sequence[Mapping[str, Any]], sizes: Sequence[str]) -> str:
    """One line per size: how many seeds hold, and the medians over seeds."""
    lines = [
        "| size | seeds that hold | median iterations | median expert solves | "
        "median wall of the iterations | median sigma | median ONNX batch 1 ms |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for size in sizes:
        mine = [r for r in rows if r["size_flag"] == size]
        sigmas = [r["sigma"] for r in mine if r["sigma"] is not None]
        lines.append(
            f"| {mine[0]['size']} | {sum(map(holds, mine))} of {len(mine)} | "
            f"{statistics.median(r['iterations'] for r in mine):g} | "
            f"{statistics.median(r['solves'] for r in mine):,.0f} | "
            f"{statistics.median(r['wall'] for r in mine) / 60:.1f} min | "
            + (f"{statistics.median(sigmas):.3f}" if sigmas else "-")
            + f" | {statistics.median(r['onnx_ms'] for r in mine):.4f} |"
        )
    return "\n".join(lines)


def smallest_that_holds(rows: Sequence[Mapping[str, Any]], sizes: Sequence[str]) -> str | None:
    """The size with the fewest hidden units whose every seed holds; None if none does."""
    held = [s for s in sizes if all(holds(r) for r in rows if r["size_flag"] == s)]
    return min(held, key=lambda size: sum(layers(size)), default=None)


def problem_body(problem_id: str, rows: Sequence[Mapping[str, Any]], sizes: Sequence[str]) -> str:
    """The problem's part of the section: the summary, the per-size and per-seed tables."""
    best = smallest_that_holds(rows, sizes)
    verdict = (
        "the smallest size whose every seed holds: **"
        + next(r["size"] for r in rows if r["size_flag"] == best)
        + "**"
        if best
        else "no size holds on every seed"
    )
    return f"### {problem_id}\n\n{verdict}.\n\n{sizes_table(rows, sizes)}\n\n{seeds_table(rows)}"


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--problems", nargs="+", default=list(PROBLEMS))
    parser.add_argument("--sizes", nargs="+", default=list(SIZES))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--output-dir", type=Path, default=Path("network-size-runs"))
    parser.add_argument("--fresh", type=int, default=FRESH, help="fresh starts per network")
    parser.add_argument(
        "--all-seeds", action="store_true", help="go on with a size after a seed that fails"
    )
    parser.add_argument("--quick", action="store_true", help="tiny runs, no BENCHMARKS.md")
    args = parser.parse_args(argv)
    defaults = QUICK_TRAINER_FLAGS if args.quick else []
    samples = 64 if args.quick else args.fresh
    gflops, load_before = matmul_gflops(), os.getloadavg()[0]
    bodies = []
    for problem_id in args.problems:
        rows, default = [], default_layers(problem_id)
        for size in args.sizes:
            output = args.output_dir / problem_id / size.replace(",", "x")
            flags = [*defaults, "--problem", problem_id, "--hidden", size]
            for seed in args.seeds:
                run_dir, code = finished_run(output, seed, flags), None
                if run_dir is None:
                    print(f"{problem_id}, {size}, seed {seed}", flush=True)
                    run_dir, code, _ = run_trainer([*flags, "--seed", str(seed)], output)
                row = run_row(run_dir, code, samples)
                rows.append({**row, "size_flag": size, "size": size_label(size, default)})
                print(seeds_table(rows[-1:]).splitlines()[2], flush=True)
                if not (holds(row) or args.all_seeds):
                    break
        bodies.append(problem_body(problem_id, rows, args.sizes))
    body = (
        f"Float32 4096 x 256 x 256 products at {gflops:.0f} GFLOP/s at the start. Each size "
        "is the trainer's default main job with `--hidden SIZE` (`paper`: the paper's "
        "6 x 256; (default): the problem's size when no `--hidden` is given); a size holds "
        'when its run ends "No counter-example found." with '
        f"a clean certificate (its held-out starts) and none of {samples:,} fresh uniform "
        "starts violates"
        + ("" if args.all_seeds else "; a size's seeds stop at the first that does not hold")
        + ". Wall: the sum of the run's iterations; the phases' columns sum each "
        "phase over them. sigma: the final network's, as the run judged it. ONNX: the final "
        f"network's export, batch 1, one thread. {load_note(load_before)}.\n\n"
        + "\n\n".join(bodies)
    )
    print(body)
    if not args.quick:
        command = (
            f"python -m benchmarks.bench_network_size --problems {' '.join(args.problems)} "
            f"--sizes {' '.join(args.sizes)} --seeds {' '.join(map(str, args.seeds))} "
            f"--output-dir {args.output_dir}"
            + (f" --fresh {args.fresh}" if args.fresh != FRESH else "")
            + (" --all-seeds" if args.all_seeds else "")
        )
        write_section("Network size", body, command)


if __name__ == "__main__":
    main()
