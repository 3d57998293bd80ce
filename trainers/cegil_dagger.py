"""The trainer's command line: ``python -m trainers.cegil_dagger [--problem ID] [flags]``.

Runs CEGIL (Algorithms 1-3 of Dang et al., :mod:`trainers.cegil`) or, with
``--algorithm dagger`` or ``bc``, the DAgger (:mod:`trainers.dagger`) or behaviour cloning
(:mod:`trainers.bc`) baseline on a problem of the
registry (:mod:`cegil_gym.problems`; ``--problem package.module:factory`` for a user's own),
with the settings of :class:`trainers.config.Config` from flags and ``--config FILE.toml``.
Each iteration is checkpointed all or nothing in the run directory (a Ctrl-C at any moment
leaves one whole iteration) and a run resumes with ``--resume DIR``. The final network gets a
certificate: the Clopper-Pearson bound on its violation probability from fresh held-out
uniform starts (:mod:`trainers.certificate`), in ``report.json`` and the last line. A
certificate that finds violating starts is a look, not the end: their traces go through
fixAndMerge, the loop goes on, and the next network is certified on fresh starts, up to
``--certificate-looks`` looks, each bound at confidence 1 - delta / looks.

With ``--scheduler tcp://host:8786`` (or ``local[:N]``) the expert's simulations run on a Dask
cluster (:mod:`cegil_gym.executors`), with the same results; a scheduler that does not answer
is an error (exit 2) before any work.

Exit codes: 0 "No counter-example found.", 3 "Counter-examples do not add new data.",
4 k_max reached with "New data available for training.", 6 "The certificate found
counter-examples." (the loop found none, the last certificate look did, and no look,
``--certificate-looks``, or iteration, ``--k-max``, was left to fix them), 2 bad arguments,
130 interrupted (Ctrl-C) and 143 terminated (SIGTERM: ``kill``, ``timeout``, a batch
system's time limit), both with the last whole iteration kept (resume with ``--resume``);
``--resume`` of a run that already ended (and has nothing left to do) says so and exits 0
(a run stopped by k_max goes on with a larger ``--k-max``). Bad arguments are an
:class:`~cegil_gym.errors.InputError`, a file that cannot be read or written, or a scheduler
that does not answer; any other exception is a bug, and ends the command with its traceback
(exit 1).
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import signal
import sys
import time
from collections.abc import Sequence
from contextlib import AbstractContextManager, ExitStack
from pathlib import Path
from typing import Any

import torch

from cegil_gym import interrupts
from cegil_gym.errors import ClusterError, InputError
from cegil_gym.executors import Executor, connect
from cegil_gym.problems import check_problem
from trainers.bc import BC
from trainers.cegil import CEGIL
from trainers.config import (
    FLAT_NAMES,
    Config,
    configure,
    json_object,
    load_toml,
    parse_eps,
    parse_hidden,
    setting_field,
    setting_names,
)
from trainers.dagger import DAGGER
from trainers.policies import make_policy
from trainers.report import report
from trainers.run import (
    CERTIFICATE_VIOLATED,
    NEW_DATA,
    NO_COUNTER_EXAMPLE,
    NO_NEW_DATA,
    Algorithm,
    Run,
)

EXIT_CODES = {NO_COUNTER_EXAMPLE: 0, NO_NEW_DATA: 3, NEW_DATA: 4, CERTIFICATE_VIOLATED: 6}
EXIT_CLUSTER = 5
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143
ALGORITHMS: dict[str, Algorithm] = {a.name: a for a in (CEGIL, DAGGER, BC)}
"""``--algorithm``'s choices (``trainers.config.ALGORITHMS`` names them without importing them)."""


# -- command line ---------------------------------------------------------------------------

