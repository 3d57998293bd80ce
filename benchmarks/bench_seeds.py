"""How reliably the main job succeeds: the default run on several seeds, each judged afresh.

Run: ``python -m benchmarks.bench_seeds [--seeds 0 1 2 3 4] [--quick] [--output-dir DIR]
[--trainer-flags FLAGS] [--baseline DIR [--baseline-flags FLAGS]] [--fresh N]``; writes the
"Reliability across seeds" section of BENCHMARKS.md (on the defaults only). Each seed runs
``python -m trainers.cegil_dagger --seed S`` as a user runs it (a subprocess, defaults
otherwise); its final policy is then judged on ``FRESH_SAMPLES`` uniform starts of X0 drawn
with ``FRESH_SEED``, a set that neither the run's falsifier, its validation nor its
certificate used, beside the run's own certificate from
``report.json`` (and how many looks the run's certificate took), and on ``SHELL_SAMPLES``
starts of the shell between X0 and X0 inflated by the problem's default margin (seed
``SHELL_SEED``): where networks trained on X0 alone kept violating regions whose edges
reach into X0. With ``--output-dir``, a seed whose run there went to the end is judged, not
run again. A second table gives each run's work and its cost (:mod:`benchmarks.work`).

The table counts, per run, the iterations whose counter-examples the falsifier missed (found
by the validation, or by the final search), and gives what the final search of the final
network found.

The margin's measurement (issue 45): ``--seeds 0 1 2 3 4 5 6 7 8 9 --output-dir B --baseline A
--baseline-flags "--margin 0"``: the defaults against the loop on X0 alone, on the same
fresh starts and the same shell.

To try a lever: ``--trainer-flags "--neigh-budget 256" --output-dir B --baseline A``, where
``A`` holds the defaults' runs of the same seeds (an earlier ``--output-dir``); the two sets'
work is then priced at the unit costs of both together, and their ratio printed. The
defaults against an old setting: ``--output-dir B --baseline A --baseline-flags FLAGS``; the
comparison then goes to BENCHMARKS.md too. A seed missing from ``A`` (with the baseline's
flags) is run there first, so the one command rebuilds both sets on a clean machine.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from benchmarks import work
from benchmarks.common import (
    QUICK_TRAINER_FLAGS,
    iterations_wall,
    learner_layers,
    load_note,
    run_trainer,
    shell_starts,
    write_section,
)
from cegil_gym.problems import Problem, make_problem, margin_label
from trainers.cegil_dagger import EXIT_CODES, config_from_flags
from trainers.certificate import Certificate, certify, judge, worst_violators
from trainers.config import Config, flat_settings
from trainers.evaluate import load_controller
from trainers.run import NO_COUNTER_EXAMPLE
from trainers.storage import write_json

FRESH_SEED = 20261215
"""Seed of the judging starts: not the held-out certificate's (12345), nor a run's streams."""
SHELL_SEED = 20261225
"""Seed of the shell's starts (X0 inflated by the problem's default margin, minus X0)."""
SHELL_SAMPLES = 100_000
"""Starts of the shell that judge each final network, the same for every arm."""
COST_GOAL = 1.5
"""The margin's goal: these runs' modelled cost at most this many times the baseline's."""
FRESH_SAMPLES = 1_000_000
"""Fresh uniform starts that judge each final network: ten times the certificate's, to see
violating sets of ~1e-5 of X0 that a clean certificate of 100,000 can miss."""
BEFORE = {"final_search": 0}
"""Settings added since some runs were made, at the value that does what the code did before
they existed."""


