"""STLMonitor on FlyingRobot-v0: the episode's verdict is the engine's verdict on its trace."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from cegil_gym.flying_robot.expert import FlyingRobotMPC
from cegil_gym.flying_robot.requirement import flying_robot_requirement
from cegil_gym.stl import robustness
from cegil_gym.wrappers import STLMonitor, VectorSTLMonitor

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


def vector_monitor(num_envs: int, **make_kwargs) -> VectorSTLMonitor:
    envs = gym.make_vec(
        "FlyingRobot-v0", num_envs=num_envs, vectorization_mode="vector_entry_point", **make_kwargs
    )
    return VectorSTLMonitor(envs)


def single_episode(start: np.ndarray) -> tuple[float, np.ndarray]:
    """The single-env STLMonitor's verdict on a coasting episode from ``start``, its trace."""
    env = STLMonitor(gym.make("FlyingRobot-v0"))
    return run_episode(env, start)[0]["stl"]["robustness"], env.trace


def test_vector_monitor_judges_every_episode_as_the_single_monitor_does():
    """Four copies over 80 steps (NEXT_STEP autoreset): eight episodes, four terminated early
    and four truncated, first episodes and autoreset ones, each judged as STLMonitor judges a
    single env started where that episode started."""
    envs = vector_monitor(4)
    obs, _ = envs.reset(seed=0)
    starts = obs[:, :6].copy()  # where each copy's running episode started
    ended_before = np.zeros(4, bool)
    verdicts = []  # (copy, start, rho, violated, terminated, trace)
    for _ in range(80):
        obs, _, terminated, truncated, info = envs.step(coast(obs))
        starts[ended_before] = obs[ended_before, :6]  # this step was their reset
        ended_before = ended = terminated | truncated
        if not ended.any():
            assert "stl" not in info
            continue
        np.testing.assert_array_equal(info["_stl"], ended)
        stl = info["stl"]
        np.testing.assert_array_equal(stl["_robustness"], ended)
        np.testing.assert_array_equal(stl["_violated"], ended)
        for i in np.flatnonzero(ended):
            rho, violated = stl["robustness"][i], stl["violated"][i]
            verdicts.append((i, starts[i].copy(), rho, violated, terminated[i], envs.trace(i)))
        assert (stl["robustness"][~ended] == 0).all() and not stl["violated"][~ended].any()
    assert len(verdicts) == 8 and {i for i, *_ in verdicts} == {0, 1, 2, 3}
    assert sum(v[4] for v in verdicts) == 4  # terminated early; the others truncated
    assert len({tuple(v[1]) for v in verdicts}) == 8  # every episode from its own start
    for _, start, rho, violated, _, trace in verdicts:
        expected, expected_trace = single_episode(start)
        np.testing.assert_allclose(trace, expected_trace, rtol=0, atol=1e-9)
        assert rho == pytest.approx(expected, abs=1e-9)
        assert violated == (rho < 0)


def test_vector_monitor_gives_the_sync_forms_info():
    """The same starts under the sync form (STLMonitor in each copy) and the vector monitor:
    the same ``info["stl"]`` arrays and masks at every step."""
    sync = gym.make_vec(
        "FlyingRobot-v0", num_envs=3, vectorization_mode="sync", wrappers=[STLMonitor]
    )
    obs, _ = sync.reset(seed=[3, 4, 5])
    envs = vector_monitor(3)
    obs_vec, _ = envs.reset(options={"initial_state": obs[:, :6]})
    ends = 0
    for _ in range(38):
        obs, _, _, _, info = sync.step(coast(obs))
        obs_vec, _, _, _, info_vec = envs.step(coast(obs_vec))
        assert ("stl" in info) == ("stl" in info_vec)
        if "stl" not in info:
            continue
        ends += int(info["_stl"].sum())
        np.testing.assert_array_equal(info_vec["_stl"], info["_stl"])
        assert set(info_vec["stl"]) == set(info["stl"])
        for key, value in info["stl"].items():
            assert info_vec["stl"][key].dtype == value.dtype, key
            np.testing.assert_allclose(info_vec["stl"][key], value, rtol=0, atol=1e-9)
    assert ends == 3


def test_vector_monitor_without_autoreset_judges_only_the_reset_copies():
    """Under DISABLED a copy that ended stays silent until reset; a masked reset restarts only
    its copy, whose next episode is judged from its own start."""
    envs = vector_monitor(3, autoreset_mode=AutoresetMode.DISABLED)
    starts = np.array([START, [3.8, 3.8, -1.0, 0.6, -0.4, 0.3], [3.8, 3.8, 2.0, 1.2, 1.0, -0.5]])
    obs, _ = envs.reset(options={"initial_state": starts})
    rho = np.full(3, np.nan)
    for _ in range(38):
        obs, _, terminated, truncated, info = envs.step(coast(obs))
        if "stl" in info:
            rho[info["_stl"]] = info["stl"]["robustness"][info["_stl"]]
    assert (terminated | truncated).all()
    np.testing.assert_allclose(rho, [single_episode(s)[0] for s in starts], rtol=0, atol=1e-9)
    obs, _, terminated, truncated, info = envs.step(coast(obs))
    assert (terminated | truncated).all() and "stl" not in info  # ended copies stay silent

    again = np.array([3.8, 3.8, 0.1, 0.2, -0.3, 0.0])
    obs, _ = envs.reset(options={"initial_state": again, "reset_mask": [False, True, False]})
    np.testing.assert_array_equal(envs.trace(1), again[None])
    verdicts = []
    for _ in range(38):
        obs, _, _, _, info = envs.step(coast(obs))
        if "stl" in info:
            verdicts.append((info["_stl"].copy(), info["stl"]["robustness"][1]))
    ((mask, rho_again),) = verdicts
    np.testing.assert_array_equal(mask, [False, True, False])
    expected, expected_trace = single_episode(again)
    np.testing.assert_allclose(envs.trace(1), expected_trace, rtol=0, atol=1e-9)
    assert rho_again == pytest.approx(expected, abs=1e-9)


def test_vector_monitor_refuses_same_step_autoreset():
    envs = gym.make_vec(
        "FlyingRobot-v0",
        num_envs=2,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
    )
    with pytest.raises(ValueError, match="got SAME_STEP"):
        VectorSTLMonitor(envs)
