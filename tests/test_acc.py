"""AdaptiveCruise-v0: the env and its twin, the requirement, the NMPC expert, the peers."""

from __future__ import annotations

import itertools
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from scipy.integrate import solve_ivp
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import cegil_gym
from cegil_gym.envs import AdaptiveCruiseEnv, AdaptiveCruiseVectorEnv
from cegil_gym.envs import adaptive_cruise_dynamics as acc
from cegil_gym.envs.adaptive_cruise import (
    PUBLISHED_X0_HIGH,
    PUBLISHED_X0_LOW,
    STATE_HIGH,
    STATE_LOW,
    X0_HIGH,
    X0_LOW,
)

START = np.array([100.0, 30.0, 0.0, 10.5, 28.0, 0.0])
FREE = (0, 1, 3, 4)
"""The dimensions of X0 that are intervals (the accelerations start at 0)."""


def corner_starts(low: np.ndarray = X0_LOW, high: np.ndarray = X0_HIGH) -> np.ndarray:
    """The 2^4 corners of X0 over x_lead, v_lead, x_ego, v_ego."""
    corners = np.tile(low, (2 ** len(FREE), 1))
    corners[:, FREE] = list(itertools.product(*((low[i], high[i]) for i in FREE)))
    return corners


def random_starts(n: int, seed: int, low: np.ndarray = X0_LOW, high: np.ndarray = X0_HIGH):
    """``n`` states drawn uniformly from X0."""
    return np.random.default_rng(seed).uniform(low, high, size=(n, acc.STATE_DIM))


# --------------------------------------------------------------------------------------------
# The environment


def test_gymnasium_env_checker() -> None:
    gym_check_env(gym.make("AdaptiveCruise-v0").unwrapped, skip_render_check=True)


def test_sb3_env_checker_without_warnings() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(gym.make("AdaptiveCruise-v0"), warn=True)


def test_registered_with_time_limit_and_module_prefix() -> None:
    env = gym.make("cegil_gym:AdaptiveCruise-v0")
    assert env.spec.max_episode_steps == cegil_gym.ACC_EPISODE_STEPS == 50
    env.reset(options={"initial_state": START})
    steps, done = 0, False
    while not done:
        _, _, terminated, truncated, info = env.step(np.zeros(1, np.float32))
        steps += 1
        done = terminated or truncated
    assert (steps, truncated, terminated) == (50, True, False)
    assert info["t"] == pytest.approx(5.0)


def test_reset_samples_x0_and_honours_options() -> None:
    env = gym.make("AdaptiveCruise-v0")
    starts = np.array([env.reset(seed=s)[0] for s in range(200)])
    assert starts.shape == (200, 7)
    assert np.all(starts[:, :6] >= X0_LOW) and np.all(starts[:, :6] <= X0_HIGH)
    assert np.all(starts[:, [2, 5, 6]] == 0)
    obs, info = env.reset(options={"initial_state": START, "previous_action": [0.5]})
    np.testing.assert_array_equal(obs, [*START, 0.5])
    np.testing.assert_array_equal(info["substates"], START[None])
    assert np.all(PUBLISHED_X0_LOW >= X0_LOW) and np.all(PUBLISHED_X0_HIGH <= X0_HIGH)


@pytest.mark.parametrize(("action", "a_ego"), [(1.0, 2.0), (-1.0, -3.0), (0.0, -0.5), (3.0, 2.0)])
def test_action_maps_onto_the_acceleration(action: float, a_ego: float) -> None:
    env = gym.make("AdaptiveCruise-v0")
    env.reset(options={"initial_state": START})
    obs, reward, _, _, info = env.step(np.array([action], np.float32))
    np.testing.assert_array_equal(info["a_ego"], [a_ego])
    assert obs[6] == np.clip(action, -1, 1)
    assert info["substates"].shape == (acc.N_SUBSTEPS, 6)
    np.testing.assert_array_equal(info["substates"][-1], obs[:6])
    d_rel, v_ego = obs[0] - obs[3], obs[4]
    shortfall = max(0.0, 10 + 1.4 * v_ego - d_rel)
    assert reward == pytest.approx(-(abs(v_ego - 30) + shortfall) * acc.TS)


def test_rk4_trajectory_error_over_the_episode() -> None:
    """The whole 5 s under random inputs, not restarted: global error < 1e-8 (measured 1e-9)."""
    actions = np.random.default_rng(1).uniform(-1, 1, size=(50, 1))
    env = AdaptiveCruiseEnv()
    env.reset(options={"initial_state": START})
    ours = np.array([env.step(a)[0][:6] for a in actions])
    a_ego = -0.5 + 2.5 * actions
    ref = [START]
    for a in a_ego:
        sol = solve_ivp(
            lambda _t, s, a=a: np.array(acc.rhs_components(s, a)),
            (0.0, acc.TS),
            ref[-1],
            rtol=1e-12,
            atol=1e-12,
            method="DOP853",
        )
        ref.append(sol.y[:, -1])
    assert np.abs(ours - np.array(ref[1:])).max() < 1e-8


