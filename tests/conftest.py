"""Shared fixtures: one small but real training run, reused by the tests that read run dirs."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from benchmarks.common import QUICK_TRAINER_FLAGS
from cegil_gym.problems import Problem
from cegil_gym.rollout import Policy
from cegil_gym.wrappers import STLMonitor

TINY_RUN = [*QUICK_TRAINER_FLAGS, "--no-progress"]
"""Trainer flags of a run that takes seconds: 12 expert traces, a short falsification."""


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """A finished two-iteration CEGIL run: (its directory, the trainer's exit code)."""
    from trainers.cegil_dagger import main

    output = tmp_path_factory.mktemp("runs")
    code = main([*TINY_RUN, "--output-dir", str(output)])
    (directory,) = output.iterdir()
    return directory, code


def monitored_episode(policy: Policy, problem: Problem, start: np.ndarray) -> STLMonitor:
    """``policy``'s episode from ``start``, one step at a time in ``gym.make`` under STLMonitor:
    a reference that shares nothing with the batched rollouts the code under test runs."""
    env = STLMonitor(gym.make(problem.env_id, **problem.env_kwargs), problem=problem)
    obs, _ = env.reset(options={"initial_state": start})
    terminated = truncated = False
    while not (terminated or truncated):
        action, _ = policy.predict(obs, deterministic=True)
        obs, _, terminated, truncated, _ = env.step(action)
    return env
