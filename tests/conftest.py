"""Shared fixtures: one small but real training run, reused by the tests that read run dirs."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from cegil_gym.executors import Executor
from cegil_gym.problems import Problem
from cegil_gym.rollout import Policy
from cegil_gym.wrappers import STLMonitor
from trainers.quick import QUICK_TRAINER_FLAGS

# A test run started in the background by a non-interactive shell (nohup, `cmd &`, some CI
# runners) inherits SIGINT ignored, and the Ctrl-C tests then see their interrupts vanish.
# Python's handler here also un-ignores it for the trainers they start: exec resets a caught
# signal to its default, where Python installs its handler, but keeps an ignored one ignored.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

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


def _worker_pid(index: int) -> tuple[int, int]:
    """One task of :func:`assert_map_draws_lazily`: its index and the process that ran it."""
    time.sleep(0.05)
    return index, os.getpid()


def assert_map_draws_lazily(executor: Executor, tasks: int = 200, stop_after: int = 3) -> None:
    """``executor.map`` draws tasks as workers free up: a task iterable that ends once
    ``stop_after`` results are read ends the map after a few more, in order, and the same
    worker processes run the next map (joblib aborting a map restarts its workers)."""
    read: list[tuple[int, int]] = []

    def draw() -> Iterator[tuple[int]]:
        for index in range(tasks):
            if len(read) >= stop_after:
                return
            yield (index,)

    for result in executor.map(_worker_pid, draw()):
        read.append(result)
    indices = [index for index, _ in read]
    assert indices == list(range(len(read)))
    assert stop_after <= len(read) <= stop_after + 8 * executor.workers
    again = {pid for _, pid in executor.map(_worker_pid, [(i,) for i in range(20)])}
    assert again <= {pid for _, pid in read}
