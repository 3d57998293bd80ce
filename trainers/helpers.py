"""The paper's helper functions (``simNominal``, ``gridFilter``, ``Cover``, ``falsify``,
``Train``), bound to a run's problem, settings and workers.

Each returns its result; the work it did (expert solves, simulations, phase times, the fit)
goes into the :class:`~trainers.iteration.IterationWork` it is handed, the iteration's own
record, so that Algorithms 1-3 (:mod:`trainers.cegil`) read as the paper's lines.
"""

from __future__ import annotations

import copy
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.base_class import BasePolicy

from cegil_gym.executors import Executor
from cegil_gym.problems import Problem, margin_label
from cegil_gym.rollout import Policy, RolloutOptions, Settle, Trajectory, rollout
from cegil_gym.stl.mining import similarity_from_fronts
from trainers.certificate import judge, validate
from trainers.config import Config
from trainers.dataset import Dataset
from trainers.falsify import FalsificationResult, falsify
from trainers.grid import StateGrid
from trainers.iteration import (
    CERTIFICATE,
    FALSIFICATION,
    FINAL_SEARCH,
    VALIDATION,
    IterationWork,
)
from trainers.judging import ExpertReference, expert_reference, learner_front
from trainers.policies import fit_policy, judging_form, make_policy, outgrown

# Each random stream of a run is seeded (seed, k, STREAM), with a distinct non-zero stream word:
# no two runs, iterations or streams share a generator (``seed + k`` made seed 0's iteration 3
# seed 1's iteration 2), and none is the certificate's ``default_rng(12345)`` (a zero last word
# would be: ``SeedSequence(12345) == SeedSequence((12345, 0))``).
VALIDATION_STREAM = 1
"""Third word of the validation starts' seed, (seed, k, VALIDATION_STREAM)."""
DAGGER_STREAM = 2
"""Third word of the seed of DAgger's rollout starts in iteration k, (seed, k, DAGGER_STREAM)."""
FINAL_SEARCH_STREAM = 3
"""Third word of the seed of the final search in iteration k, (seed, k, FINAL_SEARCH_STREAM)."""
FALSIFY_STREAM = 4
"""Third word of the seed of the falsifier in iteration k, (seed, k, FALSIFY_STREAM)."""
INIT_STREAM = 5
"""Third word of torch's seed before iteration k's fit: the new network's initial weights."""
SPLIT_STREAM = 6
"""Third word of the fits' split and batch order, (seed, 0, SPLIT_STREAM): the same in every
iteration, so that a sample held out for early stopping stays held out as D grows."""
MIXTURE_STREAM = 7
"""Third word of the seed of DAgger's expert-or-learner draws in iteration k."""


def stream_seed(seed: int, k: int, stream: int) -> int:
    """One integer seed of the stream (seed, k, stream), for the APIs that take an int
    (``torch.manual_seed``, :func:`trainers.policies.fit_policy`)."""
    return int(np.random.SeedSequence((seed, k, stream)).generate_state(1, np.uint64)[0])


