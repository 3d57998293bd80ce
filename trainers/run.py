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
from cegil_gym.problems import Box, Problem, make_problem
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
CERTIFICATE_VIOLATED = "The certificate found counter-examples."
"""A run whose loop ended "No counter-example found." but whose last certificate look found
violating starts, with no look (``--certificate-looks``) or iteration (``--k-max``) left to
fix them."""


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

    @property
    def status(self) -> str:
        """The run's status: its last iteration's, except that "No counter-example found."
        whose certificate found violating starts is :data:`CERTIFICATE_VIOLATED`; "New data
        available for training." before the first iteration (all is still to do)."""
        status, certificate = self.state.status or NEW_DATA, self.state.certificate
        if status == NO_COUNTER_EXAMPLE and certificate is not None and certificate.violations:
            return CERTIFICATE_VIOLATED
        return status

    def goes_on(self) -> bool:
        """Whether the loop has an iteration to run: new data, or a certificate's violations
        with a look left to certify their fix, and k < k_max."""
        # A run certified before certificates were looks has none recorded: it has ended.
        looks_left = 0 < len(self.state.looks) < self.config.certificate.looks
        fixable = self.status == CERTIFICATE_VIOLATED and looks_left
        more = self.status == NEW_DATA or fixable
        return more and self.state.iteration < self.config.k_max

    def learn(self, algorithm: Algorithm) -> str:
        """Run ``algorithm``'s step for iterations k = 1, 2, ... while it reports new data, up
        to k_max; then check N_{k_max}, which the loop trained but did not check (unless the
        step checks each network). A network that ends the loop "No counter-example found."
        is certified (:meth:`certify`); if the certificate finds violating starts, their
        traces are the next iteration's counter-examples and the loop goes on, up to
        ``certificate.looks`` certificates. Returns the final status."""
        while True:
            while self.goes_on():
                work = IterationWork(self.state.iteration + 1, known=self.known_violations())
                result = algorithm.step(self.state, self.paper, work)
                self._end_iteration(work, result)
            unchecked = self.status == NEW_DATA and not algorithm.checks_each_network
            if unchecked and self.config.validation.starts:
                self._check_last_network()
            if self.status != NO_COUNTER_EXAMPLE or not self.needs_certificate():
                return self.status
            look = self.certify()
            if not self.goes_on():
                return self.status
            print(f"certificate look {look.look}: {look.violations} of {look.samples:,} held-out "
                  f"starts violate (rho min {look.rho_min:+.3f}); their traces go to fixAndMerge "
                  f"and the next network is certified on fresh starts (look {look.look + 1} of "
                  f"at most {look.looks})", flush=True)  # fmt: skip

    def known_violations(self) -> np.ndarray:
        """Starts known to make the current network violate: its certificate's, (N, n)."""
        certificate = self.state.certificate
        if self.status != CERTIFICATE_VIOLATED or certificate is None:
            return np.zeros((0, self.problem.state_dim))
        return np.array(certificate.violating_starts).reshape(-1, self.problem.state_dim)

    def _check_last_network(self) -> None:
        """Falsify, validate and final-search N_{k_max}: if none finds anything, iteration
        k_max + 1 is recorded as "No counter-example found."; otherwise nothing is recorded (no
        expert time is spent on data that no network would be trained on), so that ``--resume
        DIR --k-max K`` goes on from iteration k_max + 1 as usual."""
        work = IterationWork(self.state.iteration + 1)
        cex = self.paper.counter_examples(self.state.policy, work)
        if not cex:
            self._end_iteration(work, StepResult(NO_COUNTER_EXAMPLE, self.state.dataset))
            return
        print(f"k_max reached; the last network still fails: {len(cex)} counter-examples "
              f"(found by the {work.source})")  # fmt: skip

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
            coverage_x0=coverage(self.paper.training.x0, self.config.fine_eps, state.starts),
            visited_cells=len(state.visited), sigma=sigma, front=front,
            sampled=self.paper.sampled,
        )  # fmt: skip
        state.history.append(report)
        state.certificate = None  # it was for the previous network
        with work.timed("writing"):
            digests = state.stage(self.dir)
        report.phases = dict(work.phases)
        state.commit(self.dir, digests, self.record())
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
        """The current network's certificate, the run's next look: fresh held-out starts of
        X0, its bound at confidence 1 - delta / ``certificate.looks``; saved with the run,
        its rho kept for the report."""
        settings = self.config.certificate
        certificate, judgement = certify(
            judging_form(self.state.policy), self.problem, settings.samples,
            confidence=settings.confidence, look=len(self.state.looks) + 1, looks=settings.looks,
            iteration=self.state.iteration, executor=self.paper.executor,
        )  # fmt: skip
        with atomic_write(self.dir / CERTIFICATE_RHO) as fh:
            np.savez(fh, robustness=judgement.robustness)
        self.state.certificate = certificate
        self.state.looks.append(certificate)
        self.save()
        return certificate

    def save(self) -> None:
        """Checkpoint the loop's state with the run's settings, all or nothing."""
        self.state.save(self.dir, self.record())

    def record(self) -> dict[str, Any]:
        """What ``report.json`` holds beside the iterations: the run's settings, and the two
        initial sets, the requirement's X0 and the one the loop sampled (X0 and its margin)."""
        return {
            "config": dataclasses.asdict(self.config),
            "x0": _box(self.problem.x0),
            "training_x0": {**_box(self.paper.training.x0), "name": self.paper.sampled},
        }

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


def _box(box: Box) -> dict[str, list[float]]:
    return {"low": box.low.tolist(), "high": box.high.tolist()}


def _tensorboard() -> list[str]:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return []
    return ["tensorboard"]
