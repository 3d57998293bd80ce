"""Classic DAgger (Ross et al., 2011) on CEGIL's machinery: the baseline it is compared with."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
from stable_baselines3.common.base_class import BasePolicy

from cegil_gym.executors import JoblibExecutor
from cegil_gym.rollout import Policy, Trajectory, rollout
from trainers.dataset import Dataset
from trainers.grid import get_init_samples
from trainers.run import NEW_DATA, NO_COUNTER_EXAMPLE, Run


class _Mixture:
    """DAgger's pi_k: the expert's action with probability beta, else the learner's."""

    def __init__(self, expert: Policy, learner: BasePolicy, beta: float, seed: int):
        self.expert, self.learner, self.beta = expert, learner, beta
        self.rng = np.random.default_rng(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        if self.rng.uniform() < self.beta:
            return self.expert.predict(obs, episode_start=episode_start)
        return self.learner.predict(obs, deterministic=True)


def label_with_expert(run: Run, traces: Sequence[Trajectory]) -> Dataset:
    """DAgger's labelling: the expert's action at every observation the traces visited."""
    obs = [t.observations for t in traces]
    executor = run.executor or JoblibExecutor(run.config.n_jobs)
    labels = list(executor.map(_expert_actions, [(run.expert, o) for o in obs]))
    run._expert_solves += sum(len(o) for o in obs)
    relabelled = [
        Trajectory(t.times, t.states, t.observations, a, t.terminated)
        for t, a in zip(traces, labels, strict=True)
    ]
    return run.to_dataset(relabelled)


def _expert_actions(expert: Policy, observations: np.ndarray) -> np.ndarray:
    return np.array([expert.predict(o)[0] for o in observations], dtype=np.float64)


def dagger(run: Run) -> str:
    """Classic DAgger (Ross et al., 2011) on the same machinery, the baseline for CEGIL.

    Iteration 1 is CEGIL's: expert traces from the epsilon-net of X0 (behaviour cloning).
    Iteration k > 1 rolls out pi_k = beta^(k-1) expert + (1 - beta^(k-1)) learner from
    ``dagger_rollouts`` uniform starts in X0, labels every visited observation with the
    expert, aggregates everything (no grid filter) and retrains. Each iteration then runs the
    same falsification as CEGIL, only to report a status and stop on success.
    """
    status = run.history[-1].status if run.history else NEW_DATA
    rng = np.random.default_rng(run.config.seed)
    while status == NEW_DATA and run.iteration < run.config.k_max:
        run.iteration += 1
        started = time.perf_counter()
        if len(run.dataset) == 0:
            starts = get_init_samples(run.problem.x0, run.config.eps)
            run.starts = np.concatenate([run.starts, starts])
            run.dataset = run.to_dataset(run.sim_nominal(starts))
        else:
            beta = run.config.dagger_beta ** (run.iteration - 1)
            starts = rng.uniform(
                run.problem.x0.low,
                run.problem.x0.high,
                (run.config.dagger_rollouts, run.problem.state_dim),
            )
            run.starts = np.concatenate([run.starts, starts])
            mixture = _Mixture(run.expert, run.policy, beta, run.config.seed + run.iteration)
            traces = rollout(mixture, run.problem, starts, batched=False)
            run._visit(traces)
            run.dataset = Dataset.concat(run.dataset, label_with_expert(run, traces))
        run.policy = run.train(run.dataset)
        status = NEW_DATA if run.counter_examples() else NO_COUNTER_EXAMPLE
        run.end_iteration(status, started, trained=True)
    return status