def test_lead_car_brakes_with_drag() -> None:
    (_, dv, dg, *_), v = acc.rhs_components(START, [0.0]), START[1]
    assert dv == 0.0 and dg == pytest.approx(2 * -2.0 - 1e-4 * v**2)


def test_vector_env_equals_single_envs() -> None:
    n = 5
    rng = np.random.default_rng(2)
    starts = random_starts(n, seed=2)
    actions = rng.uniform(-1, 1, size=(50, n, 1)).astype(np.float32)
    venv = gym.make_vec("AdaptiveCruise-v0", num_envs=n, vectorization_mode="vector_entry_point")
    assert isinstance(venv.unwrapped, AdaptiveCruiseVectorEnv)
    vobs = [venv.reset(options={"initial_state": starts})[0]]
    vsub = []
    for a in actions:
        obs, _, _, _, info = venv.step(a)
        vobs.append(obs)
        vsub.append(info["substates"])
    for i in range(n):
        env = gym.make("AdaptiveCruise-v0")
        sobs = [env.reset(options={"initial_state": starts[i]})[0]]
        ssub = []
        for a in actions[:, i]:
            obs, _, _, _, info = env.step(a)
            sobs.append(obs)
            ssub.append(info["substates"])
        np.testing.assert_allclose(np.array(vobs)[:, i], sobs, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.array(vsub)[:, i], ssub, rtol=0, atol=1e-12)


def test_no_input_leaves_the_state_box_from_x0() -> None:
    """Full braking or full throttle from every corner of X0 stays in the box for 5 s."""
    starts = np.concatenate([corner_starts(), corner_starts()])
    actions = np.repeat([[-1.0], [1.0]], len(starts) // 2, axis=0)
    venv = AdaptiveCruiseVectorEnv(num_envs=len(starts), autoreset_mode="Disabled")
    venv.reset(options={"initial_state": starts})
    for _ in range(50):
        _, _, terminated, _, info = venv.step(actions)
        assert not terminated.any()
        inner = (info["substates"] > STATE_LOW + 1) & (info["substates"] < STATE_HIGH - 1)
        assert inner.all()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"initial_state": [100.0, 30.0]}, "initial_state must have 6 components"),
        (
            {"initial_state": [100.0, 30.0, 0, 10, np.nan, 0]},
            "initial_state[4] (v_ego) = nan is not finite",
        ),
        (
            {"initial_state": [100.0, 30.0, 0, 10, -1.0, 0]},
            "initial_state[4] (v_ego) = -1.0 is outside [0.0, 60.0]",
        ),
        ({"previous_action": [1.5]}, "previous_action[0] (a_prev) = 1.5 is outside [-1.0, 1.0]"),
        ({"initial_stat": START}, "unknown reset options ['initial_stat']"),
    ],
)
def test_bad_reset_options(options: dict, message: str) -> None:
    env = gym.make("AdaptiveCruise-v0")
    with pytest.raises(ValueError, match=re.escape(message)):
        env.reset(options=options)


def test_bad_vector_reset_names_the_env_row() -> None:
    states = np.stack([START, START])
    states[1, 0] = 2000.0
    with pytest.raises(
        ValueError, match=re.escape("initial_state[1, 0] (x_lead) = 2000.0 is outside")
    ):
        AdaptiveCruiseVectorEnv(num_envs=2).reset(options={"initial_state": states})


def test_bad_action_and_render_mode_raise() -> None:
    env = gym.make("AdaptiveCruise-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=re.escape("action[0] = nan is not finite")):
        env.step(np.array([np.nan]))
    with pytest.raises(ValueError, match=re.escape("action must have shape (1,), got (2,)")):
        env.step(np.zeros(2))
    with pytest.raises(ValueError, match="render_mode 'human' is not one of"):
        AdaptiveCruiseEnv(render_mode="human")


@pytest.mark.filterwarnings("ignore:.*not within the observation space")
def test_reversing_terminates() -> None:
    env = gym.make("AdaptiveCruise-v0")
    env.reset(options={"initial_state": [100.0, 30.0, 0.0, 10.0, 0.05, -3.0]})
    _, _, terminated, truncated, _ = env.step(np.array([-1.0], np.float32))
    assert terminated and not truncated
