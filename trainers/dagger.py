"""Classic DAgger (Ross et al., 2011) on CEGIL's machinery: the baseline it is compared with."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BasePolicy

from cegil_gym.rollout import Policy, Trajectory, label, rollout
from trainers.certificate import uniform_starts
from trainers.dataset import Dataset
from trainers.grid import get_init_samples
from trainers.run import DAGGER_STREAM, NEW_DATA, NO_COUNTER_EXAMPLE, Run


class _Mixture:
    """DAgger's pi_k: the expert's action with probability beta, else the learner's.

    ``expert_solves`` counts the expert's actions it played, so that the run's count of
    expert solves includes them (issue 16 measured them at ~8% of DAgger's solves); a failed
    solve raises through, for the rollout to end that episode as in ``simNominal``.
    """

    def __init__(self, expert: Policy, learner: BasePolicy, beta: float, seed: int) -> None:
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


def label_with_expert(run: Run, traces: Sequence[Trajectory]) -> Dataset:
    """DAgger's labelling: the expert's action at every observation the traces visited.

    An observation whose solve fails (one of the problem's ``expert_failures``) gets no
    label: as in ``simNominal`` it is left out, counted in the report, and the run goes on.
    """
    m, catch = run.problem.action_dim, run.problem.expert_failures
    labels = list(run.workers.map(label, [(run.expert, t.observations, m, catch) for t in traces]))
    solved = np.concatenate([ok for _, ok in labels])
    run._expert_solves += int(solved.sum())
    run._expert_failures += int((~solved).sum())
    relabelled = [
        dataclasses.replace(t, actions=actions)
        for t, (actions, _) in zip(traces, labels, strict=True)
    ]
    # Left out after to_dataset, which gives each sample its time on the trace.
    return run.to_dataset(relabelled).subset(solved)


def dagger(run: Run) -> str:
    """Classic DAgger (Ross et al., 2011) on the same machinery, the baseline for CEGIL.

    Iteration 1 is CEGIL's: expert traces from the epsilon-net of X0 (behaviour cloning).
    Iteration k > 1 rolls out pi_k = beta^(k-1) expert + (1 - beta^(k-1)) learner from
    ``dagger_rollouts`` uniform starts in X0, labels every visited observation with the
    expert, aggregates everything (no grid filter) and retrains. Each iteration then runs the
    same falsification as CEGIL, only to report a status and stop on success.
    """
    status = run.history[-1].status if run.history else NEW_DATA
    while status == NEW_DATA and run.iteration < run.config.k_max:
        run.iteration += 1
        started = time.perf_counter()
        if len(run.dataset) == 0:
            starts = get_init_samples(run.problem.x0, run.config.eps)
            run.starts = np.concatenate([run.starts, starts])
            run.dataset = run.to_dataset(run.sim_nominal(starts))
        else:
            beta = run.config.dagger_beta ** (run.iteration - 1)
            # A stream per iteration: a resumed run draws the starts an uninterrupted one draws.
            rng = np.random.default_rng((run.config.seed, run.iteration, DAGGER_STREAM))
            starts = uniform_starts(run.problem.x0, run.config.dagger_rollouts, rng)
            run.starts = np.concatenate([run.starts, starts])
            mixture = _Mixture(run.expert, run.policy, beta, run.config.seed + run.iteration)
            catch = run.problem.expert_failures
            traces = rollout(mixture, run.problem, starts, batched=False, catch=catch)
            run._expert_solves += mixture.expert_solves
            run._expert_failures += sum(t.failure is not None for t in traces)
            run._visit(traces)
            run.dataset = Dataset.concat(run.dataset, label_with_expert(run, traces))
        run.policy = run.train(run.dataset)
        status = NEW_DATA if run.counter_examples() else NO_COUNTER_EXAMPLE
        run.end_iteration(status, started, trained=True)
    return status
