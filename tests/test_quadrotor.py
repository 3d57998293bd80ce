"""QuadRotor-v0: the env and its twin, the published network's inputs, the requirement."""

from __future__ import annotations

import itertools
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
from cegil_gym.peers import ACTIVATIONS
from cegil_gym.quadrotor import dynamics as quad
from cegil_gym.quadrotor.env import PLANT, U_MAX, X0_HIGH, X0_LOW, QuadRotorEnv
from cegil_gym.quadrotor.peers import published_network
from cegil_gym.quadrotor.requirement import quadrotor_requirement, quadrotor_signals
from cegil_gym.quadrotor.vector import QuadRotorVectorEnv
from cegil_gym.stl import parse, robustness
from cegil_gym.stl.mining import check_monotone, mine_front

HOVER = np.r_[0.0, 0.0, 1.0, np.zeros(9)]
"""At rest at the target altitude: with u = 0 the thrust balances gravity."""
START = np.array([0.1, -0.2, 0.3, 0.2, -0.1, 0.3, 0.05, -0.1, 0.2, 0.1, -0.2, 0.05])
NETWORK = published_network()
SPEC = quadrotor_requirement()
DT = quad.TS / quad.N_SUBSTEPS
"""Sample period of the substep trace that the requirement is judged on."""


def x0_corners() -> np.ndarray:
    """The 2^6 corners of X0 over x1..x6."""
    corners = np.tile(X0_LOW, (64, 1))
    corners[:, :6] = list(itertools.product((-0.4, 0.4), repeat=6))
    return corners