def finished_run(output: Path, seed: int, flags: Sequence[str] = ()) -> Path | None:
    """A run of ``seed`` in ``output`` that went to the end (it has its certificate) with the
    settings that ``flags`` give, if any: an interrupted benchmark goes on from the seeds it has
    not finished, and a folder holding runs of other settings (a lever's) gives none of them.
    A setting added since a run was made is read at its :data:`BEFORE` value if it has one,
    else at its default: what the code did before the setting existed."""
    config = config_from_flags([*flags, "--seed", str(seed)])
    wanted = _results_settings(config.flat())
    defaults = Config().flat()
    for run_dir in sorted(output.glob(f"*__cegil__{seed}__*")):
        path = run_dir / "report.json"
        report = json.loads(path.read_text()) if path.exists() else {}
        if not report.get("certificate"):
            continue
        if _results_settings({**defaults, **BEFORE, **flat_settings(report["config"])}) == wanted:
            return run_dir
    return None


def _results_settings(config: Mapping[str, Any]) -> dict[str, Any]:
    """A run's settings (``report.json``'s ``config``) as JSON gives them back, without those
    that leave its results and costs as they are (where it is written, its progress bars),
    and with ``hidden`` as the layers the learner got (``paper`` and, for ``imitation``, no
    ``hidden`` are the paper's network)."""
    ignored = ("output_dir", "progress")
    settings = {k: v for k, v in config.items() if k not in ignored}
    return json.loads(json.dumps({**settings, "hidden": learner_layers(config)}))


def judge_run(run_dir: Path, samples: int, code: int | None = None) -> dict[str, Any]:
    """One row: the run's status and cost, its certificate, and the fresh starts' verdict.

    The wall time is :func:`~benchmarks.common.iterations_wall`, for a seed run here as for
    one found finished.

    :param code: the trainer's exit code; None (a run found finished): the one its final
        status maps to.
    """
    report = json.loads((run_dir / "report.json").read_text())
    rows, config = report["iterations"], flat_settings(report["config"])
    torch.set_num_threads(config["torch_threads"])
    problem = run_problem(config)
    fresh = fresh_verdict(run_dir, problem, samples)
    return {
        "seed": config["seed"],
        "status": rows[-1]["status"],
        "code": EXIT_CODES[rows[-1]["status"]] if code is None else code,
        "iterations": rows[-1]["iteration"],
        "solves": sum(r["expert_solves"] for r in rows),
        "wall": iterations_wall(rows),
        "fresh": fresh,
        "shell": shell_verdict(run_dir, problem, min(samples, SHELL_SAMPLES)),
        "looks": len(report.get("certificate_looks", [])) or int(bool(report.get("certificate"))),
        "missed": missed_by_the_falsifier(rows),
        "final_search": final_search(rows),
        "certificate": report.get("certificate"),
        "report_iterations": rows,
    }


def run_problem(config: Mapping[str, Any]) -> Problem:
    """The problem a run trained on, from its report.json ``config``; runs made before the
    problem API name the env and its dynamics instead."""
    problem_id = config.get("problem", config.get("env_id"))
    kwargs = config.get("problem_kwargs", {"dynamics": config.get("dynamics", "differential")})
    return make_problem(problem_id, **kwargs)


def fresh_verdict(run_dir: Path, problem: Problem, samples: int) -> Certificate:
    """The final network's verdict on ``samples`` fresh starts (seed :data:`FRESH_SEED`):
    the deployed controller (its judging form), as the run's certificate judged it. Kept in
    the run directory, so that a benchmark stopped part way does not judge again (a million
    starts take minutes)."""
    path = run_dir / f"fresh_{FRESH_SEED}_{samples}.json"
    if path.exists():
        return Certificate(**json.loads(path.read_text()))
    fresh, _ = certify(load_controller(run_dir / "policy.pt"), problem, samples, seed=FRESH_SEED)
    write_json(path, fresh.to_dict())
    return fresh


def default_margin(problem: Problem) -> float:
    """The margin the problem's settings give its runs, whose shell judges every arm; 0.05
    for a problem that sets none (so that its shell is still looked at)."""
    return problem.settings.get("margin", 0.05)


