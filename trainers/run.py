"""One training run: its settings, problem, dataset, policy and directory (checkpoints).

:class:`Run` holds the paper's helper functions as methods (``simNominal``, ``gridFilter``,
``Cover``, ``falsify``, ``Train``), bound to the run's problem and settings, so that
Algorithms 1-3 in :mod:`trainers.cegil` read as the paper's lines. Each iteration is one
:class:`IterationReport` row of ``report.json``.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from stable_baselines3.common.base_class import BasePolicy
from stable_baselines3.common.logger import Logger, configure

from cegil_gym.executors import Executor, JoblibExecutor
from cegil_gym.problems import Problem, make_problem
from cegil_gym.rollout import Policy, Settle, Trajectory, rollout
from cegil_gym.stl.mining import similarity_from_fronts
from trainers import stops
from trainers.certificate import Certificate, Judgement, certify, validate
from trainers.config import Config
from trainers.dataset import Dataset
from trainers.falsify import FalsificationResult, falsify
from trainers.grid import StateGrid, coverage
from trainers.policies import fit_policy, load_policy, make_policy, numpy_form, save_policy
from trainers.report import CERTIFICATE_RHO, ExpertReference, expert_reference, learner_front
from trainers.storage import CHECKPOINT, atomic_write, commit, load_checkpoint, stage, write_json

NEW_DATA = "New data available for training."
NO_COUNTER_EXAMPLE = "No counter-example found."
NO_NEW_DATA = "Counter-examples do not add new data."
T = TypeVar("T")
VALIDATION_STREAM = 1
"""Third word of the validation starts' seed, (seed, k, VALIDATION_STREAM)."""
DAGGER_STREAM = 2
"""Third word of the seed of DAgger's rollout starts in iteration k, (seed, k, DAGGER_STREAM)."""
FINAL_SEARCH_STREAM = 3
"""Third word of the seed of the final search in iteration k, (seed, k, FINAL_SEARCH_STREAM)."""
FALSIFICATION, VALIDATION, FINAL_SEARCH = "falsification", "validation", "final search"
"""Where an iteration's counter-examples came from (``IterationReport.source``)."""


@dataclass
class IterationReport:
    """The figures of one iteration of Algorithm 1, one row of ``report.json``."""

    iteration: int
    status: str
    dataset_size: int
    train_rmse: float | None
    val_rmse: float | None
    simulations: int
    counter_examples: int
    min_robustness: float | None
    coverage_x0: float
    visited_cells: int
    expert_solves: int
    expert_failures: int
    wall_time: float
    sigma: float | None = None
    front: dict[str, Any] | None = None
    validation_samples: int = 0
    validation_violations: int | None = None
    final_search_simulations: int = 0
    final_search_counter_examples: int | None = None
    final_search_min_robustness: float | None = None
    source: str | None = None
    """Which check found the counter-examples: falsification, validation or final search."""
    phases: dict[str, float] = dataclasses.field(default_factory=dict)
    epochs: int | None = None
    train_samples: int | None = None
    """Samples of the fit's training split; the rest of ``dataset_size`` validated it."""

    def summary(self) -> str:
        rmse = (
            "-"
            if self.train_rmse is None
            else f"{self.train_rmse:.4f}/{self.val_rmse:.4f} ({self.epochs} epochs)"
        )
        rho = "-" if self.min_robustness is None else f"{self.min_robustness:+.3f}"
        sigma = "-" if self.sigma is None else f"{self.sigma:.3f}"
        validated = (
            "-"
            if self.validation_violations is None
            else f"{self.validation_violations} of {self.validation_samples:,} violate"
        )
        searched = (
            "-"
            if self.final_search_counter_examples is None
            else f"{self.final_search_counter_examples} cex in {self.final_search_simulations:,}"
        )
        times = ", ".join(f"{name} {seconds:.0f}" for name, seconds in self.phases.items())
        return (
            f"iter {self.iteration} | data {self.dataset_size} | rmse train/val {rmse} | "
            f"sims {self.simulations} | expert failures {self.expert_failures} | "
            f"cex {self.counter_examples} | min rho {rho} | "
            f"validation {validated} | final search {searched} | "
            f"cex from {self.source or '-'} | "
            f"coverage {100 * self.coverage_x0:.1f}% of X0, {self.visited_cells} cells | "
            f"sigma {sigma} | {self.wall_time:.0f} s ({times}) | {self.status}"
        )


