"""``python -m trainers.verify RUN_DIR|POLICY_FILE``: prove a saved controller on X0.

Computes sound reach tubes of the closed loop over the requirement's horizon for each box of
a partition of X0 and says per box: proven (a lower bound of rho(Phi(p_bar)) over the tubes
is > 0), falsified (a simulated trace from the box violates; its start is printed) or
unknown; then the proven share of X0's volume and the wall time. The target is a run
directory of ``trainers.cegil_dagger`` (its ``policy.pt`` and problem; the result is added to
its ``report.json`` as ``"verification"``, the partition's picture to ``verification.png``
and report.md) or a ``.pt`` / ``.npz`` policy file with
``--problem`` (default ``FlyingRobot-v0``). ``--x0`` is ``training`` (the problem's X0, the
default), ``margin`` (X0 inflated by the run's ``--margin``, a policy file's problem's
default: where the loop sampled), a named set of the problem (``published`` for the ACC:
ARCH-COMP's), or
``LOW:HIGH,...`` per state (``V`` for a fixed one). ``--partition N`` splits each free side
into N equal parts and stops there; ``--time-limit S`` (default 60) starts from X0 whole and
bisects the unknown boxes until S seconds are up. ``--json`` prints one JSON object. Exit
code 0 when all of X0 is proven, 1 otherwise, 2 for bad input (checked before any work,
the missing ``[verify]`` extra included).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cegil_gym.deploy import Network
from cegil_gym.errors import CheckpointError, ConfigurationError, InputError
from cegil_gym.problems import Box, Problem
from cegil_gym.rollout import Policy
from trainers.state import read_report
from trainers.storage import CHECKPOINT, stage, write_json
from trainers.targets import add_target_arguments, resolve_target
from trainers.verify import Verification, require_extra, verify
from trainers.verify.picture import add_section

DEFAULT_TIME_LIMIT = 60.0
SHOWN = 10
"""Falsified boxes the text output lists (``--json`` has them all)."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m trainers.verify", description=__doc__)
    add_target_arguments(parser, ".pt or .npz")
    parser.add_argument(
        "--x0", default="training", help="training (X0), margin (X0 and the run's margin), "
        "a named set of the problem (e.g. published), or LOW:HIGH,... per state"
    )  # fmt: skip
    limit = parser.add_mutually_exclusive_group()
    limit.add_argument("--partition", type=int, help="N equal parts per free side of X0")
    limit.add_argument(
        "--time-limit", type=float,
        help=f"seconds of adaptive refinement (default {DEFAULT_TIME_LIMIT:g})",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated starts")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def parse_x0(text: str, problem: Problem, margin: float | list[float] = 0.0) -> Box:
    """``--x0``: a set's name or ``LOW:HIGH,...`` per state, inside the state box; the set
    ``margin`` is X0 inflated by ``margin`` (the run's ``--margin``).

    :raises ConfigurationError: naming the set, the state or the bound that is wrong.
    """
    extra = problem.reachability.x0_sets if problem.reachability else {}
    named = {"training": problem.x0, "margin": problem.with_margin(margin).x0, **extra}
    if text in named:
        return named[text]
    parts = text.split(",")
    if len(parts) != problem.state_dim:
        raise ConfigurationError(
            f"--x0 {text!r}: expected one of {sorted(named)} or {problem.state_dim} "
            f"comma-separated LOW:HIGH ranges ({', '.join(problem.state_names)})"
        )
    bounds = []
    for name, part in zip(problem.state_names, parts, strict=True):
        try:
            values = [float(v) for v in part.split(":")]
        except ValueError:
            raise ConfigurationError(f"--x0: {name} = {part!r} is no LOW:HIGH or number") from None
        lo, hi = (values[0], values[0]) if len(values) == 1 else values[:2]
        if len(values) > 2 or not (np.isfinite(lo) and np.isfinite(hi)) or lo > hi:
            raise ConfigurationError(f"--x0: {name} = {part!r} needs finite LOW <= HIGH")
        bounds.append((lo, hi))
    low, high = np.array(bounds).T
    outside = [
        f"{name} in [{lo:g}, {hi:g}]"
        for name, lo, hi, slo, shi in zip(
            problem.state_names, low, high, problem.state_box.low, problem.state_box.high,
            strict=True,
        )
        if lo < slo or hi > shi
    ]  # fmt: skip
    if outside:
        raise ConfigurationError(f"--x0 leaves the state box of {problem.id}: {outside}")
    return Box(low, high)


def load_network(path: Path) -> tuple[Network, Policy]:
    """The controller of a ``.pt`` (its :func:`~trainers.policies.network_of`) or ``.npz``
    file, as weights and as the policy the simulator runs: the one
    :func:`trainers.evaluate.load_controller` gives (a ``.pt`` as the trainer judged it), so a
    falsified box's trace is the one ``trainers.evaluate`` and ``trainers.falsify`` compute.
    The file is read twice (once each), milliseconds beside the proof.

    :raises CheckpointError: no such file, another format, or no network in it.
    """
    try:
        if path.suffix == ".npz":
            network = Network.load(path)
        elif path.suffix == ".pt":
            from trainers.policies import load_policy, network_of

            network = network_of(load_policy(path))
        else:
            raise CheckpointError(
                f"{path}: trainers.verify needs a network's weights, a .pt or .npz file "
                "(python -m trainers.export RUN --format numpy writes one)"
            )
        from trainers.evaluate import load_controller

        policy = load_controller(path)
    except (OSError, KeyError, ValueError) as e:
        raise CheckpointError(f"{path} is not a network policy: {e}") from e
    return network, policy


def _target(args: argparse.Namespace) -> tuple[Network, Policy, Problem, Box]:
    """The controller, its problem and X0 that ``args`` name.

    :raises InputError: naming what is wrong.
    """
    config, problem, path = resolve_target(args)
    if problem.reachability is None:
        raise ConfigurationError(
            f"problem {problem.id!r} gives no reachability model (Problem.reachability), "
            "so it cannot be verified"
        )
    x0 = parse_x0(args.x0, problem, config.margin)
    network, policy = load_network(path)
    if network.obs_dim != problem.state_dim + problem.action_dim or network.act_dim != (
        problem.action_dim
    ):
        raise CheckpointError(
            f"{path} maps {network.obs_dim} inputs to {network.act_dim} actions; {problem.id} "
            f"observes {problem.state_dim + problem.action_dim} and takes {problem.action_dim}"
        )
    return network, policy, problem, x0


def record(directory: Path, result: Verification) -> None:
    """Add ``"verification"`` to a run's report.json, atomically, and keep its checkpoint
    whole: the report is staged, ``checkpoint.json`` takes its new SHA-256 (written
    atomically: the commit), then the report moves in place, as the trainer commits it
    (:func:`trainers.storage.commit`; a kill between leaves the staged file, which the next
    read moves in)."""
    checkpoint, report = read_report(directory)
    summary = result.to_dict()
    report["verification"] = summary
    digest = stage(directory, "report.json", lambda path: write_json(path, report))
    files = {**checkpoint.get("files", {}), "report.json": digest}
    write_json(directory / CHECKPOINT, {**checkpoint, "files": files})
    (directory / ".report.json.staged").replace(directory / "report.json")


def _text(result: Verification) -> str:
    out = result.to_dict()
    counts = out["counts"]
    lines = [
        f"verify {result.problem}: {len(result.boxes):,} boxes over {result.steps} periods: "
        f"{counts['proven']:,} proven, {counts['falsified']:,} falsified, "
        f"{counts['unknown']:,} unknown",
        f"proven share of X0's volume: {result.proven_share:.4f}"
        + (
            f" (smallest margin {out['min_proven_margin']:+.3f})"
            if out["min_proven_margin"] is not None
            else ""
        ),
    ]
    falsified = [b for b in result.boxes if b.verdict == "falsified"]
    for b in falsified[:SHOWN]:
        start = np.array2string(b.counter_example, precision=4)
        lines.append(f"counter-example: x0 = {start}, rho {b.robustness:+.4f}")
    if len(falsified) > SHOWN:
        lines.append(f"... and {len(falsified) - SHOWN:,} more falsified boxes (--json)")
    lines.append(
        f"wall time {result.wall_time:.2f} s (first reachability call, with JAX's "
        f"compilation: {result.first_call:.2f} s)"
    )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        require_extra()
        if args.partition is not None and args.partition < 1:
            raise ConfigurationError(f"--partition must be >= 1, got {args.partition}")
        if args.time_limit is not None and not args.time_limit > 0:
            raise ConfigurationError(f"--time-limit must be > 0 seconds, got {args.time_limit}")
        network, policy, problem, x0 = _target(args)
    except InputError as e:  # the user's to fix; anything else is a bug
        parser.error(str(e))
    time_limit = None if args.partition is not None else args.time_limit or DEFAULT_TIME_LIMIT
    result = verify(
        network, policy, problem, x0, partition=args.partition, time_limit=time_limit,
        seed=args.seed,
    )  # fmt: skip
    if args.target.is_dir():
        record(args.target, result)
        add_section(args.target, result, problem.state_names)
    payload: Any = result.to_dict()
    print(json.dumps(payload) if args.json else _text(result))
    return 0 if result.count("proven") == len(result.boxes) else 1


if __name__ == "__main__":
    raise SystemExit(main())