SECTION_TITLES = {
    "fit": "Train(D) of a new network (the first iteration's)",
    "warm_fit": "Train(D) going on from the previous network (later iterations, --warm-start)",
    "falsify": "the falsifier of each network (Algorithm 2) and the final search",
    "validation": "uniform starts that a network the falsifier found clean must pass too",
    "certificate": "the final network's Clopper-Pearson certificate",
    "workers": "where the work runs",
}
"""``--help``'s group of each section of :class:`~trainers.config.Config`."""


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m trainers.cegil_dagger",
        description="Counter-example guided imitation learning of the NMPC expert (Dang et al.).",
        epilog="Exit codes: 0 no counter-example found (or --resume of a run that already "
        "ended); 3 counter-examples add no new data; 4 k_max reached with new data; 2 bad "
        "arguments; 5 the Dask cluster failed; 6 the loop found no counter-example but the "
        "last certificate look did, with no look or iteration left; 130 interrupted, 143 "
        "terminated (5, 130, 143: the finished iterations are kept, use --resume).",
    )
    parser.add_argument("--config", type=Path, help="TOML file of settings (flags override it)")
    defaults = Config().flat()
    parser.add_argument("--resume", type=Path, metavar="DIR", help="continue the run in DIR")
    groups = {"run": parser.add_argument_group("the run")}
    for section, title in SECTION_TITLES.items():
        groups[section] = parser.add_argument_group(f"{section} (TOML [{section}]): {title}")
    for name in setting_names():
        section = FLAT_NAMES.get(name, ("run",))[0]
        _add_flag(groups[section], name, setting_field(name), defaults[name])
    return parser


def _add_flag(group: Any, name: str, f: dataclasses.Field, default: Any) -> None:
    """The flag of setting ``name`` (``--warm-lr`` for ``warm_lr``), typed as its field."""
    flag = "--" + name.replace("_", "-")
    if f.type in ("bool", "bool | None"):
        group.add_argument(
            flag, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
            help=f.metadata["help"],
        )  # fmt: skip
        return
    kinds = {
        "int": int,
        "float": float,
        "Eps": parse_eps,
        "dict[str, Any]": json_object,
        "Hidden | None": parse_hidden,
    }
    group.add_argument(
        flag, type=kinds.get(str(f.type), str), default=argparse.SUPPRESS,
        help=f"{f.metadata['help']} (default: {default})",
    )  # fmt: skip


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    """Settings from ``--config`` (checked against :class:`Config`) then from flags."""
    settings = load_toml(args.config) if args.config is not None else {}
    flags = {k: v for k, v in vars(args).items() if k not in ("config", "resume")}
    return {**settings, **flags}


def config_from_flags(argv: Sequence[str]) -> Config:
    """The settings that ``python -m trainers.cegil_dagger ARGV`` would train with.

    :raises SystemExit: a flag the trainer does not take (argparse's message and exit code 2).
    """
    return configure(_settings(_parser().parse_args(argv)))[0]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the trainer; returns the exit code (see the module docstring)."""
    parser = _parser()
    args = parser.parse_args(argv)
    _import_torch_dynamo()
    with ExitStack() as cluster:  # a --scheduler's client (and LocalCluster) closes on the way out
        try:
            settings = _settings(args)
            if args.resume is not None:
                connect_to = lambda c: cluster.enter_context(_executor(c))  # noqa: E731
                run = Run.resume(args.resume, settings, connect_to)
            else:
                config, problem = configure(settings)
                check_problem(problem)
                # a bad --policy or --hidden fails here, not later
                make_policy(
                    config.policy, *problem.spaces, **config.policy_kwargs(problem.state_names)
                )
                executor = cluster.enter_context(_executor(config))  # before the run dir
                name = f"{problem.id}__{config.algorithm}__{config.seed}__{int(time.time())}"
                directory = Path(config.output_dir) / name
                directory.mkdir(parents=True, exist_ok=False)
                run = Run(config, directory, problem, executor)
        except (InputError, OSError) as e:  # the user's to fix; anything else is a bug
            parser.error(str(e))
        with interrupts.stop_signals():
            return _train(run, resumed=args.resume is not None)


def _executor(config: Config) -> AbstractContextManager[Executor]:
    """Where the run's parallel work goes: its ``--scheduler``, else ``--n-jobs`` processes."""
    return connect(config.workers.scheduler, config.workers.n_jobs)


