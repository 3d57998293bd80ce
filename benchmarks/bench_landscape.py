"""Where the final networks' last violations lie, in X0 and in the shell around it, and what
rho says around them.

Run: ``python -m benchmarks.bench_landscape --output-dir DIR [--baseline DIR2
--baseline-flags FLAGS] [--seeds 2 3 4] [--samples N] [--shell S] [--faces M] [--quick]``;
writes the "Landscape of rare violations" section of BENCHMARKS.md (not with ``--quick``).
``DIR`` is an ``--output-dir`` of :mod:`benchmarks.bench_seeds` (the defaults' runs), ``DIR2``
its ``--baseline`` with the same ``--baseline-flags`` (the margin's measurement: ``--baseline
A --baseline-flags "--margin 0"``, the loop on X0 alone); each is an arm, measured alike. A
seed whose run of the arm's settings is missing there is run first (with ``--quick``, both
arms get :data:`~benchmarks.common.QUICK_TRAINER_FLAGS`), so the command rebuilds its inputs
on a clean machine.

For each seed's final network, X0 scaled to [0, 1]^d as the falsifier searches it:

* the ``N`` fresh uniform starts of X0 that bench_seeds judges it on (seed ``FRESH_SEED``,
  1,000,000 by default) and the ``S`` starts of the shell between X0 and X0 inflated by the
  problem's default margin (seed ``SHELL_SEED``, by default ``min(N, SHELL_SAMPLES)`` as
  bench_seeds): their verdicts are bench_seeds' own, read from the run directory (judged and
  kept there if missing), and the violating starts they keep, worst first, are located: one
  inside X0 by its distance to X0's nearest face, one in the shell by how far past X0's face
  it lies (in units of X0's side) and by its distance to the inflated set's face. A verdict
  made before verdicts kept their violating starts has its starts judged again;
* around each of the :data:`DESCRIBED` lowest-rho violating starts of each set, the share of
  :data:`AROUND` Gaussian starts that violate at the scales :data:`NEEDLE_SCALES` (how wide a
  violating set is), and their median rho (what a search sees beside it), clipped to X0 for
  a start inside it and to the inflated X0 for one in the shell;
* ``M`` starts drawn uniformly on X0's faces (one coordinate at 0 or 1): how many violate,
  beside the uniform starts' rate.

Per arm, the section says how many violations lie inside X0, how many of them within
:data:`NEAR_FACE` of its face, and how many lie in the shell: where the last violations are
now. This is the measurement behind docs/design.md "The falsifier", "Why the last violations
are out of a search's reach".
"""

from __future__ import annotations

import argparse
import json
import shlex
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.bench_seeds import (
    FRESH_SAMPLES,
    FRESH_SEED,
    SHELL_SAMPLES,
    SHELL_SEED,
    default_margin,
    finished_run,
    fresh_verdict,
    run_problem,
    shell_verdict,
)
from benchmarks.common import QUICK_TRAINER_FLAGS, run_trainer, shell_starts, write_section
from cegil_gym.executors import JoblibExecutor
from cegil_gym.problems import Box, Problem
from cegil_gym.rollout import Policy
from cegil_gym.stl import violated
from trainers.certificate import (
    KEPT_VIOLATIONS,
    Certificate,
    judge,
    uniform_starts,
    worst_violators,
)
from trainers.evaluate import load_controller
from trainers.falsify import from_unit, to_unit

LANDSCAPE_SEED = 20261222
"""Seed of this benchmark's own draws (the needles' and the faces' starts)."""
NEEDLE_SCALES = (0.001, 0.003, 0.01, 0.03, 0.1)
AROUND = 256
"""Gaussian starts per scale around each violating start."""
DESCRIBED = 8
"""Violating starts whose neighbourhood is measured, per network and set (inside X0, in the
shell), the lowest rho first (a final network has a few; an early one thousands)."""
NEAR_FACE = 0.011
"""A distance to X0's face (X0 scaled to [0, 1]^d), on either side, to count the violating
starts within."""
SEEDS = [2, 3, 4]
FACES = 50_000
QUICK_SAMPLES, QUICK_FACES = 256, 64
"""``--quick``'s default ``--samples`` and ``--faces``."""


