"""What a command that judges a saved controller is pointed at: a run directory, or a policy
file with ``--problem``; ``trainers.falsify`` and ``trainers.verify`` take it alike."""

from __future__ import annotations

import argparse
from pathlib import Path

from cegil_gym.errors import CheckpointError, ConfigurationError
from cegil_gym.problems import Problem, make_problem
from trainers.config import Config, configure, json_object
from trainers.state import read_report, run_config


def add_target_arguments(parser: argparse.ArgumentParser, files: str) -> None:
    """``TARGET [--problem ID] [--problem-kwargs JSON]``; ``files`` names the policy files
    the command reads (e.g. ``".pt, .onnx or .npz"``)."""
    parser.add_argument("target", type=Path, help=f"a run directory, or a {files} policy file")
    parser.add_argument(
        "--problem", help="the problem of a policy file (default FlyingRobot-v0); a run "
        "directory says its own"
    )  # fmt: skip
    parser.add_argument(
        "--problem-kwargs", type=json_object, default=None,
        help="keyword arguments of the problem's factory, JSON (with --problem)",
    )  # fmt: skip


def resolve_target(args: argparse.Namespace) -> tuple[Config, Problem, Path]:
    """The settings, the problem and the policy file that ``args`` name: a run directory's
    own (its ``policy.pt``, read through its checkpoint), or the file with ``--problem``.

    :raises ConfigurationError: ``--problem`` beside a run directory.
    :raises CheckpointError: no such directory or file, or a directory that holds no run.
    """
    if args.target.is_dir():
        if args.problem or args.problem_kwargs is not None:
            raise ConfigurationError(
                "--problem and --problem-kwargs are for a policy file; a run directory says "
                f"its own problem ({args.target}/report.json)"
            )
        config = run_config(args.target, read_report(args.target)[1])
        problem = make_problem(config.problem, **config.problem_kwargs)
        return config, problem, args.target / "policy.pt"
    if args.target.is_file():
        settings = {"problem": args.problem or Config.problem}
        config, problem = configure({**settings, "problem_kwargs": args.problem_kwargs or {}})
        return config, problem, args.target
    raise CheckpointError(f"no such run directory or policy file: {args.target}")
