"""The learner's inference paths in the batched closed loops that judge it, side by side.

Run: ``python -m benchmarks.bench_inference [--problems ID ...] [--runs DIR ...] [--quick]``;
writes the "Inference paths" section of BENCHMARKS.md (not with ``--quick``). For each
problem, its default learner (a finished run of the default main job, seed 0: ``--runs``, else
one is trained here) is simulated from one judging batch (``certificate.BATCH_SIZE`` held-out
starts of X0) exactly as the validation, the certificate and ``trainers.evaluate`` simulate it
(``certificate.judge`` of one batch, in this process: the vector env, rho of each trace), with
the network behind each path in turn: ONNX Runtime float32 on one intra-op thread (the
trainers' path, ``judging_form``) and on all usable ones, the NumPy export (float32, OpenBLAS,
the trainers' path before 2026-12-24) and torch float32, each on 1 and on all usable threads,
and torch float64 (the accuracy reference). The section names the kernels NumPy's OpenBLAS
chose on this host (its ``threadpoolctl`` architecture). Each path's rho are compared with
float64's: the largest difference and the verdicts that differ. The table also gives the
network's own share of a loop (its forward calls, timed alone on the loop's observations).

Then the early stop of a trace whose verdict is decided (a violated ``always``): the run's
own report bounds what it could save. Only a count of verdicts could use it: the
validation's violating traces are the counter-examples that fixAndMerge reads whole, the
certificate reports rho's minimum and quantiles, and the falsifier ranks starts by rho.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import threadpool_info, threadpool_limits

from benchmarks.common import (
    QUICK_TRAINER_FLAGS,
    layers_label,
    learner_layers,
    load_note,
    median_time,
    run_trainer,
    write_section,
)
from cegil_gym.deploy import ExportedPolicy
from cegil_gym.problems import Problem, make_problem
from trainers import load_policy
from trainers.certificate import BATCH_SIZE, HELD_OUT_SEED, judge, uniform_starts
from trainers.config import flat_settings
from trainers.environment import usable_cores
from trainers.policies import act, deployed_action, judging_form, network_of

PROBLEMS = ("FlyingRobot-v0", "AdaptiveCruise-v0")
REFERENCE = "torch float64"
"""The path whose rho the others are compared with."""


def paths(policy: torch.nn.Module, threads: int) -> list[tuple[str, ExportedPolicy, int]]:
    """Each inference path of ``policy`` as a policy the rollout takes, and its threads (of
    OpenBLAS, torch or ONNX Runtime: one in each of the trainer's worker processes, all
    usable cores in its own)."""
    network = network_of(policy)
    double = copy.deepcopy(policy).double()

    def torch_float64(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return deployed_action(double, torch.as_tensor(obs, dtype=torch.float64)).numpy()

    def torch_float32(obs: np.ndarray) -> np.ndarray:
        return act(policy, obs)

    onnx = network.to_onnx()
    counts = sorted({1, threads} - {1})
    return [
        ("ONNX Runtime float32 (judging_form, the trainers'), 1 thread", judging_form(policy), 1),
        *((f"ONNX Runtime float32, {n} threads", ExportedPolicy.from_onnx(onnx, threads=n), n)
          for n in counts),
        *((f"NumPy float32 (the NumPy export), {n} thread(s)",
           ExportedPolicy.from_network(network), n) for n in (1, *counts)),
        *((f"torch float32, {n} thread(s)", ExportedPolicy(torch_float32, network.obs_dim,
          "torch"), n) for n in (1, *counts)),
        (REFERENCE, ExportedPolicy(torch_float64, network.obs_dim, REFERENCE), 1),
    ]  # fmt: skip


@contextlib.contextmanager
def limited(threads: int) -> Iterator[None]:
    """OpenBLAS's (NumPy's) and torch's threads held to ``threads`` for a path's timing."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with threadpool_limits(limits=threads):
            yield
    finally:
        torch.set_num_threads(previous)


def recorded(
    policy: ExportedPolicy, problem: Problem, starts: np.ndarray
) -> tuple[list[np.ndarray], np.ndarray]:
    """The observation batches one closed-loop batch feeds ``policy``, step by step, and the
    rho of its traces."""
    seen: list[np.ndarray] = []

    def forward(obs: np.ndarray) -> np.ndarray:
        seen.append(np.array(obs, dtype=np.float32))
        return policy.forward(obs)

    recorder = ExportedPolicy(forward, policy.obs_dim, "recorder")
    return seen, judge(recorder, problem, starts).robustness