def x0_starts(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(X0_LOW, X0_HIGH, size=(n, quad.STATE_DIM))


def network_loops(starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The published network's closed loops as the benchmark runs them (physical inputs,
    unclipped): states (B, 1 + 50 * 10, 12) at dt = 0.01 s from t = 0, inputs (B, 50, 3)."""
    x, trace, inputs = starts.copy(), [starts[:, None]], []
    for _ in range(cegil_gym.QUAD_EPISODE_STEPS):
        u = NETWORK(x)
        substates = quad.simulate_period(x, u)
        trace.append(substates)
        inputs.append(u)
        x = substates[:, -1]
    return np.concatenate(trace, axis=1), np.stack(inputs, axis=1)


def random_actions(rng: np.random.Generator, n: int, shape: tuple[int, ...] = ()) -> np.ndarray:
    return rng.uniform(-1, 1, size=(n, *shape, 3)).astype(np.float32)


# --------------------------------------------------------------------------------------------
# The environment


def test_gymnasium_env_checker() -> None:
    gym_check_env(gym.make("QuadRotor-v0").unwrapped, skip_render_check=True)


def test_sb3_env_checker_without_warnings() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(gym.make("QuadRotor-v0"), warn=True)


def test_registered_with_time_limit_and_module_prefix() -> None:
    env = gym.make("cegil_gym:QuadRotor-v0")
    assert env.spec.max_episode_steps == cegil_gym.QUAD_EPISODE_STEPS == 50
    obs, _ = env.reset(options={"initial_state": HOVER})
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        obs, _, terminated, truncated, info = env.step(np.zeros(3, np.float32))
        steps += 1
    assert (steps, truncated, terminated) == (50, True, False)
    assert info["t"] == pytest.approx(5.0)
    np.testing.assert_allclose(obs[:12], HOVER, atol=1e-12)  # hover is an equilibrium


def test_reset_samples_x0_and_honours_options() -> None:
    env = gym.make("QuadRotor-v0")
    starts = np.array([env.reset(seed=s)[0] for s in range(200)])
    assert starts.shape == (200, 15)
    assert np.all(starts[:, :12] >= X0_LOW) and np.all(starts[:, :12] <= X0_HIGH)
    assert np.all(starts[:, 6:] == 0)  # attitude, rates and the previous action
    obs, info = env.reset(options={"initial_state": START, "previous_action": [0.5, -0.25, 1]})
    np.testing.assert_array_equal(obs, np.r_[START, 0.5, -0.25, 1.0])
    assert info["t"] == 0.0
    np.testing.assert_array_equal(info["substates"], START[None])


def test_step_info_reward_and_clipping() -> None:
    env = gym.make("QuadRotor-v0")
    env.reset(options={"initial_state": START})
    obs, reward, terminated, _, info = env.step(np.array([2.0, -0.5, 0.25], np.float32))
    np.testing.assert_array_equal(info["u"], [20.0, -0.01, 0.005])
    np.testing.assert_array_equal(obs[12:], [1.0, -0.5, 0.25])
    assert info["substates"].shape == (quad.N_SUBSTEPS, 12) == (10, 12)
    np.testing.assert_array_equal(info["substates"][-1], obs[:12])
    assert reward == pytest.approx(-abs(obs[2] - 1.0) * quad.TS)
    assert info["t"] == pytest.approx(quad.TS) and not terminated


def test_positive_thrust_climbs_and_torques_turn() -> None:
    """At level attitude x3'' = u1 / m; u2 and u3 spin up roll and pitch rates."""
    d = quad.rhs_components(HOVER, (2.8, 0.027, -0.054))
    assert d[5] == pytest.approx(-2.8 / quad.M)  # x6 points down: x3' = -x6 at level
    assert (d[9], d[10]) == pytest.approx((0.5, -1.0))
    assert d[2] == 0.0 and d[11] == 0.0


@pytest.mark.parametrize(
    ("start", "action"),
    [
        (START, [0.3, -0.7, 0.9]),
        (HOVER, [1.0, 1.0, -1.0]),
        (np.r_[np.full(6, 0.4), np.zeros(6)], [-1.0, 0.0, 0.0]),
        (np.r_[np.full(6, -15.0), 0.9, -0.9, 3.0, 1.8, -1.9, 1.7], [-1.0, -1.0, 1.0]),
        (np.r_[np.full(6, 15.0), -0.9, 0.95, -3.0, -1.8, 1.9, -1.7], [1.0, 1.0, 1.0]),
    ],
    ids=["inside", "hover", "x0-corner", "box-corner-low", "box-corner-high"],
)
def test_rk4_matches_solve_ivp_over_a_held_period(start, action) -> None:
    """10 substeps: one period's error below 1e-7 anywhere in the box (measured: 1.2e-8 at
    worst over random box states with extreme inputs; 2e-7 with 5 substeps)."""
    env = QuadRotorEnv()
    env.reset(options={"initial_state": start})
    u = U_MAX * np.asarray(action)
    sol = solve_ivp(
        lambda _t, s: np.array(quad.rhs_components(s, u)),
        (0.0, quad.TS),
        start,
        rtol=1e-10,
        atol=1e-12,
        method="DOP853",
    )
    obs = env.step(np.asarray(action, np.float32))[0]
    assert np.abs(obs[:12] - sol.y[:, -1]).max() < 1e-7


def test_rk4_trajectory_error_under_the_published_network() -> None:
    """The whole 5 s closed loop of the benchmark, not restarted: global error below 1e-7."""
    start = x0_corners()[37]
    states, inputs = network_loops(start[None])
    ref = [start]
    for k in range(cegil_gym.QUAD_EPISODE_STEPS):
        u = inputs[0, k]
        sol = solve_ivp(
            lambda _t, s, u=u: np.array(quad.rhs_components(s, u)),
            (0.0, quad.TS),
            ref[-1],
            rtol=1e-10,
            atol=1e-12,
            method="DOP853",
        )
        ref.append(sol.y[:, -1])
    ours = states[0, :: quad.N_SUBSTEPS]
    assert np.abs(ours - np.array(ref)).max() < 1e-7


@pytest.mark.parametrize("kind", ["x0", "inside-the-box"])
def test_vector_env_equals_single_envs(kind: str) -> None:
    n = 4
    rng = np.random.default_rng(2)
    low, high = (X0_LOW, X0_HIGH) if kind == "x0" else (PLANT.state_low / 2, PLANT.state_high / 2)
    starts = rng.uniform(low, high, size=(n, 12))
    actions = random_actions(rng, 50, (n,))
    # Autoreset off: random torques may turn some out of the box, the single envs go on too.
    venv = gym.make_vec(
        "QuadRotor-v0", num_envs=n, vectorization_mode="vector_entry_point",
        autoreset_mode="Disabled",
    )  # fmt: skip
    assert isinstance(venv.unwrapped, QuadRotorVectorEnv)
    vobs = [venv.reset(options={"initial_state": starts})[0]]
    vsub, vterm, vu = [], [], []
    for a in actions:
        obs, _, term, _, info = venv.step(a)
        vobs.append(obs)
        vsub.append(info["substates"])
        vterm.append(term)
        vu.append(info["u"])
    for i in range(n):
        env = gym.make("QuadRotor-v0")
        sobs = [env.reset(options={"initial_state": starts[i]})[0]]
        ssub, sterm, su = [], [], []
        for a in actions[:, i]:
            obs, _, term, _, info = env.step(a)
            sobs.append(obs)
            ssub.append(info["substates"])
            sterm.append(term)
            su.append(info["u"])
        np.testing.assert_allclose(np.array(vobs)[:, i], sobs, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.array(vsub)[:, i], ssub, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(np.array(vu)[:, i], su)
        np.testing.assert_array_equal(np.array(vterm)[:, i], sterm)


@pytest.mark.parametrize(
    ("start", "action", "coordinate"),
    [
        (np.r_[np.zeros(7), 0.95, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0], 7),  # pitch past 1 rad
        (np.r_[np.zeros(6), -0.95, 0.0, 0.0, -1.0, 0.0, 0.0], [0.0, -1.0, 0.0], 6),  # roll
        (np.r_[0.0, 0.0, 19.9, 0.0, 0.0, -5.0, np.zeros(6)], [1.0, 0.0, 0.0], 2),  # altitude
        (np.r_[np.zeros(10), 1.99, 0.0], [0.0, 0.0, 1.0], 10),  # pitch rate
    ],
    ids=["pitch", "roll", "altitude", "pitch-rate"],
)
def test_leaving_the_state_box_terminates_inside_the_observation_space(
    start, action, coordinate
) -> None:
    env = gym.make("QuadRotor-v0")  # with Gymnasium's env checker
    env.reset(options={"initial_state": start})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        obs, _, terminated, truncated, _ = env.step(np.array(action, np.float32))
    assert terminated and not truncated
    assert abs(obs[coordinate]) > PLANT.state_high[coordinate]
    assert env.observation_space.contains(obs)
    venv = QuadRotorVectorEnv(num_envs=2)
    venv.reset(options={"initial_state": np.stack([start, HOVER])})
    _, _, vterminated, _, _ = venv.step(np.stack([action, np.zeros(3)]))
    np.testing.assert_array_equal(vterminated, [True, False])


def test_a_step_from_the_state_box_stays_in_the_observation_space() -> None:
    """Half the starts at the box's corners, where pitch is 1 rad and the rates 2 rad/s: one
    period never reaches the model's singularity at pitch pi/2 (env.py's bound: 1.32 rad)."""
    rng, n = np.random.default_rng(0), 4000
    starts = rng.uniform(PLANT.state_low, PLANT.state_high, size=(n, 12))
    corners = np.where(
        rng.integers(0, 2, size=starts.shape) == 1, PLANT.state_high, PLANT.state_low
    )
    starts[: n // 2] = corners[: n // 2]
    envs = QuadRotorVectorEnv(num_envs=n, autoreset_mode=AutoresetMode.DISABLED)
    envs.reset(options={"initial_state": starts})
    actions = rng.choice([-1.0, 1.0], size=(n, 3)).astype(np.float32)
    obs, *_ = envs.step(actions)
    assert np.abs(obs[:, 7]).max() < 1.32
    assert all(envs.single_observation_space.contains(o) for o in obs)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"initial_state": np.zeros(6)}, "initial_state must have 12 components"),
        (
            {"initial_state": np.r_[np.zeros(7), 1.2, np.zeros(4)]},
            "initial_state[7] (x8) = 1.2 is outside [-1.0, 1.0]",
        ),
        (
            {"initial_state": np.r_[np.zeros(11), np.nan]},
            "initial_state[11] (x12) = nan is not finite",
        ),
        (
            {"initial_state": np.r_[0.0, 0.0, -25.0, np.zeros(9)]},
            "initial_state[2] (x3) = -25.0 is outside [-20.0, 20.0]",
        ),
        (
            {"previous_action": [0.0, 0.0, 1.5]},
            "previous_action[2] (a3_prev) = 1.5 is outside [-1.0, 1.0]",
        ),
    ],
)
def test_bad_reset_options(options, message) -> None:
    env = gym.make("QuadRotor-v0")
    with pytest.raises(ValueError, match=re.escape(message)):
        env.reset(options=options)


def test_bad_vector_reset_names_the_env_row() -> None:
    venv = QuadRotorVectorEnv(num_envs=2)
    states = np.stack([START, START])
    states[1, 6] = 1.5
    with pytest.raises(ValueError, match=re.escape("initial_state[1, 6] (x7) = 1.5 is outside")):
        venv.reset(options={"initial_state": states})


# --------------------------------------------------------------------------------------------
# The published network


def test_published_network_reads_as_3_x_64_sigmoid() -> None:
    assert [w.shape for w in NETWORK.weights] == [(64, 12), (64, 64), (64, 64), (3, 64)]
    assert NETWORK.activations == ("sigmoid",) * 3 + ("Affine",)
    assert (NETWORK.offset, NETWORK.scale) == (0.0, 1.0)
    z = np.array([-800.0, -1.0, 0.0, 2.0, 800.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow in exp
        np.testing.assert_allclose(
            ACTIVATIONS["sigmoid"](z), [0.0, 1 / (1 + np.e), 0.5, 1 / (1 + np.exp(-2)), 1.0]
        )


def test_published_network_inputs_stay_within_the_bounds() -> None:
    """Its closed loops from X0's corners and 1,000 random starts (env.py's docstring: the
    maxima over 10,000 starts and the corners are at corners)."""
    _, corner_inputs = network_loops(x0_corners())
    peak = np.abs(corner_inputs).max(axis=(0, 1))
    np.testing.assert_allclose(peak, [15.1557, 9.088e-3, 2.764e-3], rtol=1e-3)
    _, inputs = network_loops(x0_starts(1000, seed=0))
    assert np.all(np.abs(inputs).max(axis=(0, 1)) <= peak)
    assert np.all(peak < 0.8 * U_MAX)


# --------------------------------------------------------------------------------------------
# The requirement


def rho(traces: np.ndarray, **valuation: float) -> np.ndarray:
    """rho(Phi(p)) of each trace (B, T, 12) -> (B,), p_bar unless overridden."""
    params = {**SPEC.default, **valuation}
    return np.atleast_1d(robustness(SPEC.formula, SPEC.signals(traces), DT, params))


@pytest.fixture(scope="module")
def network_traces() -> np.ndarray:
    """The published network's loops from X0's corners and 200 random starts."""
    return network_loops(np.vstack([x0_corners(), x0_starts(200, seed=1)]))[0]


def test_requirement_prints_and_parses_back() -> None:
    assert str(SPEC.formula) == "always[tau, 5](abs(x3 - 1) <= s)"
    assert parse(str(SPEC.formula)) == SPEC.formula
    assert SPEC.default == {"tau": 5.0, "s": 0.06}
    assert SPEC.directions == {"tau": 1, "s": 1}
    assert str(SPEC.instantiate()) == "always[5, 5](abs(x3 - 1) <= 0.06)"


def test_requirement_at_p_bar_is_the_benchmarks_band_at_5_s() -> None:
    t = np.arange(501) * DT
    states = np.zeros((2, 501, 12))
    states[:, :, 2] = 1 - 0.9 * np.exp(-t)  # climbs to 1 m: |x3(5) - 1| = 0.0061
    states[1, -1, 2] = 1.07  # out of the band at t = 5 only
    np.testing.assert_allclose(rho(states), [0.06 - 0.9 * np.exp(-5.0), -0.01])
    assert rho(states, tau=4.0)[0] == pytest.approx(0.06 - 0.9 * np.exp(-4.0))
    with pytest.raises(ValueError, match="12 components"):
        quadrotor_signals(np.zeros((5, 6)))


def test_a_trace_cut_before_5_s_satisfies_it_vacuously() -> None:
    """What the requirement module's docstring warns of: a terminated episode has no sample
    in [tau, 5], so whoever judges one must count it as a violation."""
    assert rho(np.zeros((1, 301, 12)))[0] == np.inf


def test_published_network_reaches_the_band_at_5_s(network_traces) -> None:
    """The benchmark's claim: from X0, 0.94 <= x3(5) <= 1.06 (measured: |x3(5) - 1| <= 0.014
    over 10,064 starts; every loop in the 0.06 band from 2.9 s on)."""
    assert rho(network_traces).min() > 0.045
    assert rho(network_traces, tau=3.0).min() > 0.0
    assert (rho(network_traces, s=0.01) < 0).any()  # a tighter band fails from some starts
    assert (rho(network_traces, tau=2.0) < 0).any()  # and so does an earlier settling time
    # not climbing at all: the quadrotor hovers where it started, 0.6 m or more below the band
    hover = np.repeat(x0_starts(5, seed=2)[:, None], 501, axis=1)
    assert (rho(hover) < -0.5).all()


def test_mining_the_published_networks_front(network_traces) -> None:
    traces = network_traces[::53]  # 5 of them
    assert check_monotone(SPEC, traces, DT)
    front = mine_front(SPEC, traces, DT, grid={"tau": np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])})
    assert front.bisected == "s" and not front.unsatisfiable.any()
    tau, s = front.points.T
    assert np.all(np.diff(s[np.argsort(tau)]) <= 0)  # a later settling time, a tighter band
    band_at_5 = np.abs(traces[:, -1, 2] - 1).max()
    assert s[tau == 5.0][0] == pytest.approx(band_at_5, abs=front.tol)
    band_from_0 = np.abs(traces[:, :, 2] - 1).max()
    assert s[tau == 0.0][0] == pytest.approx(band_from_0, abs=front.tol)
    assert not front.is_false([5.0, 0.06]) and front.is_false([0.0, 0.06])
