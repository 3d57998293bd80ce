"""FlyingRobot-v0 and its vectorised twin: API conformance, physics, reproducibility, errors."""

from __future__ import annotations

import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from gymnasium.vector import AutoresetMode
from scipy.integrate import solve_ivp
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import cegil_gym
from cegil_gym.flying_robot.dynamics import TS, rhs_components
from cegil_gym.flying_robot.env import X0_HIGH, X0_LOW, FlyingRobotEnv
from cegil_gym.flying_robot.vector import FlyingRobotVectorEnv
from cegil_gym.problems import make_problem

START = np.array([3.8, 3.8, 0.5, -0.3, 1.2, 0.1])


def random_actions(rng: np.random.Generator, n: int, shape: tuple[int, ...] = ()) -> np.ndarray:
    return rng.uniform(-1, 1, size=(n, *shape, 2)).astype(np.float32)


def test_gymnasium_env_checker():
    gym_check_env(gym.make("FlyingRobot-v0").unwrapped, skip_render_check=True)


def test_sb3_env_checker_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(gym.make("FlyingRobot-v0"), warn=True)


def test_registered_with_time_limit_and_module_prefix():
    env = gym.make("cegil_gym:FlyingRobot-v0")
    assert env.spec.max_episode_steps == cegil_gym.EPISODE_STEPS == 38
    env.reset(options={"initial_state": [3.8, 3.8, 0, 0, 0, 0]})  # at rest: no thrust, no drift
    steps = 0
    truncated = terminated = False
    while not (truncated or terminated):
        _, _, terminated, truncated, info = env.step(np.zeros(2, np.float32))
        steps += 1
    assert (steps, truncated, terminated) == (38, True, False)
    assert info["t"] == pytest.approx(15.2)


def test_same_seed_same_episode():
    def episode(seed: int) -> np.ndarray:
        env = gym.make("FlyingRobot-v0")
        env.action_space.seed(seed)
        obs = [env.reset(seed=seed)[0]]
        for _ in range(10):
            obs.append(env.step(env.action_space.sample())[0])
        return np.array(obs)

    np.testing.assert_array_equal(episode(3), episode(3))
    assert not np.array_equal(episode(3)[0], episode(4)[0])


def test_reset_samples_x0_and_honours_options():
    env = gym.make("FlyingRobot-v0")
    starts = np.array([env.reset(seed=s)[0] for s in range(200)])
    assert np.all(starts[:, :6] >= X0_LOW) and np.all(starts[:, :6] <= X0_HIGH)
    assert np.all(starts[:, 6:] == 0)
    obs, info = env.reset(options={"initial_state": START, "previous_action": [0.5, -0.25]})
    np.testing.assert_array_equal(obs, np.concatenate([START, [0.5, -0.25]]))
    np.testing.assert_array_equal(info["substates"], START[None])


def test_step_info_reward_and_clipping():
    env = gym.make("FlyingRobot-v0")
    env.reset(options={"initial_state": START})
    obs, reward, _, _, info = env.step(np.array([2.0, -0.5], np.float32))
    np.testing.assert_array_equal(info["thrust"], [3.0, -1.5])
    np.testing.assert_array_equal(obs[6:], [1.0, -0.5])
    assert info["substates"].shape == (8, 6)
    np.testing.assert_array_equal(info["substates"][-1], obs[:6])
    assert reward == pytest.approx(-np.linalg.norm(obs[:6]) * TS)
    assert info["t"] == pytest.approx(TS)


def test_rk4_matches_solve_ivp_over_an_episode():
    rng = np.random.default_rng(0)
    env = FlyingRobotEnv()
    env.reset(options={"initial_state": START})
    actions = random_actions(rng, 38)
    x = START.copy()
    worst = 0.0
    for a in actions:
        thrust = 3.0 * a.astype(np.float64)
        sol = solve_ivp(
            lambda _t, s, u=thrust: np.array(rhs_components(s, u)),
            (0.0, TS),
            x,
            rtol=1e-10,
            atol=1e-12,
            method="DOP853",
        )
        x = sol.y[:, -1]
        obs = env.step(a)[0]
        worst = max(worst, float(np.abs(obs[:6] - x).max()))
        x = obs[:6]  # compare step by step from the same state: local error of one period
    assert worst < 1e-5