def measure(
    problem: Problem, policy: torch.nn.Module, samples: int, repeats: int, threads: int
) -> list[dict]:
    """Per path: wall of one judging batch of ``samples`` starts, of its forward calls alone,
    and rho's agreement."""
    starts = uniform_starts(problem.x0, samples, np.random.default_rng(HELD_OUT_SEED))
    found = paths(policy, threads)
    observations, rho_reference = recorded(found[-1][1], problem, starts)
    rows = []
    for name, path, path_threads in found:
        with limited(path_threads):
            loop = median_time(lambda p=path: judge(p, problem, starts), repeats)
            forward = median_time(lambda p=path: [p.forward(o) for o in observations], repeats)
            rho = judge(path, problem, starts).robustness
        rows.append({
            "path": name, "loop": loop, "forward": forward,
            "rho_difference": float(np.abs(rho - rho_reference).max()),
            "verdicts_differ": int(((rho < 0) != (rho_reference < 0)).sum()),
        })  # fmt: skip
    return rows


def table(rows: list[dict]) -> str:
    """One problem's paths, with each one's loop time as a ratio to the trainers' path's."""
    today = rows[0]["loop"]
    lines = [
        "| path | ms per batch closed loop | trainers' / this | network's share | "
        f"max abs rho difference to {REFERENCE} | verdicts that differ |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['path']} | {1e3 * r['loop']:.0f} | {today / r['loop']:.2f}x | "
            f"{r['forward'] / r['loop']:.0%} | {r['rho_difference']:.1e} | {r['verdicts_differ']} |"
        )
    return "\n".join(lines)


def early_stop_bound(report: dict) -> str:
    """What stopping each violating trace at its first step would save, at most, of the run's
    validation simulations (the only judging whose use needs no more than the verdict)."""
    rows = report["iterations"]
    samples = sum(r.get("validation_samples") or 0 for r in rows)
    violations = sum(r.get("validation_violations") or 0 for r in rows)
    validation = sum((r.get("phases") or {}).get("validation", 0.0) for r in rows)
    total = sum(r["wall_time"] for r in rows)
    return (
        f"the run's validations judged {samples:,} starts, of which {violations:,} violated "
        f"({violations / max(samples, 1):.2%}); stopping every violating trace at its first "
        f"step would save at most that share of the validation's {validation:.0f} s "
        f"({validation / total:.0%} of the iterations' {total:.0f} s)"
    )


def openblas_kernels() -> str:
    """The kernels NumPy's OpenBLAS chose for this CPU (e.g. Haswell: AVX2, SkylakeX: AVX-512)."""
    found = [i.get("architecture") for i in threadpool_info() if i["internal_api"] == "openblas"]
    return "/".join(sorted(set(map(str, found)))) or "no OpenBLAS"


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--problems", nargs="+", default=list(PROBLEMS))
    parser.add_argument("--runs", type=Path, nargs="*", default=[], help="finished runs to use")
    parser.add_argument("--quick", action="store_true", help="tiny runs, no BENCHMARKS.md")
    args = parser.parse_args(argv)
    threads = usable_cores()
    repeats, samples = (1, 32) if args.quick else (5, BATCH_SIZE)
    load_before = os.getloadavg()[0]
    reports = {d: json.loads((d / "report.json").read_text()) for d in args.runs}
    given = {flat_settings(r["config"])["problem"]: d for d, r in reports.items()}
    sections = []
    with tempfile.TemporaryDirectory() as tmp:
        for problem_id in args.problems:
            run_dir = given.get(problem_id)
            if run_dir is None:
                flags = ["--problem", problem_id, "--seed", "0"]
                run_dir, _, _ = run_trainer(
                    [*flags, *(QUICK_TRAINER_FLAGS if args.quick else [])], Path(tmp) / "runs"
                )
            report = reports.get(run_dir) or json.loads((run_dir / "report.json").read_text())
            layers = layers_label(learner_layers(flat_settings(report["config"])))
            rows = measure(make_problem(problem_id), load_policy(run_dir / "policy.pt"),
                           samples, repeats, threads)  # fmt: skip
            sections.append(
                f"**{problem_id}**, {layers} (`{run_dir.name}`): {early_stop_bound(report)}.\n\n"
                + table(rows)
            )
    body = (
        f"One judging batch of {samples:,} held-out starts (seed {HELD_OUT_SEED}) in the "
        "vector env with rho of each trace, as the validation, the certificate and "
        f"`trainers.evaluate` run it, median of {repeats}; {threads} usable cores; NumPy's "
        f"OpenBLAS runs its {openblas_kernels()} kernels here. "
        "*network's share*: the path's forward calls alone, on the observations of the same "
        f"loop. {load_note(load_before)}.\n\n" + "\n\n".join(sections)
    )
    print(body)
    if not args.quick:
        runs = " --runs " + " ".join(map(str, args.runs)) if args.runs else ""
        command = "python -m benchmarks.bench_inference" + runs
        write_section("Inference paths", body, command)


if __name__ == "__main__":
    main()
