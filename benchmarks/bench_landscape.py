"""Where the final networks' rare violations lie in X0, and what rho says around them.

Run: ``python -m benchmarks.bench_landscape --output-dir DIR [--seeds 2 3 4] [--samples N]
[--faces M]``; writes the "Landscape of rare violations" section of BENCHMARKS.md. ``DIR`` is
an ``--output-dir`` of :mod:`benchmarks.bench_seeds` (a seed whose default run is missing
there is run first, so the command rebuilds its inputs on a clean machine).

For each seed's final network (X0 scaled to [0, 1]^d, as the falsifier searches it):

* ``N`` uniform starts, by default bench_seeds' own fresh ones (its seed ``FRESH_SEED``,
  1,000,000: the violations its table counts): the violating ones, each with its distance to
  X0's nearest face and its rho;
* around each violating start (the :data:`DESCRIBED` worst), the share of :data:`AROUND`
  Gaussian starts that violate at the scales :data:`NEEDLE_SCALES` (how wide a violating set
  is), and their median rho (what a search sees beside it);
* ``M`` starts drawn uniformly on X0's faces (one coordinate at 0 or 1): how many violate,
  beside the uniform starts' rate.

This is the measurement behind docs/design.md "The falsifier", "Why the late violations are
out of a search's reach".
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.bench_seeds import FRESH_SAMPLES, FRESH_SEED, finished_run, run_problem
from benchmarks.common import run_trainer, write_section
from cegil_gym.executors import JoblibExecutor
from cegil_gym.problems import Problem
from cegil_gym.rollout import Policy
from trainers.certificate import judge, uniform_starts
from trainers.evaluate import load_controller
from trainers.falsify import from_unit, to_unit

LANDSCAPE_SEED = 20261222
"""Seed of this benchmark's own draws (the needles' and the faces' starts)."""
NEEDLE_SCALES = (0.001, 0.003, 0.01, 0.03, 0.1)
AROUND = 256
"""Gaussian starts per scale around each violating start."""
DESCRIBED = 8
"""Violating starts whose neighbourhood is measured, the lowest rho first (a final network
has a few; an early one thousands)."""
NEAR_FACE = 0.011
"""A distance to a face (X0 scaled to [0, 1]^d) to count the violating starts within."""


@dataclass(frozen=True)
class Landscape:
    """One network's measurement (see the module docstring)."""

    seed: int
    samples: int
    violations: int  # of the uniform starts
    violators: np.ndarray  # (k, d) in [0, 1]^d, the DESCRIBED lowest-rho violating starts
    rho: np.ndarray  # (k,)
    needles: np.ndarray  # (k, scales): share violating around each
    beside: np.ndarray  # (k, scales): median rho around each
    faces: int
    face_violations: int

    @property
    def face_distance(self) -> np.ndarray:
        return np.minimum(self.violators, 1.0 - self.violators).min(axis=1)


