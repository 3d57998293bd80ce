"""STLMonitor on FlyingRobot-v0: the episode's verdict is the engine's verdict on its trace."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from cegil_gym.experts import FlyingRobotMPC
from cegil_gym.specs import flying_robot_requirement
from cegil_gym.stl import robustness
from cegil_gym.wrappers import STLMonitor

START = np.array([3.8, 3.8, 0.4, -0.5, 0.3, 0.1])


def coast(obs: np.ndarray) -> np.ndarray:
    """No thrust: the robot drifts and never stabilises, so Phi is violated."""
    return np.zeros((*obs.shape[:-1], 2), np.float32)


def run_episode(env: gym.Env, start: np.ndarray, policy=coast) -> tuple[dict, float, list[float]]:
    obs, _ = env.reset(options={"initial_state": start})
    rewards = []
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        rewards.append(reward)
        if terminated or truncated:
            return info, reward, rewards


@pytest.mark.parametrize("controller", ["expert", "coast"])
def test_episode_robustness_equals_engine_on_recorded_trace(controller):
    spec = flying_robot_requirement()
    env = STLMonitor(gym.make("FlyingRobot-v0"))
    policy = coast
    if controller == "expert":
        expert = FlyingRobotMPC()
        policy = lambda obs: expert.predict(obs)[0]  # noqa: E731
    info, _, _ = run_episode(env, START, policy)
    trace = env.trace
    assert trace.shape == (1 + 38 * 8, 6)
    np.testing.assert_array_equal(trace[0], START)
    expected = robustness(spec.formula, {"y": np.linalg.norm(trace, axis=1)}, 0.05, spec.default)
    assert info["stl"]["robustness"] == pytest.approx(expected, abs=1e-12)
    assert info["stl"]["violated"] == (expected < 0) == (controller == "coast")


def test_only_the_last_step_carries_the_verdict_and_reward_mode():
    env = STLMonitor(gym.make("FlyingRobot-v0"), reward="robustness")
    obs, _ = env.reset(options={"initial_state": START})
    _, reward, _, _, info = env.step(coast(obs))
    assert "stl" not in info and reward == 0.0
    info, last, rewards = run_episode(env, START)
    assert all(r == 0.0 for r in rewards[:-1])
    assert last == pytest.approx(info["stl"]["robustness"])


def test_params_change_the_verdict():
    lax = STLMonitor(gym.make("FlyingRobot-v0"), params={"s_ov": 20.0, "tau_tr": 15.2, "s_st": 5})
    strict = STLMonitor(gym.make("FlyingRobot-v0"), params={"s_st": 0.01, "tau_tr": 1.0})
    rho_lax = run_episode(lax, START)[0]["stl"]["robustness"]
    rho_strict = run_episode(strict, START)[0]["stl"]["robustness"]
    assert rho_lax > rho_strict


def test_bad_reward_mode():
    with pytest.raises(ValueError, match="reward must be one of"):
        STLMonitor(gym.make("FlyingRobot-v0"), reward="rho")


def test_under_a_sync_vector_env():
    envs = gym.make_vec(
        "FlyingRobot-v0", num_envs=2, vectorization_mode="sync", wrappers=[STLMonitor]
    )
    obs, _ = envs.reset(options={"initial_state": START})  # the same options reach both
    for _ in range(38):
        obs, _, terminated, truncated, info = envs.step(coast(obs))
    assert (terminated | truncated).all()
    assert info["_stl"].all() and info["stl"]["robustness"].shape == (2,)
    single = run_episode(STLMonitor(gym.make("FlyingRobot-v0")), START)[0]["stl"]["robustness"]
    np.testing.assert_allclose(info["stl"]["robustness"], single, rtol=0, atol=1e-12)
