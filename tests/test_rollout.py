"""Closed-loop rollouts: the batched, serial and parallel paths agree."""

from __future__ import annotations

import numpy as np
import pytest

from cegil_gym.envs import X0_HIGH, X0_LOW
from cegil_gym.experts import FlyingRobotMPC
from cegil_gym.problems import make_problem
from cegil_gym.rollout import rollout, trace_robustness

ROBOT = make_problem("FlyingRobot-v0")


class Linear:
    """A cheap batched policy: a fixed linear map of the observation, clipped."""

    def __init__(self, seed: int = 0):
        self.gain = np.random.default_rng(seed).normal(scale=0.05, size=(8, 2))

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.clip(obs @ self.gain, -1, 1).astype(np.float32), state


@pytest.fixture(scope="module")
def starts() -> np.ndarray:
    return np.random.default_rng(0).uniform(X0_LOW, X0_HIGH, size=(6, 6))


def test_batched_equals_single(starts):
    batched = rollout(Linear(), ROBOT, starts, robustness=True)
    single = rollout(Linear(), ROBOT, starts, robustness=True, batched=False)
    for b, s in zip(batched, single, strict=True):
        assert b.states.shape == (1 + 8 * b.steps, 6)
        np.testing.assert_allclose(b.states, s.states, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.observations, s.observations, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(b.actions, s.actions)
        assert b.robustness == pytest.approx(s.robustness, abs=1e-12)
        np.testing.assert_allclose(b.times, np.arange(len(b.states)) * ROBOT.dt)


def test_terminated_episodes_are_cut_where_they_leave_the_box():
    fast = np.array([[3.8, 3.8, 0.0, 1.6, 1.6, 0.0]])
    flee = Linear()
    flee.gain = np.zeros((8, 2))
    flee.gain[3] = 10.0  # full thrust along theta = 0 once moving right
    for path in (True, False):
        (t,) = rollout(flee, ROBOT, fast, batched=path)
        assert t.terminated and t.steps < 38
        assert np.abs(t.states[-1]).max() > 20 and np.abs(t.states[:-8]).max() <= 20


def test_observations_and_actions_line_up(starts):
    (t,) = rollout(Linear(), ROBOT, starts[:1], previous_actions=[[0.5, -0.5]])
    np.testing.assert_array_equal(t.observations[0], np.r_[starts[0], 0.5, -0.5])
    np.testing.assert_array_equal(t.observations[1:, 6:], t.actions[:-1])
    np.testing.assert_array_equal(t.observations[1:, :6], t.states[8:-1:8])


def test_expert_parallel_equals_serial(starts):
    expert = FlyingRobotMPC()
    serial = rollout(expert, ROBOT, starts[:4], batched=False)
    parallel = rollout(expert, ROBOT, starts[:4], batched=False, n_jobs=2)
    for s, p in zip(serial, parallel, strict=True):
        np.testing.assert_allclose(p.states, s.states, rtol=0, atol=1e-9)


def test_ragged_robustness_equals_one_by_one(starts):
    traces = [t.states for t in rollout(Linear(), ROBOT, starts[:3])]
    traces[1] = traces[1][:100]
    together = trace_robustness(traces, ROBOT)
    alone = [trace_robustness([t], ROBOT)[0] for t in traces]
    np.testing.assert_allclose(together, alone, rtol=0, atol=1e-12)


def test_bad_previous_actions_shape(starts):
    with pytest.raises(ValueError, match=r"previous_actions must have shape \(2, 2\)"):
        rollout(Linear(), ROBOT, starts[:2], previous_actions=np.zeros((3, 2)))
