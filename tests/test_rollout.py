"""Closed-loop rollouts: the batched, serial and parallel paths agree."""

from __future__ import annotations

import numpy as np
import pytest

from cegil_gym.executors import IN_PROCESS, JoblibExecutor, connect, local
from cegil_gym.flying_robot.env import X0_HIGH, X0_LOW
from cegil_gym.flying_robot.expert import FlyingRobotMPC
from cegil_gym.problems import make_problem
from cegil_gym.rollout import (
    RolloutOptions,
    Settle,
    judged_states,
    label,
    rollout,
    trace_robustness,
)
from cegil_gym.stl import violated


class FullRoll:
    """Full roll torque: the quadrotor rolls past the state box's 1 rad within a second."""

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.tile(np.float32([0.0, 1.0, 0.0]), (len(obs), 1)), state


ROBOT = make_problem("FlyingRobot-v0")
QUADROTOR = make_problem("QuadRotor-v0")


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
    batched = rollout(Linear(), ROBOT, starts, RolloutOptions(robustness=True))
    single = rollout(Linear(), ROBOT, starts, RolloutOptions(robustness=True, batched=False))
    for b, s in zip(batched, single, strict=True):
        assert b.states.shape == (1 + 8 * b.steps, 6)
        np.testing.assert_allclose(b.states, s.states, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.observations, s.observations, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(b.actions, s.actions)
        assert b.robustness == pytest.approx(s.robustness, abs=1e-12, nan_ok=True)
        np.testing.assert_allclose(b.times, np.arange(len(b.states)) * ROBOT.dt)


def test_terminated_episodes_are_cut_where_they_leave_the_box():
    fast = np.array([[3.8, 3.8, 0.0, 1.6, 1.6, 0.0]])
    flee = Linear()
    flee.gain = np.zeros((8, 2))
    flee.gain[3] = 10.0  # full thrust along theta = 0 once moving right
    for path in (True, False):
        (t,) = rollout(flee, ROBOT, fast, RolloutOptions(batched=path))
        assert t.terminated and t.steps < 38
        assert np.abs(t.states[-1]).max() > 20 and np.abs(t.states[:-8]).max() <= 20


def test_an_episode_that_leaves_the_box_violates():
    # QuadRotor-v0's G[5, 5] would hold vacuously on the cut trace: NaN from the exit on.
    quad = QUADROTOR
    (t,) = rollout(FullRoll(), quad, np.zeros((1, 12)), RolloutOptions(robustness=True))
    assert t.terminated and t.steps < 50
    assert trace_robustness([t.states], quad)[0] == np.inf  # vacuous on the cut trace
    assert np.isnan(t.robustness) and violated(t.robustness)
    judged = judged_states(t, quad)
    assert judged.shape == (501, 12) and np.isnan(judged[len(t.states) :]).all()
    still = Linear()
    still.gain = np.zeros((8, 2))
    (kept,) = rollout(still, ROBOT, np.array([[3.8, 3.8, 0, 0, 0, 0]]))
    assert not kept.terminated and judged_states(kept, ROBOT) is kept.states


def test_observations_and_actions_line_up(starts):
    (t,) = rollout(Linear(), ROBOT, starts[:1], previous_actions=[[0.5, -0.5]])
    np.testing.assert_array_equal(t.observations[0], np.r_[starts[0], 0.5, -0.5])
    np.testing.assert_array_equal(t.observations[1:, 6:], t.actions[:-1])
    np.testing.assert_array_equal(t.observations[1:, :6], t.states[8:-1:8])


def test_expert_parallel_equals_serial(starts):
    expert = FlyingRobotMPC()
    serial = rollout(expert, ROBOT, starts[:4], RolloutOptions(batched=False))
    parallel = rollout(
        expert, ROBOT, starts[:4], RolloutOptions(batched=False), executor=JoblibExecutor(2)
    )
    for s, p in zip(serial, parallel, strict=True):
        np.testing.assert_allclose(p.states, s.states, rtol=0, atol=1e-9)


def test_where_to_run_is_one_executor() -> None:
    assert local(1) is IN_PROCESS and local(3) == JoblibExecutor(3)
    with connect(None) as here, connect(None, 2) as there:
        assert here is IN_PROCESS and there == JoblibExecutor(2)


class Counting:
    """A stateful expert: its action counts the calls since the episode's start."""

    def __init__(self) -> None:
        self.calls = 0

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        if episode_start is not None and np.asarray(episode_start).any():
            self.calls = 0
        self.calls += 1
        return np.array([self.calls, 0.0], dtype=np.float32), state


def test_expert_labels_are_the_same_here_and_in_workers(starts):
    """A labelling task starts an episode wherever it runs: in this process the expert's
    state from an earlier task does not carry over, as it does not into a worker's copy."""
    expert = Counting()
    expert.predict(starts[0])  # some state, pickled with it to the workers
    observations = [np.zeros((3, 8)), np.zeros((2, 8))]
    jobs = [(expert, obs, ROBOT.action_dim, ()) for obs in observations]
    here = list(IN_PROCESS.map(label, jobs))
    there = list(JoblibExecutor(2).map(label, jobs))
    for (a, _), (b, _) in zip(here, there, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(here[1][0][:, 0], [1, 2])


def test_ragged_robustness_equals_one_by_one(starts):
    traces = [t.states for t in rollout(Linear(), ROBOT, starts[:3])]
    traces[1] = traces[1][:100]
    together = trace_robustness(traces, ROBOT)
    alone = [trace_robustness([t], ROBOT)[0] for t in traces]
    np.testing.assert_allclose(together, alone, rtol=0, atol=1e-12)


def test_bad_previous_actions_shape(starts):
    with pytest.raises(ValueError, match=r"previous_actions must have shape \(2, 2\)"):
        rollout(Linear(), ROBOT, starts[:2], previous_actions=np.zeros((3, 2)))


def test_a_plant_that_holds_still_ends_its_episode_once_settled():
    coast = Linear()
    coast.gain = np.zeros((8, 2))  # no thrust: the robot keeps its velocity
    still = [3.8, 3.8, 0.0, 0.0, 0.0, 0.0]
    slow = [3.8, 3.8, 0.0, 0.2, 0.0, 0.0]  # 0.08 per step: 0.16 over two, inside a 0.2 cell
    fast = [3.8, 3.8, 0.0, 0.3, 0.0, 0.0]  # 0.24 over two steps
    starts = np.array([still, slow, fast])
    settle = Settle(np.full(6, 0.2), steps=2)
    whole = rollout(coast, ROBOT, starts, RolloutOptions(batched=False))
    for executor in (IN_PROCESS, JoblibExecutor(2)):
        options = RolloutOptions(batched=False, settle=settle)
        settled = rollout(coast, ROBOT, starts, options, executor=executor)
        assert [t.steps for t in settled] == [3, 3, 38]
        assert not any(t.terminated for t in settled)
        for s, w in zip(settled, whole, strict=True):
            np.testing.assert_array_equal(s.observations, w.observations[: s.steps])
            np.testing.assert_array_equal(s.states, w.states[: len(s.states)])


def test_settle_judges_the_last_steps_only():
    settle = Settle(np.array([0.2, 0.2]), steps=2)
    assert not settle([np.zeros(2), np.zeros(2)])  # fewer than steps + 1 states
    assert settle([np.array([5.0, 0.0]), np.zeros(2), np.array([0.1, 0.0]), np.zeros(2)])
    assert not settle([np.zeros(2), np.zeros(2), np.array([0.0, 0.2])])  # a whole cell apart
    with pytest.raises(ValueError, match="steps must be >= 1"):
        Settle(np.ones(2), steps=0)


def test_settle_refuses_what_needs_whole_episodes(starts):
    settle = Settle(np.full(6, 0.2), steps=2)
    with pytest.raises(ValueError, match="settle ends episodes early"):
        rollout(
            Linear(),
            ROBOT,
            starts[:1],
            RolloutOptions(batched=False, robustness=True, settle=settle),
        )
    with pytest.raises(ValueError, match="settle ends episodes early"):
        rollout(Linear(), ROBOT, starts[:1], RolloutOptions(settle=settle))