@dataclass(frozen=True)
class Landscape:
    """One network's measurement (see the module docstring). Points are in X0's [0, 1]^d
    (:func:`~trainers.falsify.to_unit` over X0), those in the shell outside it."""

    seed: int
    margin: float  # the shell's: X0 inflated by it, minus X0
    samples: int  # fresh uniform starts of X0
    violations: int  # of them
    shell_samples: int
    shell_violations: int
    faces: int
    face_violations: int
    located: np.ndarray  # (k, d): the violating starts kept, worst first, X0's then the shell's
    rho: np.ndarray  # (k,)
    in_shell: np.ndarray  # (k,) bool
    outer: np.ndarray  # (2, d): the inflated X0's low and high corners
    described: np.ndarray  # indices into located: the DESCRIBED lowest-rho of each set
    needles: np.ndarray  # (len(described), scales): share violating around each
    beside: np.ndarray  # (len(described), scales): median rho around each

    @property
    def face_distance(self) -> np.ndarray:
        """Each located start's distance to X0's nearest face: inside X0 >= 0; in the shell,
        minus how far past X0's face it lies (the most over the coordinates, in units of
        X0's side)."""
        return np.minimum(self.located, 1.0 - self.located).min(axis=1)

    @property
    def outer_distance(self) -> np.ndarray:
        """Each located start's distance to the inflated X0's nearest face."""
        low, high = self.outer
        return np.minimum(self.located - low, high - self.located).min(axis=1)

    @property
    def near_face(self) -> np.ndarray:
        """Which located starts lie within :data:`NEAR_FACE` of X0's face, on either side."""
        return np.abs(self.face_distance) <= NEAR_FACE


