"""``python -m trainers.falsify RUN_DIR|POLICY_FILE``: falsify a saved controller.

Searches X0 for starts whose closed loop violates Phi(p_bar), as the trainer's falsifier
does, with a budget counted in simulations. The target is a run directory of
``trainers.cegil_dagger`` (its ``policy.pt``, problem and grid), or a policy file that
``trainers.evaluate --policy`` accepts (``policy.pt``, or an ``.onnx`` / ``.npz`` export) with
``--problem`` (default ``FlyingRobot-v0``). Prints the simulations to the first
counter-example, how many counter-examples there are and in how many state-grid cells they
start, the minimum robustness and the worst start; ``--json`` prints the same as one JSON
object. Exit code 0 if nothing violates, 1 if a counter-example was found, 2 for bad input
(a :class:`~cegil_gym.errors.InputError`, checked before any simulation; any other exception
is a bug and ends the command with its traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cegil_gym.errors import CheckpointError, InputError
from cegil_gym.problems import Problem
from cegil_gym.rollout import Policy
from cegil_gym.stl import violated
from trainers.config import Config, Falsify
from trainers.environment import set_torch_threads_to_usable_cores
from trainers.evaluate import load_controller
from trainers.falsify import DEFAULT_METHOD, METHODS, FalsificationResult, falsify
from trainers.grid import StateGrid
from trainers.targets import add_target_arguments, resolve_target


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m trainers.falsify", description=__doc__)
    add_target_arguments(parser, ".pt, .onnx or .npz")
    parser.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD)
    parser.add_argument(
        "--budget", type=int, help=f"most simulations (default: the run's, else {Falsify.budget})"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the search's draws")
    parser.add_argument(
        "--stop-after", type=int, help="stop at this many counter-examples (default: the budget)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def _target(args: argparse.Namespace) -> tuple[Policy, Config, Problem]:
    """The controller, the settings (budget, grid) and the problem that ``args`` name.

    :raises InputError: naming what is missing or malformed.
    """
    config, problem, path = resolve_target(args)
    try:
        policy = load_controller(path)
    except (OSError, KeyError, ValueError) as e:
        raise CheckpointError(f"{path} is not a policy: {e}") from e
    _check_shapes(policy, problem, path)
    return policy, config, problem


def _check_shapes(policy: Policy, problem: Problem, path: Path) -> None:
    """One action from one observation of the problem's shape, or a CheckpointError saying so."""
    observation_space, action_space = problem.spaces
    obs = np.zeros((1, *observation_space.shape), np.float32)
    try:
        action = np.asarray(policy.predict(obs, deterministic=True)[0])
    except Exception as e:  # any failure here means the policy does not fit the problem
        raise CheckpointError(
            f"{path} does not take {problem.id}'s observations of shape "
            f"{observation_space.shape}: {e}"
        ) from e
    if action.shape != (1, *action_space.shape):
        raise CheckpointError(
            f"{path} gives actions of shape {action.shape[1:]}, {problem.id} takes "
            f"{action_space.shape}"
        )


def summary(result: FalsificationResult, grid: StateGrid, method: str, budget: int) -> dict:
    """What the command prints: the keys of ``--json``."""
    hits = np.flatnonzero(violated(result.robustness))
    starts = np.array([t.initial_state for t in result.counter_examples])
    worst = result.starts[int(np.argmin(result.robustness))] if result.simulations else None
    found: dict[str, Any] = {
        "method": method,
        "budget": budget,
        "simulations": result.simulations,
        "simulations_to_first": int(hits[0]) + 1 if hits.size else None,
        "counter_examples": len(result.counter_examples),
        "cells": len(np.unique(grid.keys(starts))) if len(starts) else 0,
        "min_robustness": result.min_robustness,
        "worst_start": worst.tolist() if worst is not None else None,
    }
    return found


def _text(found: dict) -> str:
    first = found["simulations_to_first"]
    return "\n".join(
        [
            f"falsify ({found['method']}): {found['simulations']:,} of {found['budget']:,} "
            "simulations",
            f"counter-examples: {found['counter_examples']:,} in {found['cells']:,} cells"
            + (f", the first after {first:,} simulations" if first else ""),
            f"min robustness {found['min_robustness']:+.4f} at x0 = "
            f"{np.array2string(np.array(found['worst_start']), precision=4)}",
        ]
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        policy, config, problem = _target(args)
    except InputError as e:  # the user's to fix; anything else is a bug
        parser.error(str(e))
    budget = config.falsify.budget if args.budget is None else args.budget
    if budget < 1 or (args.stop_after is not None and args.stop_after < 1):
        parser.error(f"--budget and --stop-after must be >= 1, got {budget}, {args.stop_after}")
    set_torch_threads_to_usable_cores()
    result = falsify(
        policy, problem, budget=budget, method=args.method, stop_after=args.stop_after,
        seed=args.seed, progress=sys.stderr.isatty() and not args.json,
    )  # fmt: skip
    found = summary(result, StateGrid(problem.state_box, config.state_eps), args.method, budget)
    print(json.dumps(found) if args.json else _text(found))
    return 1 if found["counter_examples"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
