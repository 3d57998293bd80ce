"""CEGIL vs classic DAgger vs behaviour cloning at equal expert cost.

Run: ``python -m benchmarks.bench_learning [--quick]``; writes the "Learning" section of
BENCHMARKS.md and keeps the runs in ``runs/bench_learning`` (``--output``), while ``--quick``
trains in a temporary folder that it removes. CEGIL runs first on its default settings; its
expert solves S set the budget of the others:

* behaviour cloning: one iteration (the epsilon-net traces of the expert, filtered, trained
  once) on an epsilon-net fine enough to cost about S solves;
* DAgger: ``--algorithm dagger`` with ``dagger_rollouts`` labelled learner rollouts per
  iteration and as many iterations as S allows.

Each final policy is judged the same way: violations of Phi(p_bar) out of 10,000 uniform
starts of X0 (the trainer's held-out certificate set), minimum robustness, sigma against the
expert, wall time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

from benchmarks.common import QUICK_TRAINER_FLAGS, iterations_wall, load_note, write_section
from cegil_gym.executors import JoblibExecutor
from cegil_gym.problems import make_problem
from cegil_gym.rollout import Policy
from trainers import cegil_dagger
from trainers.certificate import certify
from trainers.config import Config
from trainers.grid import get_init_samples
from trainers.policies import load_policy

STEPS = 38
OUTPUT = Path("runs/bench_learning")
"""Where the full benchmark keeps its runs, one ``tmp*`` folder per training."""


def train(flags: Sequence[str], output: Path) -> Path:
    """Run the trainer with ``flags`` into a fresh folder; its run directory."""
    folder = Path(tempfile.mkdtemp(dir=output))
    cegil_dagger.main([*flags, "--output-dir", str(folder), "--no-progress"])
    (directory,) = folder.iterdir()
    return directory


def expert_solves(directory: Path) -> int:
    rows = json.loads((directory / "report.json").read_text())["iterations"]
    return sum(r["expert_solves"] for r in rows)


def bc_eps(solves: int, config: Config, per_trace: float) -> float:
    """The largest epsilon (to 5%) whose epsilon-net of X0 costs at least ``solves`` solves, at
    ``per_trace`` solves a trace (CEGIL's first iteration's: traces end once settled)."""
    x0 = make_problem(config.problem, **config.problem_kwargs).x0
    eps = float((x0.high - x0.low).max())
    while len(get_init_samples(x0, eps)) * per_trace < solves:
        eps *= 0.95
    return eps


def behaviour_cloning(
    flags: Sequence[str], output: Path, budget: int, config: Config, per_trace: float
) -> tuple[float, Path]:
    """One iteration of CEGIL's trainer on an epsilon-net that costs at least ``budget``
    solves: sized at ``per_trace``, then shrunk by 5% while a run falls short (a finer net's
    traces may settle sooner); its eps and run directory."""
    eps = bc_eps(budget, config, per_trace)
    while True:
        directory = train([*flags, "--k-max", "1", "--eps", f"{eps:.4f}"], output)
        if expert_solves(directory) >= budget:
            return eps, directory
        shutil.rmtree(directory.parent)
        eps *= 0.95


def wall_time(directory: Path) -> float:
    """A finished run's wall time (:func:`benchmarks.common.iterations_wall`)."""
    return iterations_wall(json.loads((directory / "report.json").read_text())["iterations"])


def judge_policy(policy: Policy, samples: int) -> dict[str, float]:
    """Violations and min robustness of ``policy`` from ``samples`` held-out uniform starts of
    X0 (the trainer's certificate set, seed ``HELD_OUT_SEED``): the same starts for every
    learner."""
    certificate, _ = certify(
        policy, make_problem("FlyingRobot-v0"), samples, executor=JoblibExecutor(2)
    )
    return {
        "violations": certificate.violations,
        "starts": certificate.samples,
        "min_rho": certificate.rho_min,
    }


def judge(directory: Path, samples: int) -> dict[str, float]:
    """Violations, min robustness and sigma of the run's final policy."""
    rows = json.loads((directory / "report.json").read_text())["iterations"]
    sigma = next((r["sigma"] for r in reversed(rows) if r.get("sigma") is not None), math.nan)
    return {
        **judge_policy(load_policy(directory / "policy.pt"), samples),
        "sigma": sigma,
        "status": rows[-1]["status"],
        "iterations": len(rows),
    }