def face_starts(d: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points drawn uniformly on the faces of [0, 1]^d (each face equally likely)."""
    u = rng.uniform(size=(n, d))
    u[np.arange(n), rng.integers(d, size=n)] = rng.integers(2, size=n)
    return u


def rho_of(policy: Policy, problem: Problem, u: np.ndarray, workers: JoblibExecutor) -> np.ndarray:
    """rho(Phi(p_bar)) of the closed loop from each point of [0, 1]^d."""
    return judge(policy, problem, from_unit(problem.x0, u), executor=workers).robustness


def measure(run_dir: Path, seed: int, samples: int, faces: int) -> Landscape:
    """The landscape of one run's final network."""
    problem = run_problem(json.loads((run_dir / "report.json").read_text())["config"])
    policy = load_controller(run_dir / "policy.pt")
    workers = JoblibExecutor(2)
    fresh = uniform_starts(problem.x0, samples, np.random.default_rng(FRESH_SEED))
    uniform = judge(policy, problem, fresh, executor=workers)
    rng = np.random.default_rng((LANDSCAPE_SEED, seed))
    bad = np.flatnonzero(uniform.robustness < 0)
    bad = bad[np.argsort(uniform.robustness[bad], kind="stable")][:DESCRIBED]
    violators = to_unit(problem.x0, uniform.starts[bad])
    needles = np.zeros((len(violators), len(NEEDLE_SCALES)))
    beside = np.zeros_like(needles)
    for i, centre in enumerate(violators):
        for j, scale in enumerate(NEEDLE_SCALES):
            around = np.clip(centre + scale * rng.standard_normal((AROUND, len(centre))), 0, 1)
            rho = rho_of(policy, problem, around, workers)
            needles[i, j], beside[i, j] = np.mean(rho < 0), np.median(rho)
    on_faces = rho_of(policy, problem, face_starts(violators.shape[1], faces, rng), workers)
    return Landscape(
        seed, samples, uniform.violations, violators, uniform.robustness[bad], needles, beside,
        faces, int((on_faces < 0).sum()),
    )  # fmt: skip


def table(landscapes: Sequence[Landscape]) -> str:
    """One row per violating start."""
    scales = ", ".join(f"{s:g}" for s in NEEDLE_SCALES)
    lines = [
        f"| seed | start in [0, 1]^d | distance to a face | rho | share violating at scale "
        f"{scales} (median rho) |",
        "|---:|---|---:|---:|---|",
    ]
    for land in landscapes:
        for u, dist, rho, share, med in zip(
            land.violators, land.face_distance, land.rho, land.needles, land.beside, strict=True
        ):
            around = ", ".join(f"{s:.3f} ({m:+.2f})" for s, m in zip(share, med, strict=True))
            point = np.array2string(u, precision=3, separator=", ")
            lines.append(f"| {land.seed} | {point} | {dist:.4f} | {rho:+.2f} | {around} |")
    return "\n".join(lines)


def rates(landscapes: Sequence[Landscape]) -> str:
    """Uniform against faces, per network and pooled."""
    lines = [
        "| seed | uniform: violating / starts | on the faces: violating / starts | rate ratio |",
        "|---:|---:|---:|---:|",
    ]

    def row(name: str, k: int, n: int, kf: int, nf: int) -> str:
        ratio = f"{(kf / nf) / (k / n):.0f}x" if k else "-"
        return f"| {name} | {k} / {n:,} | {kf} / {nf:,} | {ratio} |"

    for land in landscapes:
        lines.append(
            row(str(land.seed), land.violations, land.samples, land.face_violations, land.faces)
        )
    lines.append(row(
        "all", sum(x.violations for x in landscapes), sum(x.samples for x in landscapes),
        sum(x.face_violations for x in landscapes), sum(x.faces for x in landscapes),
    ))  # fmt: skip
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--output-dir", type=Path, required=True, help="bench_seeds' runs")
    parser.add_argument("--seeds", type=int, nargs="+", default=[2, 3, 4])
    parser.add_argument(
        "--samples", type=int, default=FRESH_SAMPLES,
        help="bench_seeds' fresh uniform starts per network (the first N)",
    )  # fmt: skip
    parser.add_argument(
        "--faces", type=int, default=50_000, help="starts on X0's faces per network"
    )
    args = parser.parse_args(argv)
    landscapes = []
    for seed in args.seeds:
        run_dir = finished_run(args.output_dir, seed)
        if run_dir is None:
            run_dir, _, _ = run_trainer(["--seed", str(seed)], args.output_dir)
        landscapes.append(measure(run_dir, seed, args.samples, args.faces))
        print(table(landscapes[-1:]), flush=True)
    near = sum(int((x.face_distance <= NEAR_FACE).sum()) for x in landscapes)
    total = sum(len(x.rho) for x in landscapes)
    d = landscapes[0].violators.shape[1]
    band = 1.0 - (1.0 - 2 * NEAR_FACE) ** d
    body = (
        f"The final network of the default main job on seeds {', '.join(map(str, args.seeds))} "
        f"(bench_seeds' runs). X0 scaled to [0, 1]^{d}, as the falsifier searches it. "
        f"{near} of the {total} violating uniform starts described below lie within "
        f"{NEAR_FACE} of a face of X0, a band that holds {band:.1%} of X0.\n\nEach violating "
        f"uniform start (at most the {DESCRIBED} lowest-rho per network), and "
        f"{AROUND} Gaussian starts around it at each scale (clipped to X0):\n\n"
        f"{table(landscapes)}\n\nThe uniform starts against starts drawn on X0's faces:\n\n"
        f"{rates(landscapes)}"
    )
    print(body)
    write_section(
        "Landscape of rare violations",
        body,
        f"python -m benchmarks.bench_landscape --output-dir {args.output_dir}"
        + (f" --seeds {' '.join(map(str, args.seeds))}" if args.seeds != [2, 3, 4] else "")
        + (f" --samples {args.samples}" if args.samples != FRESH_SAMPLES else "")
        + (f" --faces {args.faces}" if args.faces != 50_000 else ""),
    )


if __name__ == "__main__":
    main()