class Helpers:
    """The paper's helpers for one run: its problem, settings, state grid, expert and workers.

    :param directory: the run's directory, where the expert's judging traces are cached.
    :param executor: where the expert's simulations and the validation's batches run
        (:func:`cegil_gym.executors.connect` of the run's ``scheduler`` and ``n_jobs``).
    """

    def __init__(self, problem: Problem, config: Config, directory: Path, executor: Executor):
        self.problem, self.config, self.dir, self.executor = problem, config, directory, executor
        self.training = problem.with_margin(config.margin)
        """The problem with X0 inflated by ``margin``: where the epsilon-net, the falsifier,
        the validation and the final search sample. ``problem.x0`` stays the requirement's
        X0, which the certificate and sigma judge (docs/design.md, "The training margin")."""
        self.sampled = margin_label(config.margin)
        """The training set's name in the iteration line and the report: ``X0``, ``X0 + 5%``."""
        self.grid = StateGrid(problem.state_box, config.state_eps)
        self.expert = problem.make_expert()
        self.progress = sys.stdout.isatty() if config.progress is None else config.progress
        self._reference: ExpertReference | None = None

    def sim_nominal(
        self,
        states: np.ndarray,
        work: IterationWork,
        previous_actions: np.ndarray | None = None,
    ) -> list[Trajectory]:
        """``simNominal``: closed-loop traces of the expert from ``states``.

        With ``settle`` (the flying robot's default) a trace ends once the plant has held
        still for that many steps within one state-grid cell (:class:`~cegil_gym.rollout.Settle`):
        a stabilised plant's later states lie in the cells it has just visited, whose samples
        gridFilter drops. A trace whose expert solve fails (one of the problem's
        ``expert_failures``) keeps its steps before the failure; the failures are counted.
        """
        with work.timed("expert"):
            options = RolloutOptions(
                batched=False, progress=self.progress, catch=self.problem.expert_failures,
                settle=self._settle(),
            )  # fmt: skip
            traces = rollout(
                self.expert, self.problem, states, options,
                previous_actions=previous_actions, executor=self.executor,
            )  # fmt: skip
        work.expert(traces)
        self.visit(traces, work)
        for start, trace in zip(states, traces, strict=True):
            if trace.failure is not None and trace.steps == 0:
                x0 = np.array2string(np.asarray(start), precision=4)
                print(f"the expert gave no action from x0 = {x0}: {trace.failure}", file=sys.stderr)
        return traces

    def _settle(self) -> Settle | None:
        """When ``simNominal`` ends a trace: ``settle`` steps within one cell's side (a fixed
        dimension of the box, whose state cannot move, does not count)."""
        if not self.config.settle:
            return None
        return Settle(
            np.where(self.grid.box.fixed, np.inf, self.grid.cell_side), self.config.settle
        )

    def visit(self, traces: Sequence[Trajectory], work: IterationWork) -> None:
        """Count the cells of the state grid that ``traces`` pass through as visited."""
        work.visited.append(self.grid.cover(np.concatenate([t.states for t in traces])))

    def grid_filter(self, data: Dataset) -> Dataset:
        """``gridFilter``: one sample per state-space cell, the first in order."""
        return data.subset(self.grid.grid_filter(self.states(data.obs)))

    def cover(self, data: Dataset) -> np.ndarray:
        """``Cover(D)``: the cells that hold data."""
        return self.grid.cover(self.states(data.obs))

    def states(self, observations: np.ndarray) -> np.ndarray:
        """The plant states x of observations (x, u_{k-1})."""
        return self.problem.split(observations)[0]

    def to_dataset(self, traces: Sequence[Trajectory], after: Dataset | None = None) -> Dataset:
        """The (observation, expert action) pairs of ``traces``, with trace ids that follow
        those of ``after``'s."""
        first = after.next_traj_id if after is not None else 0
        return Dataset(
            obs=np.concatenate([t.observations for t in traces]),
            actions=np.concatenate([t.actions for t in traces]),
            traj_id=np.concatenate([np.full(t.steps, first + i) for i, t in enumerate(traces)]),
            time=np.concatenate([np.arange(t.steps) * self.problem.control_period for t in traces]),
        )

    def counter_examples(self, policy: BasePolicy, work: IterationWork) -> list[Trajectory]:
        """``falsify(N)``; if it finds nothing, ``validation`` i.i.d. uniform starts of X0; if
        they are clean too, the final search (the falsifier with ``final_search``
        simulations). Before them all, the starts a certificate found violating (``work.known``),
        replayed. The first check that finds any is the iteration's ``source``."""
        controller = judging_form(policy)
        checks = [(CERTIFICATE, self._replay)] if len(work.known) else []
        checks.append((FALSIFICATION, self._falsify))
        if self.config.validation.starts:
            checks.append((VALIDATION, self._validate))
            if self.config.falsify.final_search:
                checks.append((FINAL_SEARCH, self._final_search))
        for source, check in checks:
            with work.timed(source):
                cex = check(controller, work)
            if cex:
                work.source = source
                return cex
        return []

    def _replay(self, controller: Policy, work: IterationWork) -> list[Trajectory]:
        """The traces of the starts a certificate found violating, worst first."""
        work.replayed = judge(
            controller, self.problem, work.known, keep_counter_examples=True,
            executor=self.executor,
        )  # fmt: skip
        return work.replayed.counter_examples

    def _falsify(self, controller: Policy, work: IterationWork) -> list[Trajectory]:
        """``falsify(N)``: counter-example traces of the network, worst first."""
        seed = (self.config.seed, work.k, FALSIFY_STREAM)
        work.falsified = self._search(controller, self.config.falsify.budget, seed, work)
        return work.falsified.counter_examples

    def _validate(self, controller: Policy, work: IterationWork) -> list[Trajectory]:
        """Counter-examples among ``validation`` uniform starts of the training set (X0 and
        its margin), worst first, drawn from
        a stream of their own, (seed, k, VALIDATION_STREAM): neither the falsifier's nor the
        certificate's starts."""
        rng = np.random.default_rng((self.config.seed, work.k, VALIDATION_STREAM))
        work.validated = validate(
            controller, self.training, self.config.validation.starts, rng, executor=self.executor,
            stop_at_violation=self.config.validation.stop,
        )  # fmt: skip
        return work.validated.counter_examples

    def _final_search(self, controller: Policy, work: IterationWork) -> list[Trajectory]:
        """The falsifier again with ``final_search`` simulations on a stream of its own,
        (seed, k, FINAL_SEARCH_STREAM): the last look for rare violations before "No
        counter-example found." that the falsifier's budget and the validation can miss."""
        seed = (self.config.seed, work.k, FINAL_SEARCH_STREAM)
        work.final_searched = self._search(controller, self.config.falsify.final_search, seed, work)
        return work.final_searched.counter_examples

    def _search(
        self, controller: Policy, budget: int, seed: int | tuple[int, ...], work: IterationWork
    ) -> FalsificationResult:
        """The run's falsifier over the training set; its starts count in its coverage."""
        result = falsify(
            controller, self.training, budget=budget, method=self.config.falsify.method,
            seed=seed, progress=self.progress,
        )  # fmt: skip
        work.starts.append(result.starts)
        return result

    def train(self, policy: BasePolicy | None, data: Dataset, work: IterationWork) -> BasePolicy:
        """``Train(D)``: fit a network to D by RMSE (validation split, early stopping).

        With ``warm_start`` (the default) a copy of ``policy``, the previous network, goes on
        training with the ``warm_fit`` settings; otherwise, before the first, or when D has
        :func:`~trainers.policies.outgrown` its input scaling, a new network with the ``fit``
        settings.
        Why these defaults: docs/design.md, "Why the defaults are what they are".
        """
        torch.manual_seed(stream_seed(self.config.seed, work.k, INIT_STREAM))
        warm = self.config.warm_start and policy is not None and not outgrown(policy, data.obs)
        c = self.config
        learner = (
            copy.deepcopy(policy)
            if warm
            else make_policy(
                c.policy, *self.problem.spaces, **c.policy_kwargs(self.problem.state_names)
            )
        )
        fit = c.warm_fit if warm else c.fit
        with work.timed("training"):
            work.fit = fit_policy(
                learner, data, batch_size=c.batch_size, progress=self.progress,
                seed=stream_seed(c.seed, 0, SPLIT_STREAM), prepare=not warm, epochs=fit.epochs,
                lr=fit.lr, patience=fit.patience, schedule=fit.schedule,
            )  # fmt: skip
        return learner

    def judge(self, policy: BasePolicy, work: IterationWork) -> tuple[float, dict[str, Any]]:
        """sigma(expert, N_k) and N_k's Pareto front, from the expert's judging starts.

        The expert's traces and front are computed once per run (cached in the run dir); the
        judging traces its failures cut short count in this iteration's ``expert_failures``.
        """
        with work.timed("judging"):
            if self._reference is None:
                self._reference = expert_reference(
                    self.dir, self.problem, max_starts=self.config.judging,
                    executor=self.executor,
                )  # fmt: skip
                work.expert_failures += self._reference.failures
            front = learner_front(judging_form(policy), self._reference.starts, self.problem)
        return similarity_from_fronts(self._reference.front, front), front.to_dict()