def _import_torch_dynamo() -> None:
    """Import ``torch._dynamo`` (~2 s) before the run, not where torch does: at the first
    optimizer, in iteration 1. Its import runs dataclass code through ``exec``, and a Ctrl-C
    landing there leaves CPython 3.11 flagged to kill itself by SIGINT at exit, whatever the
    trainer did with the interrupt (seen in CI: exit -2 instead of 130, the run's message
    printed). Here, nothing of a run exists yet to lose."""
    import torch._dynamo  # noqa: F401


def _train(run: Run, resumed: bool) -> int:
    """The loop, the certificate and the report of ``run``; the exit code."""
    print(f"run directory: {run.dir}", flush=True)
    # Training's threads, for the process: the network's rollouts run in NumPy, the expert's
    # in worker processes (why 2: docs/design.md, "Why the defaults are what they are").
    torch.set_num_threads(run.config.workers.torch_threads)
    if resumed and not run.goes_on() and run.status != NEW_DATA and not run.needs_certificate():
        print(
            f"the run already ended at iteration {run.state.history[-1].iteration} with "
            f'"{run.status}": there is nothing to continue',
            flush=True,
        )
        return 0
    started = time.perf_counter()
    try:
        with interrupts.as_keyboard_interrupt():
            status = run.learn(ALGORITHMS[run.config.algorithm])
            if run.needs_certificate():
                run.certify()
            interrupts.check()
    except KeyboardInterrupt:
        return _interrupted(run, resumed)
    except ClusterError as e:
        return _cluster_failed(run, e)
    elapsed = time.perf_counter() - started
    try:
        with interrupts.as_keyboard_interrupt():
            report(run.dir, executor=run.paper.executor)
            interrupts.check()
    except KeyboardInterrupt:
        return _interrupted_report(run)
    print(
        f"{status} ({run.state.iteration} iterations, {elapsed:.0f} s; policy: "
        f"{run.dir / 'policy.pt'}; report: {run.dir / 'report.md'})",
        flush=True,
    )
    if run.state.certificate is not None:
        print(f"certificate: {run.state.certificate.summary()}", flush=True)
    return EXIT_CODES[status]


def _interrupted(run: Run, resumed: bool) -> int:
    """Say what Ctrl-C left: the last finished iteration, or nothing (then no directory)."""
    saved = run.saved_iteration()
    if saved is not None:
        print(
            f"\n{_stopped()}; iteration {saved} is the last finished one, "
            f"saved in {run.dir}: continue with --resume {run.dir}",
            file=sys.stderr,
        )
    elif resumed:
        print(f"\n{_stopped()}; {run.dir} is as it was", file=sys.stderr)
    else:
        shutil.rmtree(run.dir, ignore_errors=True)
        print(
            f"\n{_stopped()} before the first iteration finished; nothing was saved and the run "
            "directory is removed: start the run again",
            file=sys.stderr,
        )
    return _stop_code()


def _cluster_failed(run: Run, error: ClusterError) -> int:
    """One line on what the cluster did and what is kept, instead of a traceback."""
    saved = run.saved_iteration()
    kept = (
        f"iteration {saved} is the last finished one, saved in {run.dir}: once the cluster "
        f"is back, continue with --resume {run.dir}"
        if saved is not None
        else "no iteration had finished; start the run again once the cluster is back"
    )
    print(f"\n{error}; {kept}", file=sys.stderr, flush=True)
    return EXIT_CLUSTER


def _stop_code() -> int:
    """The exit code of a stop by signal: 143 after a SIGTERM, else 130 (Ctrl-C)."""
    return EXIT_TERMINATED if interrupts.terminated() else EXIT_INTERRUPTED


def _stopped() -> str:
    """How the stop reads in its message."""
    return "terminated (SIGTERM)" if interrupts.terminated() else "interrupted"


def _interrupted_report(run: Run) -> int:
    """Say what Ctrl-C in the report left: a finished run, saved, whose report is to redo."""
    print(
        f"\n{_stopped()} in the report; the run ended at iteration {run.state.iteration} "
        f'with "{run.state.status}" and is saved in {run.dir}: write its report with '
        f"python -m trainers.report {run.dir}",
        file=sys.stderr,
    )
    return _stop_code()


if __name__ == "__main__":
    code = main()
    # The run is over: a Ctrl-C now would only turn the interpreter's tear-down (torch's exit
    # handlers) into a traceback under the run's last line.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(code)
