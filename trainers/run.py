"""One training run: the driver that runs an algorithm's step function over the loop's state.

A step is one iteration of an algorithm (:func:`trainers.cegil.cegil_step`,
:func:`trainers.dagger.dagger_step`, :func:`trainers.bc.bc_step`): from the state after
iteration k - 1 and the paper's helpers (:class:`~trainers.helpers.Helpers`) it returns D_k,
N_k if it trained one, and the status. :meth:`Run.learn` does the rest, the same for every
algorithm: the iteration's timing, judging (sigma and the front of each new network), the
report row, the checkpoint, progress.csv and the printed line, and the stop conditions.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BasePolicy
from stable_baselines3.common.logger import Logger, configure

from cegil_gym.errors import ConfigurationError
from cegil_gym.executors import Executor, local
from cegil_gym.problems import Problem, make_problem
from trainers.certificate import Certificate, certify
from trainers.config import Config, flat_settings
from trainers.dataset import Dataset
from trainers.environment import environment
from trainers.grid import coverage
from trainers.helpers import Helpers
from trainers.iteration import IterationReport, IterationWork
from trainers.judging import CERTIFICATE_RHO
from trainers.policies import judging_form
from trainers.state import LoopState, saved_iteration
from trainers.storage import atomic_write

NEW_DATA = "New data available for training."
NO_COUNTER_EXAMPLE = "No counter-example found."
NO_NEW_DATA = "Counter-examples do not add new data."


@dataclass(frozen=True)
class StepResult:
    """What one iteration of an algorithm produced.

    :param dataset: D_k (D_{k-1} itself if nothing was added).
    :param policy: N_k if the step trained one (it is then judged), None: N_{k-1} stays.
    """

    status: str
    dataset: Dataset
    policy: BasePolicy | None = None


Step = Callable[[LoopState, Helpers, IterationWork], StepResult]
"""One iteration of an algorithm: (state after k - 1, helpers, iteration k's work) -> result."""


@dataclass(frozen=True)
class Algorithm:
    """A training algorithm for :meth:`Run.learn`: its ``--algorithm`` name and its step.

    :param checks_each_network: its step falsifies the network it trains (DAgger's does),
        so the loop need not check the last one at k_max.
    """

    name: str
    step: Step
    checks_each_network: bool = False


class Run:
    """A training run: its settings, its directory, the paper's helpers and the loop's state."""

    def __init__(
        self,
        config: Config,
        directory: Path,
        problem: Problem | None = None,
        executor: Executor | None = None,
        state: LoopState | None = None,
    ):
        self.config, self.dir = config, directory
        problem = problem or make_problem(config.problem, **config.problem_kwargs)
        executor = local(config.workers.n_jobs) if executor is None else executor
        self.paper = Helpers(problem, config, directory, executor)
        if state is None:
            state = LoopState.empty(problem)
            state.sessions.append(_session(1, {}, config))
        self.state = state
        self.logger: Logger = configure(str(directory), ["csv", *_tensorboard()])
        for row in self.state.history:  # SB3's CSV logger starts a new file: write them back
            self._log(row)

    @classmethod
    def resume(
        cls,
        directory: Path,
        overrides: dict[str, Any],
        connect: Callable[[Config], Executor] | None = None,
    ) -> Run:
        """Reload a run from its last checkpoint (:meth:`LoopState.load`: a CheckpointError if
        there is none or it is broken).

        :param overrides: settings that replace the saved ones: only those of
            :data:`RESUMABLE` may differ from them; the ones that do are recorded in the
            report's ``sessions`` with the iteration they apply from.
        :param connect: where the resumed run's parallel work goes, from its settings (the
            command line connects to ``scheduler``); None: this machine's ``n_jobs``
            processes (:func:`cegil_gym.executors.local`).
        :raises ConfigurationError: a setting that may not change mid-run, named as its flag.
        """
        state, saved = LoopState.load(directory)
        was = Config.from_settings(saved).flat()
        config = Config.from_settings({**was, **flat_settings(overrides)})
        changed = {name: value for name, value in config.flat().items() if value != was[name]}
        fixed = sorted(set(changed) - RESUMABLE)
        if fixed:
            flags = ", ".join(f"--{name.replace('_', '-')}" for name in fixed)
            allowed = ", ".join(f"--{name.replace('_', '-')}" for name in sorted(RESUMABLE))
            raise ConfigurationError(
                f"{flags} cannot change on --resume: the run's iterations so far were made "
                f"with {', '.join(f'{n} = {was[n]!r}' for n in fixed)}, and the "
                f"rest must be too; a resume may change only {allowed} (start a new run to "
                "change anything else)"
            )
        state.sessions.append(_session(state.iteration + 1, changed, config))
        return cls(config, directory, executor=connect(config) if connect else None, state=state)

    @property
    def problem(self) -> Problem:
        return self.paper.problem

    def learn(self, algorithm: Algorithm) -> str:
        """Run ``algorithm``'s step for iterations k = 1, 2, ... while it reports new data, up
        to k_max; then check N_{k_max}, which the loop trained but did not check (unless the
        step checks each network). Returns the final status."""
        status = self.state.status or NEW_DATA
        while status == NEW_DATA and self.state.iteration < self.config.k_max:
            work = IterationWork(self.state.iteration + 1)
            result = algorithm.step(self.state, self.paper, work)
            status = result.status
            self._end_iteration(work, result)
        unchecked = status == NEW_DATA and not algorithm.checks_each_network
        if unchecked and self.config.validation.starts:
            status = self._check_last_network()
        return status

    def _check_last_network(self) -> str:
        """Falsify, validate and final-search N_{k_max}: if none finds anything, iteration
        k_max + 1 is recorded as "No counter-example found."; otherwise nothing is recorded (no
        expert time is spent on data that no network would be trained on), so that ``--resume
        DIR --k-max K`` goes on from iteration k_max + 1 as usual."""
        work = IterationWork(self.state.iteration + 1)
        cex = self.paper.counter_examples(self.state.policy, work)
        if not cex:
            self._end_iteration(work, StepResult(NO_COUNTER_EXAMPLE, self.state.dataset))
            return NO_COUNTER_EXAMPLE
        print(f"k_max reached; the last network still fails: {len(cex)} counter-examples "
              f"(found by the {work.source})")  # fmt: skip
        return NEW_DATA

    def _end_iteration(self, work: IterationWork, result: StepResult) -> None:
        """Iteration k into the state, judged, recorded, checkpointed, logged and printed."""
        state = self.state
        state.iteration, state.dataset = work.k, result.dataset
        if result.policy is not None:
            state.policy = result.policy
        state.starts = np.concatenate([state.starts, *work.starts])
        state.visited = np.unique(np.concatenate([state.visited, *work.visited]))
        sigma, front = (None, None)
        if result.policy is not None:
            sigma, front = self.paper.judge(result.policy, work)
        report = IterationReport.of(
            work, result.status, dataset_size=len(state.dataset),
            coverage_x0=coverage(self.problem.x0, self.config.fine_eps, state.starts),
            visited_cells=len(state.visited), sigma=sigma, front=front,
        )  # fmt: skip
        state.history.append(report)
        state.certificate = None  # it was for the previous network
        with work.timed("writing"):
            digests = state.stage(self.dir)
        report.phases = dict(work.phases)
        state.commit(self.dir, digests, dataclasses.asdict(self.config))
        self._log(report)
        print(report.summary(), flush=True)

    def _log(self, report: IterationReport) -> None:
        """One row of SB3's logger (progress.csv, tensorboard) for an iteration."""
        for key, value in dataclasses.asdict(report).items():
            if isinstance(value, int | float):
                self.logger.record(f"cegil/{key}", value)
        if report.source is not None:
            self.logger.record("cegil/source", report.source)
        for phase, seconds in report.phases.items():
            self.logger.record(f"time/{phase}", seconds)
        self.logger.dump(step=report.iteration)

    def needs_certificate(self) -> bool:
        """Whether the final network still lacks the certificate its settings ask for."""
        asked = self.config.certificate.samples > 0 and self.state.policy is not None
        return asked and self.state.certificate is None

    def certify(self) -> Certificate:
        """The final network's certificate on the held-out starts, saved with the run; its rho
        kept for the report."""
        certificate, judgement = certify(
            judging_form(self.state.policy), self.problem, self.config.certificate.samples,
            confidence=self.config.certificate.confidence, executor=self.paper.executor,
        )  # fmt: skip
        with atomic_write(self.dir / CERTIFICATE_RHO) as fh:
            np.savez(fh, robustness=judgement.robustness)
        self.state.certificate = certificate
        self.save()
        return certificate

    def save(self) -> None:
        """Checkpoint the loop's state with the run's settings, all or nothing."""
        self.state.save(self.dir, dataclasses.asdict(self.config))

    def saved_iteration(self) -> int | None:
        """The iteration of the last checkpoint on disk: what ``--resume`` goes on from."""
        return saved_iteration(self.dir)


RESUMABLE = frozenset({"k_max", "n_jobs", "scheduler", "torch_threads", "progress"})
"""The settings a ``--resume`` may change: how far the loop goes and where and how visibly its
work runs, none of which changes what an iteration computes."""


def _session(from_iteration: int, changed: dict[str, Any], config: Config) -> dict[str, Any]:
    """The record of one process running the loop (LoopState's ``sessions``)."""
    return {
        "from_iteration": from_iteration,
        "overrides": changed,
        "environment": environment(config.workers.torch_threads),
    }


def _tensorboard() -> list[str]:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return []
    return ["tensorboard"]