def _phase(name: str) -> Callable[[Callable[..., T]], Callable[..., T]]:
    """Time a :class:`Run` method as phase ``name`` of the iteration (:meth:`Run.timed`)."""

    def decorate(method: Callable[..., T]) -> Callable[..., T]:
        @functools.wraps(method)
        def timed(self: Run, *args: Any, **kwargs: Any) -> T:
            with self.timed(name):
                return method(self, *args, **kwargs)

        return timed

    return decorate


class Run:
    """The state of one training run and its directory: dataset, policy, report, checkpoint."""

    def __init__(self, config: Config, directory: Path, problem: Problem | None = None):
        self.config = config
        self.dir = directory
        self.problem = problem or make_problem(config.problem, **config.problem_kwargs)
        # Training's threads: 2 fitted 1.4x faster than 1 (18,201 samples, the same RMSE); the
        # network's rollouts run in NumPy (controller()), the expert's in worker processes.
        torch.set_num_threads(config.torch_threads)
        self.grid = StateGrid(self.problem.state_box, config.state_eps)
        self.observation_space, self.action_space = self.problem.spaces
        self.expert = self.problem.make_expert()
        # Where the expert's simulations run: the cluster of config.scheduler, which the
        # command line connects to (cegil_gym.executors.connect); None: joblib with n_jobs.
        self.executor: Executor | None = None
        self.dataset = Dataset.empty(self.observation_space.shape[0], self.action_space.shape[0])
        self.policy: BasePolicy | None = None
        self.iteration = 0
        self.history: list[IterationReport] = []
        self.starts = np.zeros((0, self.problem.state_dim))
        self.visited = np.zeros(0, dtype=np.int64)
        self.logger: Logger = configure(str(directory), ["csv", *_tensorboard()])
        self._expert_solves = 0
        self._expert_failures = 0
        self._falsified: FalsificationResult | None = None
        self._validated: Judgement | None = None
        self._final_searched: FalsificationResult | None = None
        self._source: str | None = None
        self._reference: ExpertReference | None = None
        self._phases: dict[str, float] = {}
        self.certificate: Certificate | None = None
        self.progress = sys.stdout.isatty() if config.progress is None else config.progress

    # -- the paper's helper functions -------------------------------------------------

    @property
    def workers(self) -> Executor:
        """Where the run's parallel work goes: the Dask cluster, else ``n_jobs`` processes."""
        return self.executor or JoblibExecutor(self.config.n_jobs)

    @_phase("expert")
    def sim_nominal(
        self, states: np.ndarray, previous_actions: np.ndarray | None = None
    ) -> list[Trajectory]:
        """``simNominal``: closed-loop traces of the expert from ``states``.

        With ``settle`` (the flying robot's default) a trace ends once the plant has held
        still for that many steps within one state-grid cell (:class:`~cegil_gym.rollout.Settle`,
        ``cegil_gym.case_studies.ROBOT_SETTINGS``): a stabilised plant's later states lie in
        the cells it has just visited, whose samples gridFilter drops.

        A trace whose expert solve fails (one of the problem's ``expert_failures``) keeps its
        steps before the failure (each of those is a solved, valid expert action); the
        failures are counted in the report.
        """
        traces = rollout(
            self.expert,
            self.problem,
            states,
            previous_actions=previous_actions,
            batched=False,
            n_jobs=self.config.n_jobs,
            executor=self.executor,
            progress=self.progress,
            catch=self.problem.expert_failures,
            settle=self._settle(),
        )
        self._expert_solves += sum(t.steps for t in traces)
        self._expert_failures += sum(t.failure is not None for t in traces)
        for start, trace in zip(states, traces, strict=True):
            if trace.failure is not None and trace.steps == 0:
                x0 = np.array2string(np.asarray(start), precision=4)
                print(f"the expert gave no action from x0 = {x0}: {trace.failure}", file=sys.stderr)
        self._visit(traces)
        return traces

    def _settle(self) -> Settle | None:
        """When ``simNominal`` ends a trace: ``settle`` steps within one cell's side (a fixed
        dimension of the box, whose state cannot move, does not count)."""
        if not self.config.settle:
            return None
        return Settle(
            np.where(self.grid.box.fixed, np.inf, self.grid.cell_side), self.config.settle
        )

    def grid_filter(self, data: Dataset) -> Dataset:
        """``gridFilter``: one sample per state-space cell, the first in order."""
        return data.subset(self.grid.grid_filter(self.states(data.obs)))

    def cover(self, data: Dataset) -> np.ndarray:
        """``Cover(D)``: the cells that hold data."""
        return self.grid.cover(self.states(data.obs))

    def states(self, observations: np.ndarray) -> np.ndarray:
        """The plant states x of observations (x, u_{k-1})."""
        return self.problem.split(observations)[0]

    def to_dataset(self, traces: Sequence[Trajectory]) -> Dataset:
        """The (observation, expert action) pairs of nominal traces, with fresh trace ids."""
        first = self.dataset.next_traj_id
        return Dataset(
            obs=np.concatenate([t.observations for t in traces]),
            actions=np.concatenate([t.actions for t in traces]),
            traj_id=np.concatenate([np.full(t.steps, first + i) for i, t in enumerate(traces)]),
            time=np.concatenate([np.arange(t.steps) * self.problem.control_period for t in traces]),
        )

    def controller(self) -> Policy:
        """The current network as falsification, validation, the certificate and sigma simulate
        it: its :func:`~trainers.policies.numpy_form`, the controller that would be deployed."""
        return numpy_form(self.policy)

    @_phase("falsification")
    def falsify(self) -> list[Trajectory]:
        """``falsify(N)``: counter-example traces of the current network, worst first."""
        self._falsified = self._search(self.config.budget, self.config.seed + self.iteration)
        return self._falsified.counter_examples

    @_phase("validation")
    def validate(self) -> list[Trajectory]:
        """Counter-examples among ``validation`` i.i.d. uniform starts of X0, worst first.

        Drawn from a stream of their own, (seed, k, VALIDATION_STREAM), so that they are
        neither the falsifier's nor the certificate's starts.
        """
        rng = np.random.default_rng((self.config.seed, self.iteration, VALIDATION_STREAM))
        self._validated = validate(
            self.controller(), self.problem, self.config.validation, rng, executor=self.workers,
            stop_at_violation=self.config.validation_stop,
        )  # fmt: skip
        return self._validated.counter_examples

    @_phase("final search")
    def final_search(self) -> list[Trajectory]:
        """The falsifier again with ``final_search`` simulations, on a seed stream of its own
        (seed, k, FINAL_SEARCH_STREAM): the last look for rare violations before "No
        counter-example found." that the falsifier's budget and the validation can miss."""
        seed = (self.config.seed, self.iteration, FINAL_SEARCH_STREAM)
        self._final_searched = self._search(self.config.final_search, seed)
        return self._final_searched.counter_examples

    def _search(self, budget: int, seed: int | tuple[int, ...]) -> FalsificationResult:
        """The run's falsifier on the current network; its starts count in the coverage."""
        result = falsify(
            self.controller(), self.problem, budget=budget, method=self.config.method,
            seed=seed, progress=self.progress,
        )  # fmt: skip
        self.starts = np.concatenate([self.starts, result.starts])
        return result

    def counter_examples(self) -> list[Trajectory]:
        """``falsify(N)``; if it finds nothing, the validation's uniform starts; if they are
        clean too, the final search. The first check that finds any is the iteration's
        ``source``."""
        checks = [(FALSIFICATION, self.falsify)]
        if self.config.validation:
            checks.append((VALIDATION, self.validate))
            if self.config.final_search:
                checks.append((FINAL_SEARCH, self.final_search))
        for source, check in checks:
            if cex := check():
                self._source = source
                return cex
        return []

    @property
    def cex_source(self) -> str | None:
        """Which check found this iteration's counter-examples (None: none has yet)."""
        return self._source

    def discard_checks(self) -> None:
        """Forget this iteration's falsification, validation, final search and phase times:
        what :meth:`record` would have written, for an iteration that is not recorded."""
        self._forget_checks()
        self._phases = {}

    def _forget_checks(self) -> None:
        self._falsified, self._validated, self._final_searched = None, None, None
        self._source = None

    def certify(self) -> Certificate:
        """The final policy's certificate on the held-out starts; its rho kept for the report."""
        certificate, judgement = certify(
            self.controller(),
            self.problem,
            self.config.certificate,
            confidence=self.config.confidence,
            executor=self.workers,
        )
        with atomic_write(self.dir / CERTIFICATE_RHO) as fh:
            np.savez(fh, robustness=judgement.robustness)
        self.certificate = certificate
        self.save()
        return certificate

    @_phase("training")
    def train(self, data: Dataset) -> BasePolicy:
        """``Train(D)``: fit the network to D by RMSE (validation split, early stopping).

        With ``warm_start`` (the default) the previous network goes on training on the
        aggregated data, as DAgger implementations usually do; a fresh network each iteration
        relearnt the whole map and often broke somewhere new (min rho -30 after -2.7 one
        iteration before), a warm one keeps what it got right. The first fit decays its lr
        along a cosine (``lr_schedule``): on seed 0's epsilon-net data 150 epochs reached a
        validation RMSE of 0.106, 300 at constant lr 0.110 in twice the time. Fewer epochs fit
        as well by that measure (0.178-0.180 at 50-100 epochs against 0.177 at 150, seed 0's
        first fit on the prefix-stable split), but their networks violated Phi(p_bar) from
        825-1,076 of 20,000 uniform starts of X0 against 310. A warm fit runs at
        ``warm_lr`` with ``warm_patience``: at the first fit's lr 1e-3, Adam's first steps
        threw the fitted network off (validation RMSE 0.056 -> 0.088), so a patience of 20
        epochs gave back the untrained network; at 3e-4 the fit of seed 0's second
        iteration took 49 instead of 88 epochs and ended lower (0.042 against 0.051). The
        warm patience is 10 epochs: seed 0's warm fits ran 24-71 epochs, the last 20 of each
        after its best (~0.35 s an epoch on 13,000 samples).
        """
        torch.manual_seed(self.config.seed + self.iteration)
        warm = self.config.warm_start and self.policy is not None
        policy = (
            copy.deepcopy(self.policy)
            if warm
            else make_policy(self.config.policy, self.observation_space, self.action_space)
        )
        self._fit = fit_policy(
            policy, data, batch_size=self.config.batch_size,
            seed=self.config.seed, progress=self.progress, prepare=not warm,
            epochs=self.config.warm_epochs if warm else self.config.epochs,
            lr=self.config.warm_lr if warm else self.config.lr,
            patience=self.config.warm_patience if warm else self.config.patience,
            schedule=self.config.warm_schedule if warm else self.config.lr_schedule,
        )  # fmt: skip
        return policy

    def _visit(self, traces: Sequence[Trajectory]) -> None:
        states = np.concatenate([t.states for t in traces])
        self.visited = np.union1d(self.visited, self.grid.cover(states))

    # -- checkpointing ----------------------------------------------------------------

    @contextmanager
    def timed(self, phase: str) -> Iterator[None]:
        """Add the wall time of the block to this iteration's ``phase`` (report.json, the line),
        then stop if a Ctrl-C came in the block and something swallowed it (:mod:`.stops`)."""
        started = time.perf_counter()
        try:
            yield
        finally:
            elapsed = time.perf_counter() - started
            self._phases[phase] = self._phases.get(phase, 0.0) + elapsed
        stops.check()

    def save(self) -> None:
        """Checkpoint the run all or nothing (:func:`trainers.storage.commit`): dataset, policy,
        state and report, then ``checkpoint.json`` with their SHA-256."""
        with self.timed("writing"):
            digests = {
                "dataset.npz": stage(self.dir, "dataset.npz", self.dataset.save),
                "state.npz": stage(self.dir, "state.npz", self._save_state),
            }
            if self.policy is not None:
                write = functools.partial(save_policy, self.policy)
                digests["policy.pt"] = stage(self.dir, "policy.pt", write)
        if self.history and not self.history[-1].phases:
            self.history[-1].phases = dict(self._phases)
        digests["report.json"] = stage(self.dir, "report.json", self._save_report)
        commit(self.dir, digests, {"iteration": self.iteration, "status": self.status})

    @property
    def status(self) -> str | None:
        """The last iteration's status, None before the first."""
        return self.history[-1].status if self.history else None

    def saved_iteration(self) -> int | None:
        """The iteration of the last checkpoint committed to disk, None before the first: what
        ``--resume`` goes on from, whatever this process has done since."""
        path = self.dir / CHECKPOINT
        return json.loads(path.read_text())["iteration"] if path.exists() else None

    def needs_certificate(self) -> bool:
        """Whether the run's final network still lacks the certificate its settings ask for."""
        return self.certificate is None and self.config.certificate > 0 and self.policy is not None

    def _save_state(self, path: Path) -> None:
        with atomic_write(path) as fh:
            np.savez(fh, starts=self.starts, visited=self.visited)

    def _save_report(self, path: Path) -> None:
        write_json(
            path,
            {
                "config": dataclasses.asdict(self.config),
                "iterations": [dataclasses.asdict(r) for r in self.history],
                "certificate": self.certificate.to_dict() if self.certificate else None,
            },
        )

    @classmethod
    def resume(cls, directory: Path, overrides: dict[str, Any]) -> Run:
        """Reload a run from its last checkpoint; ``overrides`` (e.g. k_max) replace settings.

        Its files are those ``checkpoint.json`` records, checked by SHA-256
        (:func:`trainers.storage.load_checkpoint`; a checkpoint written before it held hashes
        is loaded unchecked).

        :raises ValueError: no checkpoint, or a file that is not the checkpoint's.
        """
        if not (directory / CHECKPOINT).exists():
            raise ValueError(
                f"{directory} holds no finished iteration to resume (no {CHECKPOINT}); "
                "start a new run instead"
            )
        checkpoint = load_checkpoint(directory)
        report = json.loads((directory / "report.json").read_text())
        run = cls(Config(**{**report["config"], **overrides}), directory)
        run.iteration = checkpoint["iteration"]
        run.history = [IterationReport(**r) for r in report["iterations"]]
        for row in run.history:  # SB3's CSV logger starts a new file: write the rows back
            run._log(row)
        run.dataset = Dataset.load(directory / "dataset.npz")
        if (directory / "policy.pt").exists():
            run.policy = load_policy(directory / "policy.pt")
        with np.load(directory / "state.npz") as state:
            run.starts, run.visited = state["starts"], state["visited"]
        if report.get("certificate"):
            run.certificate = Certificate(**report["certificate"])
        return run

    def judge(self) -> tuple[float, dict[str, Any]]:
        """sigma(expert, N_k) and N_k's Pareto front, from the expert's judging starts.

        The expert's traces and front are computed once per run (cached in the run dir); the
        judging traces its failures cut short count in this iteration's ``expert_failures``.
        """
        if self._reference is None:
            self._reference = expert_reference(
                self.dir,
                self.problem,
                max_starts=self.config.judging,
                n_jobs=self.config.n_jobs,
                executor=self.executor,
            )
            self._expert_failures += self._reference.failures
        front = learner_front(self.controller(), self._reference.starts, self.problem)
        return similarity_from_fronts(self._reference.front, front), front.to_dict()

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

    def end_iteration(self, status: str, started: float, trained: bool) -> IterationReport:
        """Record the iteration, checkpoint it, then log it (progress.csv) and print its line."""
        report = self.record(status, started, trained)
        self.save()
        self._log(report)
        print(report.summary(), flush=True)
        self._phases = {}
        return report

    def record(self, status: str, started: float, trained: bool) -> IterationReport:
        """Append this iteration's figures to the report (not yet saved or printed)."""
        if trained:
            with self.timed("judging"):
                sigma, front = self.judge()
        else:
            sigma, front = None, None
        falsified, validated, searched = self._falsified, self._validated, self._final_searched
        report = IterationReport(
            iteration=self.iteration,
            status=status,
            dataset_size=len(self.dataset),
            train_rmse=self._fit.train_rmse if trained else None,
            val_rmse=self._fit.val_rmse if trained else None,
            epochs=self._fit.epochs_run if trained else None,
            train_samples=len(self._fit.train_index) if trained else None,
            simulations=falsified.simulations if falsified else 0,
            counter_examples=len(falsified.counter_examples) if falsified else 0,
            min_robustness=falsified.min_robustness if falsified else None,
            coverage_x0=coverage(self.problem.x0, self.config.fine_eps, self.starts),
            visited_cells=len(self.visited),
            expert_solves=self._expert_solves,
            expert_failures=self._expert_failures,
            wall_time=time.perf_counter() - started,
            sigma=sigma,
            front=front,
            validation_samples=len(validated.starts) if validated else 0,
            validation_violations=validated.violations if validated else None,
            final_search_simulations=searched.simulations if searched else 0,
            final_search_counter_examples=len(searched.counter_examples) if searched else None,
            final_search_min_robustness=searched.min_robustness if searched else None,
            source=self._source,
        )
        self.history.append(report)
        self.certificate = None  # it was for the previous network
        self._expert_solves, self._expert_failures = 0, 0
        self._forget_checks()
        return report


def _tensorboard() -> list[str]:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return []
    return ["tensorboard"]