def face_starts(d: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points drawn uniformly on the faces of [0, 1]^d (each face equally likely)."""
    u = rng.uniform(size=(n, d))
    u[np.arange(n), rng.integers(d, size=n)] = rng.integers(2, size=n)
    return u


def states_in(box: Box, x0: Box, u: np.ndarray) -> np.ndarray:
    """Points ``u`` of X0's [0, 1]^d, clipped to ``box`` (X0 or a box around it), as states."""
    low, high = to_unit(x0, np.stack([box.low, box.high]))
    return from_unit(box, (np.clip(u, low, high) - low) / (high - low))


def rho_at(
    policy: Policy, problem: Problem, states: np.ndarray, workers: JoblibExecutor
) -> np.ndarray:
    """rho(Phi(p_bar)) of the closed loop from each state."""
    return judge(policy, problem, states, executor=workers).robustness


def violating_starts(
    verdict: Certificate,
    draw: Callable[[], np.ndarray],
    policy: Policy,
    problem: Problem,
    workers: JoblibExecutor,
) -> tuple[np.ndarray, np.ndarray]:
    """A verdict's violating starts, worst first (at most ``KEPT_VIOLATIONS``), and their rho.

    :param draw: the verdict's starts, drawn again: judged only for a verdict made before
        verdicts kept their violating starts (it has violations but keeps none).
    """
    if verdict.violations and not verdict.violating_starts:
        judged = judge(policy, problem, draw(), executor=workers)
        starts = np.array(worst_violators(judged.starts, judged.robustness))
    else:
        starts = np.asarray(verdict.violating_starts, dtype=np.float64)
    starts = starts.reshape(-1, problem.x0.dim)
    return starts, rho_at(policy, problem, starts, workers)


def measure(run_dir: Path, seed: int, samples: int, shell_samples: int, faces: int) -> Landscape:
    """The landscape of one run's final network."""
    problem = run_problem(json.loads((run_dir / "report.json").read_text())["config"])
    margin = default_margin(problem)
    x0, outer = problem.x0, problem.with_margin(margin).x0
    policy = load_controller(run_dir / "policy.pt")
    workers = JoblibExecutor(2)
    fresh = fresh_verdict(run_dir, problem, samples)
    shell = shell_verdict(run_dir, problem, shell_samples)
    inside, rho_inside = violating_starts(
        fresh, lambda: uniform_starts(x0, samples, np.random.default_rng(FRESH_SEED)),
        policy, problem, workers,
    )  # fmt: skip
    outside, rho_outside = violating_starts(
        shell, lambda: shell_starts(problem, margin, shell_samples, SHELL_SEED),
        policy, problem, workers,
    )  # fmt: skip
    located = to_unit(x0, np.concatenate([inside, outside]))
    rho = np.concatenate([rho_inside, rho_outside])
    in_shell = np.arange(len(rho)) >= len(rho_inside)
    described = np.concatenate([
        np.flatnonzero(in_shell == s)[np.argsort(rho[in_shell == s], kind="stable")][:DESCRIBED]
        for s in (False, True)
    ])  # fmt: skip
    rng = np.random.default_rng((LANDSCAPE_SEED, seed))
    needles = np.zeros((len(described), len(NEEDLE_SCALES)))
    beside = np.zeros_like(needles)
    for i, index in enumerate(described):
        centre, box = located[index], outer if in_shell[index] else x0
        for j, scale in enumerate(NEEDLE_SCALES):
            around = centre + scale * rng.standard_normal((AROUND, len(centre)))
            around_rho = rho_at(policy, problem, states_in(box, x0, around), workers)
            needles[i, j], beside[i, j] = np.mean(violated(around_rho)), np.median(around_rho)
    on_faces = face_starts(located.shape[1], faces, rng)
    face_rho = rho_at(policy, problem, from_unit(x0, on_faces), workers)
    return Landscape(
        seed, margin, samples, fresh.violations, shell_samples, shell.violations, faces,
        int(violated(face_rho).sum()), located, rho, in_shell,
        to_unit(x0, np.stack([outer.low, outer.high])), described, needles, beside,
    )  # fmt: skip


def table(landscapes: Sequence[Landscape]) -> str:
    """One row per described violating start."""
    scales = ", ".join(f"{s:g}" for s in NEEDLE_SCALES)
    lines = [
        "| seed | set | start in X0's [0, 1]^d | distance to X0's face (- past it) | distance "
        f"to the inflated X0's face | rho | share violating at scale {scales} (median rho) |",
        "|---:|---|---|---:|---:|---:|---|",
    ]
    for land in landscapes:
        d = land.described
        for index, share, med in zip(d, land.needles, land.beside, strict=True):
            around = ", ".join(f"{s:.3f} ({m:+.2f})" for s, m in zip(share, med, strict=True))
            point = "[" + ", ".join(f"{v:.3f}" for v in land.located[index]) + "]"
            lines.append(
                f"| {land.seed} | {'shell' if land.in_shell[index] else 'X0'} | {point} | "
                f"{land.face_distance[index]:+.4f} | {land.outer_distance[index]:.4f} | "
                f"{land.rho[index]:+.2f} | {around} |"
            )
    return "\n".join(lines)


def rates(landscapes: Sequence[Landscape]) -> str:
    """Inside X0, in the shell, on X0's faces, per network and pooled; and how many located
    violating starts lie within NEAR_FACE of X0's face."""
    lines = [
        "| seed | inside X0: violating / fresh starts | in the shell: violating / starts | "
        "on X0's faces: violating / starts | faces' rate / inside rate | located violating "
        f"starts within {NEAR_FACE} of X0's face (either side) |",
        "|---:|---:|---:|---:|---:|---:|",
    ]

    def row(name: str, group: Sequence[Landscape]) -> str:
        k, n = sum(x.violations for x in group), sum(x.samples for x in group)
        ks, ns = sum(x.shell_violations for x in group), sum(x.shell_samples for x in group)
        kf, nf = sum(x.face_violations for x in group), sum(x.faces for x in group)
        near, located = sum(int(x.near_face.sum()) for x in group), sum(len(x.rho) for x in group)
        ratio = f"{(kf / nf) / (k / n):.0f}x" if k else "-"
        return (
            f"| {name} | {k} / {n:,} | {ks} / {ns:,} | {kf} / {nf:,} | {ratio} | "
            f"{near} / {located} |"
        )

    lines += [row(str(land.seed), [land]) for land in landscapes]
    lines.append(row("all", landscapes))
    return "\n".join(lines)


def where(landscapes: Sequence[Landscape]) -> str:
    """Where the located violating starts lie, per network and pooled."""
    lines = [
        f"| seed | inside X0: located | within {NEAR_FACE} of its face | median distance to "
        f"its face | in the shell: located | within {NEAR_FACE} past X0's face | median "
        "distance past X0's face | least distance to the inflated X0's face |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def row(name: str, group: Sequence[Landscape]) -> str:
        face = np.concatenate([x.face_distance for x in group])
        outer = np.concatenate([x.outer_distance for x in group])
        shell = np.concatenate([x.in_shell for x in group])
        inside, past = face[~shell], -face[shell]
        return (
            f"| {name} | {len(inside)} | {int((inside <= NEAR_FACE).sum())} | "
            + (f"{np.median(inside):.4f}" if len(inside) else "-")
            + f" | {len(past)} | {int((past <= NEAR_FACE).sum())} | "
            + (f"{np.median(past):.4f} | {outer[shell].min():.4f}" if len(past) else "- | -")
            + " |"
        )

    lines += [row(str(land.seed), [land]) for land in landscapes]
    lines.append(row("all", landscapes))
    return "\n".join(lines)


def summary(name: str, landscapes: Sequence[Landscape]) -> str:
    """How many violations lie inside X0, at its face, and in the shell, for one arm."""
    inside = sum(x.violations for x in landscapes)
    n = sum(x.samples for x in landscapes)
    shell = sum(x.shell_violations for x in landscapes)
    ns = sum(x.shell_samples for x in landscapes)
    at_face = [sum(int((x.near_face & (x.in_shell == s)).sum()) for x in landscapes)
               for s in (False, True)]  # fmt: skip
    located = [sum(int((x.in_shell == s).sum()) for x in landscapes) for s in (False, True)]
    return (
        f"{name}: {inside} violations of the {n:,} fresh starts lie inside X0, "
        f"{at_face[0]} of the {located[0]} located within {NEAR_FACE} of its face; "
        f"{shell} of the {ns:,} starts of the shell violate, {at_face[1]} of the "
        f"{located[1]} located within {NEAR_FACE} past X0's face."
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--output-dir", type=Path, required=True, help="bench_seeds' runs of the defaults"
    )
    parser.add_argument(
        "--baseline", type=Path, help="bench_seeds' --baseline: runs of other settings, a 2nd arm"
    )
    parser.add_argument(
        "--baseline-flags", default="", help="the trainer flags of the baseline's runs"
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=SEEDS)
    parser.add_argument(
        "--samples", type=int,
        help=f"bench_seeds' fresh uniform starts per network (default {FRESH_SAMPLES:,})",
    )  # fmt: skip
    parser.add_argument(
        "--shell", type=int,
        help=f"bench_seeds' starts of the shell per network (default min(N, {SHELL_SAMPLES:,}))",
    )  # fmt: skip
    parser.add_argument(
        "--faces", type=int, help=f"starts on X0's faces per network (default {FACES:,})"
    )
    parser.add_argument(
        "--quick", action="store_true", help="tiny runs, small samples, no BENCHMARKS.md"
    )
    args = parser.parse_args(argv)
    samples = args.samples or (QUICK_SAMPLES if args.quick else FRESH_SAMPLES)
    shell_samples = args.shell or min(samples, SHELL_SAMPLES)
    faces = args.faces or (QUICK_FACES if args.quick else FACES)
    quick = QUICK_TRAINER_FLAGS if args.quick else []
    arms = [(f"The defaults (runs in {args.output_dir})", args.output_dir, list(quick))]
    if args.baseline:
        arms.append((
            f'The runs of "{args.baseline_flags}" (in {args.baseline})', args.baseline,
            [*quick, *shlex.split(args.baseline_flags)],
        ))  # fmt: skip
    measured: list[tuple[str, list[Landscape]]] = []
    for name, output, flags in arms:
        landscapes = []
        for seed in args.seeds:
            run_dir = finished_run(output, seed, flags)
            if run_dir is None:
                print(f"seed {seed} with {flags} into {output}", flush=True)
                run_dir, _, _ = run_trainer([*flags, "--seed", str(seed)], output)
            landscapes.append(measure(run_dir, seed, samples, shell_samples, faces))
            print(f"{name}: {rates(landscapes[-1:]).splitlines()[2]}", flush=True)  # its row
        measured.append((name, landscapes))
    first = measured[0][1][0]
    d = first.located.shape[1]
    band = 1.0 - (1.0 - 2 * NEAR_FACE) ** d
    body = (
        f"The final networks of seeds {', '.join(map(str, args.seeds))} (bench_seeds' runs), "
        f"X0 scaled to [0, 1]^{d} as the falsifier searches it. Inside X0: bench_seeds' "
        f"{samples:,} fresh uniform starts (seed {FRESH_SEED}); the shell: its "
        f"{shell_samples:,} starts between X0 and X0 inflated by {first.margin:g} of each free "
        f"side (seed {SHELL_SEED}). Located: the violating starts those verdicts keep (at most "
        f"{KEPT_VIOLATIONS:,} each). A band within {NEAR_FACE} of X0's faces holds {band:.1%} "
        f"of X0.\n\n" + " ".join(summary(name, lands) for name, lands in measured)
    )
    for name, landscapes in measured:
        body += (
            f"\n\n{name}, violations inside X0, in the shell and on X0's faces:\n\n"
            f"{rates(landscapes)}\n\nWhere the located violating starts lie:\n\n"
            f"{where(landscapes)}\n\nThe {DESCRIBED} lowest-rho violating starts of each "
            f"network and set, and {AROUND} Gaussian starts around each at each scale (clipped "
            f"to X0 for a start in it, to the inflated X0 for one in the shell):\n\n"
            f"{table(landscapes)}"
        )
    print(body)
    if args.quick:
        return
    write_section(
        "Landscape of rare violations",
        body,
        f"python -m benchmarks.bench_landscape --output-dir {args.output_dir}"
        + (
            f' --baseline {args.baseline} --baseline-flags "{args.baseline_flags}"'
            if args.baseline
            else ""
        )
        + (f" --seeds {' '.join(map(str, args.seeds))}" if args.seeds != SEEDS else "")
        + (f" --samples {args.samples}" if args.samples else "")
        + (f" --shell {args.shell}" if args.shell else "")
        + (f" --faces {args.faces}" if args.faces else ""),
    )


if __name__ == "__main__":
    main()