def shell_verdict(run_dir: Path, problem: Problem, samples: int) -> Certificate:
    """The final network's verdict on ``samples`` starts of the shell between X0 and X0
    inflated by :func:`default_margin` (:func:`~benchmarks.common.shell_starts`, seed
    :data:`SHELL_SEED`): where the violations of networks trained on X0 alone came from.
    Kept in the run directory, like :func:`fresh_verdict`."""
    margin = default_margin(problem)
    path = run_dir / f"shell_{SHELL_SEED}_{margin:g}_{samples}.json"
    if path.exists():
        return Certificate(**json.loads(path.read_text()))
    starts = shell_starts(problem, margin, samples, SHELL_SEED)
    rho = judge(load_controller(run_dir / "policy.pt"), problem, starts).robustness
    verdict = Certificate.from_robustness(
        rho, 0.95, SHELL_SEED, violating_starts=worst_violators(starts, rho),
        drawn_from=f"the shell of {margin_label(margin)}",
    )  # fmt: skip
    write_json(path, verdict.to_dict())
    return verdict


def missed_by_the_falsifier(rows: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """The iterations whose counter-examples the falsifier missed: found by the validation
    (which runs only when the falsifier found nothing), and found by the final search."""
    return {
        "validation": sum(bool(r.get("validation_violations")) for r in rows),
        "final search": sum(bool(r.get("final_search_counter_examples")) for r in rows),
    }


def final_search(rows: Sequence[Mapping[str, Any]]) -> str:
    """What the final search of the run's last iteration found, "-" if it had none."""
    last = rows[-1]
    if not last.get("final_search_simulations"):
        return "-"
    rho = last["final_search_min_robustness"]
    return (
        f"{last['final_search_counter_examples']} of {last['final_search_simulations']:,} "
        f"({rho:+.3f})"
    )


def table(rows: Sequence[dict[str, Any]]) -> str:
    samples = rows[0]["fresh"].samples
    lines = [
        "| seed | final status | exit | iterations | missed by the falsifier: found by the "
        "validation / final search | expert solves | wall of the iterations | final search "
        "of the final network: cex (min rho) | violations, "
        f"{samples:,} fresh starts (min rho) | violations, {rows[0]['shell'].samples:,} "
        "starts of the shell (min rho) | certificate: looks; violations, bound |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        cert = r["certificate"]
        certified = (
            "-"
            if cert is None
            else f"{r['looks']}; {cert['violations']} of {cert['samples']:,}, "
            f"{cert['upper_bound']:.1e} ({100 * cert['confidence']:.4g}%)"
        )
        missed = r["missed"]
        lines.append(
            f"| {r['seed']} | {r['status']} | {r['code']} | {r['iterations']} | "
            f"{missed['validation']} / {missed['final search']} | "
            f"{r['solves']:,} | {r['wall'] / 60:.1f} min | {r['final_search']} | "
            f"{r['fresh'].violations} ({r['fresh'].rho_min:+.3f}) | "
            f"{r['shell'].violations} ({r['shell'].rho_min:+.3f}) | {certified} |"
        )
    total = [sum(r["missed"][k] for r in rows) for k in ("validation", "final search")]
    fresh, shell = (sum(r[k].violations for r in rows) for k in ("fresh", "shell"))
    lines.append(f"| all | | | | {total[0]} / {total[1]} | | | | {fresh} | {shell} | |")
    return "\n".join(lines)


def work_table(rows: Sequence[dict[str, Any]], costs: dict[str, float]) -> str:
    """Each run's work per phase, its cost at ``costs`` and its wall time (both in s)."""
    lines = [
        "| seed | iterations | expert solves | sample-epochs | validation starts | "
        "falsifier simulations | final-search simulations | networks judged | modelled s | "
        "wall of the iterations s |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        w = work.run_work(r["report_iterations"])
        lines.append(
            f"| {r['seed']} | {r['iterations']} | {w['expert']:,} | {w['training']:,} | "
            f"{w['validation']:,} | {w['falsification']:,} | {w['final search']:,} | "
            f"{w['judging']} | "
            f"{work.modelled_seconds(w, costs):.0f} | {r['wall']:.0f} |"
        )
    return "\n".join(lines)


def baseline_runs(
    baseline: Path, seeds: Sequence[int], flags: Sequence[str], samples: int
) -> dict[int, dict[str, Any]]:
    """The row (:func:`judge_run`, on ``samples`` fresh starts) of each seed's finished run with
    ``flags`` in ``baseline``; a seed without one is run there first, so that one command
    rebuilds both sets."""
    runs = {}
    for seed in seeds:
        run_dir = finished_run(baseline, seed, flags)
        if run_dir is None:
            print(f"baseline: seed {seed} with {list(flags)} into {baseline}", flush=True)
            run_dir, _, _ = run_trainer([*flags, "--seed", str(seed)], baseline)
        runs[seed] = judge_run(run_dir, samples)
    return runs


def comparison(rows: Sequence[dict[str, Any]], baseline: dict[int, dict[str, Any]]) -> str:
    """The runs against the baseline's of the same seeds, both priced at the unit costs of all
    of them: per seed and in total, iterations, the iterations the falsifier missed, the
    final network's violations of the fresh starts, modelled seconds and their ratio."""
    costs = work.unit_costs(r["report_iterations"] for r in [*baseline.values(), *rows])
    lines = [
        "| seed | iterations, baseline / these | expert solves, baseline / these | "
        "certificate looks, baseline / these | missed by the falsifier (found by the "
        f"validation), baseline / these | violations of the {rows[0]['fresh'].samples:,} fresh "
        f"starts, baseline / these | violations of the {rows[0]['shell'].samples:,} starts of "
        "the shell, baseline / these | modelled s, baseline | modelled s, these "
        "| these / baseline |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    totals, missed, fresh, shell = [0.0, 0.0], [0, 0], [0, 0], [0, 0]
    for r in rows:
        pair = (baseline[r["seed"]], r)
        seconds = [
            work.modelled_seconds(work.run_work(x["report_iterations"]), costs) for x in pair
        ]
        totals = [t + s for t, s in zip(totals, seconds, strict=True)]
        misses = [x["missed"]["validation"] for x in pair]
        missed = [m + n for m, n in zip(missed, misses, strict=True)]
        violations = [x["fresh"].violations for x in pair]
        fresh = [m + n for m, n in zip(fresh, violations, strict=True)]
        outside = [x["shell"].violations for x in pair]
        shell = [m + n for m, n in zip(shell, outside, strict=True)]
        lines.append(
            f"| {r['seed']} | {pair[0]['iterations']} / {r['iterations']} | "
            f"{pair[0]['solves']:,} / {r['solves']:,} | {pair[0]['looks']} / {r['looks']} | "
            f"{misses[0]} / {misses[1]} | {violations[0]} / {violations[1]} | "
            f"{outside[0]} / {outside[1]} | {seconds[0]:.0f} | "
            f"{seconds[1]:.0f} | {seconds[1] / seconds[0]:.3f} |"
        )
    lines.append(
        f"| all | - | - | - | {missed[0]} / {missed[1]} | {fresh[0]} / {fresh[1]} | "
        f"{shell[0]} / {shell[1]} | {totals[0]:.0f} | "
        f"{totals[1]:.0f} | {totals[1] / totals[0]:.3f} |"
    )
    ratio = totals[1] / totals[0]
    goal = (
        f"Goal (issue 45): 0 violations in these runs' {len(rows) * rows[0]['fresh'].samples:,} "
        f"fresh starts of X0 at <= {COST_GOAL:g}x the baseline's modelled cost: "
        f"{'met' if fresh[1] == 0 and ratio <= COST_GOAL else 'not met'} ({fresh[1]} "
        f"violations against the baseline's {fresh[0]}, {ratio:.3f}x the cost)."
    )
    return (
        "\n".join(lines) + f"\n\nUnit costs over both sets: {work.describe_costs(costs)}.\n\n{goal}"
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--quick", action="store_true", help="tiny runs, no BENCHMARKS.md")
    parser.add_argument("--output-dir", type=Path, help="keep the runs here (default: discard)")
    parser.add_argument(
        "--trainer-flags", default="", help="more trainer flags for every seed (a lever to try)"
    )
    parser.add_argument(
        "--baseline", type=Path, help="an --output-dir holding runs of the same seeds to compare"
    )
    parser.add_argument(
        "--baseline-flags", default="", help="the trainer flags of the baseline's runs"
    )
    parser.add_argument(
        "--fresh", type=int, default=FRESH_SAMPLES, help="fresh uniform starts per final network"
    )
    parser.add_argument(
        "--problem", default=Config.problem,
        help="the registered problem whose main job runs (its own section for another)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    defaults = [*(QUICK_TRAINER_FLAGS if args.quick else []), "--problem", args.problem]
    extra = shlex.split(args.trainer_flags)
    baseline_flags = [*defaults, *shlex.split(args.baseline_flags)]
    flags = [*defaults, *extra]
    samples = 64 if args.quick else args.fresh
    baseline = (
        baseline_runs(args.baseline, args.seeds, baseline_flags, samples) if args.baseline else None
    )
    load_before = os.getloadavg()[0]
    rows = []
    with contextlib.ExitStack() as stack:
        output = args.output_dir or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        for seed in args.seeds:
            run_dir, code = finished_run(output, seed, flags), None
            if run_dir is None:
                run_dir, code, _ = run_trainer([*flags, "--seed", str(seed)], output)
            rows.append(judge_run(run_dir, samples, code))
            print(table(rows[-1:]).splitlines()[2], flush=True)  # its row, under the header
    costs = work.unit_costs(r["report_iterations"] for r in rows)
    work_body = (
        f"{work_table(rows, costs)}\n\nUnit costs, pooled over these runs' iterations: "
        f"{work.describe_costs(costs)}."
    )
    body = (
        f"{table(rows)}\n\nThe work of each run, and its cost at these runs' unit costs "
        f"(modelled s; `benchmarks/work.py`):\n\n{work_body}"
    )
    if baseline is not None:
        body += (
            f'\n\nAgainst the runs of `--trainer-flags "{args.baseline_flags}"` in '
            f"{args.baseline}, the same seeds:\n\n{comparison(rows, baseline)}"
        )
    print(body)
    succeeded = sum(
        r["code"] == EXIT_CODES[NO_COUNTER_EXAMPLE] and r["fresh"].violations == 0 for r in rows
    )
    summary = (
        f'{succeeded} of {len(rows)} seeds ended "{NO_COUNTER_EXAMPLE}" with no violation on '
        f"the {samples:,} fresh starts (seed {FRESH_SEED}, uniform in X0, used by no run)."
    )
    print(summary)
    if not args.quick and not extra:
        write_section(
            "Reliability across seeds"
            + ("" if args.problem == Config.problem else f" ({args.problem})"),
            f"The default main job of {args.problem} on each seed. {summary} The certificate "
            "is the run's own last look, on its held-out starts (seed 12345 for a run's first "
            "look, 12346 for its second, ...), written by the trainer to report.json. Wall: "
            "the sum of the run's iterations (report.json), without the start-up and the final "
            'certificate ("Main job" has those). '
            f"{load_note(load_before)}.\n\n{body}",
            "python -m benchmarks.bench_seeds"
            + ("" if args.problem == Config.problem else f" --problem {args.problem}")
            + (
                f" --seeds {' '.join(map(str, args.seeds))}"
                if args.seeds != [0, 1, 2, 3, 4]
                else ""
            )
            + (f" --output-dir {args.output_dir}" if args.output_dir else "")
            + (f" --fresh {args.fresh}" if args.fresh != FRESH_SAMPLES else "")
            + (
                f' --baseline {args.baseline} --baseline-flags "{args.baseline_flags}"'
                if args.baseline
                else ""
            ),
        )


if __name__ == "__main__":
    main()