def test_rk4_trajectory_error_over_15_s():
    """The whole 15 s trajectory, not restarted: global error stays below 1e-5."""
    rng = np.random.default_rng(1)
    actions = 3.0 * random_actions(rng, 38).astype(np.float64)
    env = FlyingRobotEnv()
    env.reset(options={"initial_state": START})
    ours = np.array([env.step(a / 3.0)[0][:6] for a in actions])

    def f(t: float, s: np.ndarray) -> np.ndarray:
        return np.array(rhs_components(s, actions[min(int(t / TS), 37)]))

    ref = [START]
    for k in range(38):
        sol = solve_ivp(
            f,
            (k * TS, (k + 1) * TS),
            ref[-1],
            rtol=1e-10,
            atol=1e-12,
            method="DOP853",
            first_step=1e-4,
        )
        ref.append(sol.y[:, -1])
    assert np.abs(ours - np.array(ref[1:])).max() < 1e-5


@pytest.mark.parametrize("dynamics", ["differential", "paper-literal"])
def test_vector_env_equals_single_envs(dynamics):
    n = 5
    rng = np.random.default_rng(2)
    starts = rng.uniform(X0_LOW, X0_HIGH, size=(n, 6))
    actions = random_actions(rng, 38, (n,))
    # Autoreset off: random thrusts push some robots out of the box, the single envs go on too.
    venv = gym.make_vec(
        "FlyingRobot-v0",
        num_envs=n,
        vectorization_mode="vector_entry_point",
        dynamics=dynamics,
        autoreset_mode="Disabled",
    )
    assert isinstance(venv.unwrapped, FlyingRobotVectorEnv)
    vobs = [venv.reset(options={"initial_state": starts})[0]]
    vsub = []
    for a in actions:
        obs, _, _, _, info = venv.step(a)
        vobs.append(obs)
        vsub.append(info["substates"])
    for i in range(n):
        env = gym.make("FlyingRobot-v0", dynamics=dynamics)
        sobs = [env.reset(options={"initial_state": starts[i]})[0]]
        ssub = []
        for a in actions[:, i]:
            obs, _, _, _, info = env.step(a)
            sobs.append(obs)
            ssub.append(info["substates"])
        np.testing.assert_allclose(np.array(vobs)[:, i], sobs, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.array(vsub)[:, i], ssub, rtol=0, atol=1e-12)


def test_vector_env_resets_per_env_and_autoresets_next_step():
    venv = FlyingRobotVectorEnv(num_envs=3, max_episode_steps=2)
    starts = np.stack([START, START + 0.1, START - 0.1])
    venv.reset(seed=0, options={"initial_state": starts})
    before = venv.step(np.zeros((3, 2)))[0]
    obs, _ = venv.reset(
        options={"initial_state": np.zeros((3, 6)), "reset_mask": np.array([False, True, False])}
    )
    np.testing.assert_array_equal(obs[1, :6], 0.0)
    np.testing.assert_array_equal(obs[[0, 2]], before[[0, 2]])
    # env 1 restarted, so it truncates one step after the others
    _, _, _, trunc, _ = venv.step(np.zeros((3, 2)))
    np.testing.assert_array_equal(trunc, [True, False, True])
    obs, reward, term, trunc, info = venv.step(np.zeros((3, 2)))
    assert not term.any()
    np.testing.assert_array_equal(info["_substates"], [False, True, False])
    np.testing.assert_array_equal(reward[[0, 2]], 0.0)
    assert np.all((obs[[0, 2], :6] >= X0_LOW) & (obs[[0, 2], :6] <= X0_HIGH))
    np.testing.assert_array_equal(trunc, [False, True, False])


def test_vector_env_autoreset_disabled_keeps_stepping():
    venv = FlyingRobotVectorEnv(
        num_envs=2, max_episode_steps=1, autoreset_mode=AutoresetMode.DISABLED
    )
    venv.reset(options={"initial_state": START})
    first = venv.step(np.zeros((2, 2)))[0]
    second, _, _, trunc, info = venv.step(np.zeros((2, 2)))
    assert trunc.all() and info["_substates"].all()
    assert not np.array_equal(first, second)


def test_angular_acceleration_depends_on_sum_or_difference():
    x = START
    lit = [rhs_components(x, u, "paper-literal")[5] for u in ([1.0, 2.0], [2.0, 1.0], [0.0, 3.0])]
    dif = [rhs_components(x, u, "differential")[5] for u in ([1.0, 2.0], [2.0, 3.0], [-1.0, 0.0])]
    assert lit[0] == pytest.approx(lit[1]) == pytest.approx(lit[2]) == pytest.approx(0.6)
    assert dif[0] == pytest.approx(dif[1]) == pytest.approx(dif[2]) == pytest.approx(-0.2)
    # through the env: same sum (literal) or same difference (differential), same turn
    for dynamics, pair in (
        ("paper-literal", ([0.1, 0.3], [0.3, 0.1])),
        ("differential", ([0.1, 0.3], [0.5, 0.7])),
    ):
        omegas = []
        for a in pair:
            env = FlyingRobotEnv(dynamics=dynamics)
            env.reset(options={"initial_state": START})
            omegas.append(env.step(np.array(a))[0][5])
        assert omegas[0] == pytest.approx(omegas[1], abs=1e-12)


