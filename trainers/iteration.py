"""One iteration of a training loop: the work it did (:class:`IterationWork`, filled in as the
paper's helpers run) and the row it leaves in ``report.json`` (:class:`IterationReport`)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cegil_gym import interrupts
from cegil_gym.rollout import Trajectory
from trainers.certificate import Judgement
from trainers.falsify import FalsificationResult
from trainers.policies import FitReport

FALSIFICATION, VALIDATION, FINAL_SEARCH = "falsification", "validation", "final search"
CERTIFICATE = "certificate"
"""Where an iteration's counter-examples came from (``IterationReport.source``): the
certificate's are the violating starts of the previous look (``IterationWork.known``)."""


@dataclass
class IterationWork:
    """What iteration ``k`` has done so far: the helpers of :mod:`trainers.helpers` add to it,
    the driver (:meth:`trainers.run.Run.learn`) turns it into the iteration's report."""

    k: int
    known: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    """Starts known to make the current network violate (a certificate's), replayed first."""
    started: float = field(default_factory=time.perf_counter)
    expert_solves: int = 0
    expert_failures: int = 0
    starts: list[np.ndarray] = field(default_factory=list)
    """Initial states simulated (the epsilon-net, the falsifier's): X0's coverage."""
    visited: list[np.ndarray] = field(default_factory=list)
    """Cells of the state grid that the expert's traces and the rollouts passed through."""
    fit: FitReport | None = None
    replayed: Judgement | None = None
    """The replay of ``known``, the previous certificate look's violating starts."""
    falsified: FalsificationResult | None = None
    validated: Judgement | None = None
    final_searched: FalsificationResult | None = None
    source: str | None = None
    phases: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def timed(self, phase: str) -> Iterator[None]:
        """Add the wall time of the block to ``phase`` (report.json, the line), then stop if a
        Ctrl-C came in the block and something swallowed it (:mod:`cegil_gym.interrupts`)."""
        started = time.perf_counter()
        try:
            yield
        finally:
            self.phases[phase] = self.phases.get(phase, 0.0) + time.perf_counter() - started
        interrupts.check()

    def expert(self, traces: Sequence[Trajectory], solves: int | None = None) -> None:
        """Count the expert's traces: their solves (default: their steps) and failures."""
        self.expert_solves += sum(t.steps for t in traces) if solves is None else solves
        self.expert_failures += sum(t.failure is not None for t in traces)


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
    certificate_counter_examples: int | None = None
    """Of the previous certificate look's violating starts replayed, those that still violate."""
    source: str | None = None
    """Which check found the counter-examples: the certificate (the previous look's violating
    starts), falsification, validation or final search."""
    phases: dict[str, float] = dataclasses.field(default_factory=dict)
    epochs: int | None = None
    train_samples: int | None = None
    """Samples of the fit's training split; the rest of ``dataset_size`` validated it."""
    sampled: str = "X0"
    """The set the epsilon-net, the falsifier, the validation and the final search sampled:
    X0, or X0 inflated by the run's margin (``X0 + 5%``); ``coverage_x0`` is of it."""

    @classmethod
    def of(cls, work: IterationWork, status: str, **figures: Any) -> IterationReport:
        """The report of ``work``, with the figures it does not hold (dataset size, coverage,
        visited cells, sigma and front) given; its phases are added once the iteration is
        written (:meth:`trainers.run.Run.learn`)."""
        fit, falsified, replayed = work.fit, work.falsified, work.replayed
        validated, searched = work.validated, work.final_searched
        return cls(
            iteration=work.k,
            status=status,
            train_rmse=fit.train_rmse if fit else None,
            val_rmse=fit.val_rmse if fit else None,
            epochs=fit.epochs_run if fit else None,
            train_samples=len(fit.train_index) if fit else None,
            simulations=falsified.simulations if falsified else 0,
            counter_examples=len(falsified.counter_examples) if falsified else 0,
            min_robustness=falsified.min_robustness if falsified else None,
            expert_solves=work.expert_solves,
            expert_failures=work.expert_failures,
            wall_time=time.perf_counter() - work.started,
            validation_samples=len(validated.starts) if validated else 0,
            validation_violations=validated.violations if validated else None,
            final_search_simulations=searched.simulations if searched else 0,
            final_search_counter_examples=len(searched.counter_examples) if searched else None,
            final_search_min_robustness=searched.min_robustness if searched else None,
            certificate_counter_examples=replayed.violations if replayed else None,
            source=work.source,
            **figures,
        )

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
        replayed = (
            ""
            if self.certificate_counter_examples is None
            else f"certificate's starts {self.certificate_counter_examples} cex | "
        )
        return (
            f"iter {self.iteration} | data {self.dataset_size} | rmse train/val {rmse} | "
            f"{replayed}sims {self.simulations} | expert failures {self.expert_failures} | "
            f"cex {self.counter_examples} | min rho {rho} | "
            f"validation {validated} | final search {searched} | "
            f"cex from {self.source or '-'} | "
            f"coverage {100 * self.coverage_x0:.1f}% of {self.sampled}, {self.visited_cells} "
            "cells | "
            f"sigma {sigma} | {self.wall_time:.0f} s ({times}) | {self.status}"
        )
