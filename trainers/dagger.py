"""Classic DAgger (Ross et al., 2011) on CEGIL's machinery: the baseline it is compared with."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BasePolicy

from cegil_gym.rollout import Policy, RolloutOptions, Trajectory, label, rollout
from trainers.cegil import epsilon_net_data
from trainers.certificate import uniform_starts
from trainers.dataset import Dataset
from trainers.helpers import DAGGER_STREAM, MIXTURE_STREAM, Helpers
from trainers.iteration import IterationWork
from trainers.run import NEW_DATA, NO_COUNTER_EXAMPLE, Algorithm, StepResult
from trainers.state import LoopState


@dataclass(frozen=True)
class ExponentialBeta:
    """DAgger's mixing schedule: the expert plays with probability beta_k = base^(k-1) in
    iteration k (1 in the first, then decaying), Ross et al.'s usual choice."""

    base: float

    def __call__(self, k: int) -> float:
        return self.base ** (k - 1)


class _Mixture:
    """DAgger's pi_k: the expert's action with probability beta, else the learner's.

    ``expert_solves`` counts the expert's actions it played, so that the run's count of
    expert solves includes them; a failed solve raises through, for the rollout to end that
    episode as in ``simNominal``.
    """

    def __init__(
        self, expert: Policy, learner: BasePolicy, beta: float, seed: tuple[int, ...]
    ) -> None:
        self.expert, self.learner, self.beta = expert, learner, beta
        self.rng = np.random.default_rng(seed)
        self.expert_solves = 0

    def predict(
        self,
        obs: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        if self.rng.uniform() < self.beta:
            played = self.expert.predict(obs, episode_start=episode_start)
            self.expert_solves += 1
            return played
        return self.learner.predict(obs, deterministic=True)


def label_with_expert(
    paper: Helpers, traces: Sequence[Trajectory], data: Dataset, work: IterationWork
) -> Dataset:
    """DAgger's labelling: the expert's action at every observation the traces visited, as
    samples that follow ``data``'s traces.

    An observation whose solve fails (one of the problem's ``expert_failures``) gets no
    label: as in ``simNominal`` it is left out, counted in the report, and the run goes on.
    """
    m, catch = paper.problem.action_dim, paper.problem.expert_failures
    jobs = [(paper.expert, t.observations, m, catch) for t in traces]
    labels = list(paper.executor.map(label, jobs))
    solved = np.concatenate([ok for _, ok in labels])
    work.expert_solves += int(solved.sum())
    work.expert_failures += int((~solved).sum())
    relabelled = [
        dataclasses.replace(t, actions=actions)
        for t, (actions, _) in zip(traces, labels, strict=True)
    ]
    # Left out after to_dataset, which gives each sample its time on the trace.
    return paper.to_dataset(relabelled, after=data).subset(solved)


def dagger_step(state: LoopState, paper: Helpers, work: IterationWork) -> StepResult:
    """One iteration of classic DAgger (Ross et al., 2011), the baseline for CEGIL.

    Iteration 1 is CEGIL's, without the grid filter: expert traces from the epsilon-net of X0
    (behaviour cloning). Iteration k > 1 rolls out pi_k = beta_k expert + (1 - beta_k)
    learner (:class:`ExponentialBeta` of ``dagger_beta``) from ``dagger_rollouts`` uniform
    starts in X0, labels every visited observation with the expert, aggregates everything (no
    grid filter) and retrains. Each iteration then runs the same checks as CEGIL on the new
    network, only to report a status and stop on success.
    """
    if len(state.dataset) == 0:
        data = epsilon_net_data(paper, work, filtered=False)
    else:
        data = Dataset.concat(state.dataset, dagger_data(state, paper, work))
    policy = paper.train(state.policy, data, work)
    status = NEW_DATA if paper.counter_examples(policy, work) else NO_COUNTER_EXAMPLE
    return StepResult(status, data, policy)


DAGGER = Algorithm("dagger", dagger_step, checks_each_network=True)


def dagger_data(state: LoopState, paper: Helpers, work: IterationWork) -> Dataset:
    """Iteration k's expert labels of pi_k's rollouts from fresh uniform starts of X0 (inflated
    by the run's ``margin``)."""
    config, k = paper.config, work.k
    # A stream per iteration: a resumed run draws the starts an uninterrupted one draws.
    rng = np.random.default_rng((config.seed, k, DAGGER_STREAM))
    starts = uniform_starts(paper.training.x0, config.dagger_rollouts, rng)
    work.starts.append(starts)
    beta = ExponentialBeta(config.dagger_beta)(k)
    mixture = _Mixture(paper.expert, state.policy, beta, (config.seed, k, MIXTURE_STREAM))
    catch = paper.problem.expert_failures
    # In this process: the mixture draws from its own generator, step after step.
    traces = rollout(mixture, paper.problem, starts, RolloutOptions(batched=False, catch=catch))
    work.expert(traces, solves=mixture.expert_solves)
    paper.visit(traces, work)
    return label_with_expert(paper, traces, state.dataset, work)