def test_rgb_array_frames():
    pytest.importorskip("pygame")
    env = gym.make("FlyingRobot-v0", render_mode="rgb_array")
    env.reset(options={"initial_state": START})
    a = env.render()
    env.reset(options={"initial_state": [-2.0, 1.0, 2.0, 0, 0, 0]})
    b = env.render()
    assert a.shape == b.shape and a.shape[2] == 3 and a.dtype == np.uint8
    assert not np.array_equal(a, b)
    frames = FlyingRobotVectorEnv(num_envs=2, render_mode="rgb_array")
    frames.reset(seed=0)
    assert len(frames.render()) == 2
    env.close()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"initial_state": [3.8, 3.8, 0.0]}, "initial_state must have 6 components"),
        (
            {"initial_state": [3.8, 3.8, np.nan, 0, 0, 0]},
            "initial_state[2] (theta) = nan is not finite",
        ),
        (
            {"initial_state": [3.8, 25.0, 0, 0, 0, 0]},
            "initial_state[1] (x2) = 25.0 is outside [-20.0, 20.0]",
        ),
        (
            {"previous_action": [0.0, -1.5]},
            "previous_action[1] (a2_prev) = -1.5 is outside [-1.0, 1.0]",
        ),
        ({"initial_stat": START}, "unknown reset options ['initial_stat']"),
    ],
)
def test_bad_reset_options(options, message):
    env = gym.make("FlyingRobot-v0")
    with pytest.raises(ValueError, match=re.escape(message)):
        env.reset(options=options)


def test_bad_vector_reset_names_the_env_row():
    venv = FlyingRobotVectorEnv(num_envs=2)
    states = np.stack([START, START])
    states[1, 4] = -30.0
    with pytest.raises(
        ValueError, match=re.escape("initial_state[1, 4] (x2dot) = -30.0 is outside")
    ):
        venv.reset(options={"initial_state": states})


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_raises(bad):
    env = gym.make("FlyingRobot-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=re.escape(f"action[1] = {bad} is not finite")):
        env.step(np.array([0.0, bad]))
    venv = FlyingRobotVectorEnv(num_envs=2)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=re.escape(f"action[0, 1] = {bad} is not finite")):
        venv.step(np.array([[0.0, bad], [0.0, 0.0]]))


def test_wrong_action_shape_raises():
    env = gym.make("FlyingRobot-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=re.escape("action must have shape (2,), got (3,)")):
        env.step(np.zeros(3))


def test_unknown_dynamics_raises():
    with pytest.raises(ValueError, match="unknown dynamics 'literal'"):
        FlyingRobotEnv(dynamics="literal")


def test_leaving_the_state_box_terminates_inside_the_observation_space():
    env = gym.make("FlyingRobot-v0")  # with Gymnasium's env checker, which warned here
    env.reset(options={"initial_state": [19.9, 0.0, 0.0, 5.0, 0.0, 0.0]})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        obs, _, terminated, truncated, _ = env.step(np.array([1.0, 1.0], np.float32))
    assert terminated and not truncated
    assert obs[0] > 20 and env.observation_space.contains(obs)


@pytest.mark.parametrize("env_id", ["FlyingRobot-v0", "AdaptiveCruise-v0"])
def test_a_step_from_the_state_box_stays_in_the_observation_space(env_id):
    problem = make_problem(env_id)
    box, rng, n = problem.state_box, np.random.default_rng(0), 2000
    starts = rng.uniform(box.low, box.high, size=(n, box.dim))
    corners = np.where(rng.integers(0, 2, size=starts.shape) == 1, box.high, box.low)
    starts[: n // 2] = corners[: n // 2]  # half the starts at corners of the box, half inside
    envs = gym.make_vec(
        env_id, num_envs=n, vectorization_mode="vector_entry_point",
        autoreset_mode=AutoresetMode.DISABLED,
    )  # fmt: skip
    envs.reset(
        options={"initial_state": starts, "previous_action": np.zeros((n, problem.action_dim))}
    )
    actions = rng.choice([-1.0, 1.0], size=(n, problem.action_dim)).astype(np.float32)
    obs, *_ = envs.step(actions)
    assert all(envs.single_observation_space.contains(o) for o in obs)