def run(
    flags: Sequence[str], samples: int, output: Path, cegil_run: Path | None = None
) -> list[tuple[str, dict]]:
    """The three learners at CEGIL's expert cost; one row each.

    :param cegil_run: a finished CEGIL run to compare with instead of training one.
    """
    cegil_dir = train(flags, output) if cegil_run is None else cegil_run
    budget = expert_solves(cegil_dir)
    report = json.loads((cegil_dir / "report.json").read_text())
    config = Config.from_settings(report["config"])
    x0 = make_problem(config.problem, **config.problem_kwargs).x0
    first = report["iterations"][0]["expert_solves"]
    per_trace = first / len(get_init_samples(x0, config.eps))
    bc, bc_dir = behaviour_cloning(flags, output, budget, config, per_trace)
    rollouts = config.neigh_budget
    k_max = 1 + max(1, math.ceil((budget - first) / (rollouts * STEPS)))
    dagger_dir = train(
        [*flags, "--algorithm", "dagger", "--dagger-rollouts", str(rollouts),
         "--k-max", str(k_max)],
        output,
    )  # fmt: skip
    rows = []
    for name, setting, directory in (
        ("CEGIL", "defaults", cegil_dir),
        ("behaviour cloning", f"eps {bc:.3f}, one iteration", bc_dir),
        ("DAgger", f"{rollouts} learner rollouts / iteration, beta = "
                   f"{config.dagger_beta}^(k-1)", dagger_dir),
    ):  # fmt: skip
        rows.append((name, row(directory, samples, setting)))
    return rows


def row(directory: Path, samples: int, setting: str) -> dict:
    """A finished run's row of :func:`table`: its judgement, expert solves, wall time and
    how the learner was set up."""
    return {**judge(directory, samples), "solves": expert_solves(directory),
            "wall": wall_time(directory), "setting": setting}  # fmt: skip


def table(rows: list[tuple[str, dict]]) -> str:
    lines = [
        "| learner | setting | expert solves | / CEGIL's | iterations | final status | violations "
        "| min rho | sigma | wall s |",
        "|---|---|---:|---:|---:|---|---:|---:|---:|---:|",
    ]
    reference = rows[0][1]["solves"]
    for name, r in rows:
        lines.append(
            f"| {name} | {r['setting']} | {r['solves']:,} | {r['solves'] / reference:.2f}x | "
            f"{r['iterations']} | {r['status']} | "
            f"{r['violations']} / {r['starts']:,} | {r['min_rho']:+.3f} | {r['sigma']:.3f} | "
            f"{r['wall']:.0f} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="tiny runs, no BENCHMARKS.md")
    parser.add_argument(
        "--output",
        type=Path,
        help=f"keep the runs here (default: {OUTPUT}; with --quick a temporary folder, removed)",
    )
    parser.add_argument("--cegil-run", type=Path, help="reuse this finished CEGIL run")
    args = parser.parse_args(argv)
    flags = QUICK_TRAINER_FLAGS if args.quick else []
    load_before = os.getloadavg()[0]
    with contextlib.ExitStack() as stack:
        output = args.output or (
            Path(stack.enter_context(tempfile.TemporaryDirectory())) if args.quick else OUTPUT
        )
        output.mkdir(parents=True, exist_ok=True)
        rows = run(flags, 200 if args.quick else 100_000, output, args.cegil_run)
    print(table(rows))
    if not args.quick:
        write_section(
            "Learning",
            "CEGIL on its defaults; behaviour cloning and DAgger given at least the same "
            "number of expert solves (behaviour cloning's epsilon-net shrinks in 5% steps "
            "until it costs CEGIL's solves; DAgger labels learner rollouts, without the grid "
            "filter, with the same warm-started network, and stops at CEGIL's solves). "
            "Violations of Phi(p_bar) out of 100,000 held-out uniform starts of X0 (seed 12345, "
            "the trainer's certificate set); sigma against the expert on the held-out judging "
            "starts (`trainers.judging.judging_starts`, the same for every learner); wall: the "
            "sum of each run's iterations, for every learner. "
            f"{load_note(load_before)}. The imitation library's DAgger: the next section."
            "\n\n" + table(rows),
            "python -m benchmarks.bench_learning"
            + ("" if args.cegil_run is None else f" --cegil-run {args.cegil_run}"),
        )


if __name__ == "__main__":
    main()
