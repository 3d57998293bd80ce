"""AdaptiveCruise-v0: the env and its twin, the requirement, the NMPC expert, the peers."""

from __future__ import annotations

import itertools
import pickle
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from scipy.integrate import solve_ivp
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import cegil_gym
from cegil_gym.adaptive_cruise import dynamics as acc
from cegil_gym.adaptive_cruise.env import (
    PLANT,
    PUBLISHED_X0_HIGH,
    PUBLISHED_X0_LOW,
    STATE_HIGH,
    STATE_LOW,
    X0_HIGH,
    X0_LOW,
    AdaptiveCruiseEnv,
)
from cegil_gym.adaptive_cruise.expert import AdaptiveCruiseMPC
from cegil_gym.adaptive_cruise.peers import ACC_PEERS, acc_peer
from cegil_gym.adaptive_cruise.requirement import acc_signals, adaptive_cruise_requirement
from cegil_gym.adaptive_cruise.vector import AdaptiveCruiseVectorEnv
from cegil_gym.experts import ExpertFailure
from cegil_gym.peers import PolarNetwork
from cegil_gym.specs import PSTLParameter, PSTLSpec
from cegil_gym.stl import parse, robustness
from cegil_gym.stl.mining import check_monotone, mine_front

START = np.array([100.0, 30.0, 0.0, 10.5, 28.0, 0.0])
FREE = (0, 1, 3, 4)
"""The dimensions of X0 that are intervals (the accelerations start at 0)."""
DT = acc.TS / acc.N_SUBSTEPS
"""Sample period of the substep trace that the requirement is judged on."""
SPEC = adaptive_cruise_requirement()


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


def test_reversing_terminates() -> None:
    env = gym.make("AdaptiveCruise-v0")
    env.reset(options={"initial_state": [100.0, 30.0, 0.0, 10.0, 0.05, -3.0]})
    _, _, terminated, truncated, _ = env.step(np.array([-1.0], np.float32))
    assert terminated and not truncated


# --------------------------------------------------------------------------------------------
# Closed loops and the requirement


def closed_loop(policy, starts: np.ndarray) -> np.ndarray:
    """States of a policy's closed loops from a batch of starts, at dt = 0.01 s incl. t = 0.

    :return: shape (B, 1 + 50 * 10, 6).
    """
    x, action = starts.copy(), np.zeros((len(starts), acc.ACTION_DIM))
    trace = [x[:, None]]
    for step in range(cegil_gym.ACC_EPISODE_STEPS):
        obs = np.concatenate([x, action], axis=1)
        action, _ = policy.predict(obs, episode_start=np.full(len(x), step == 0))
        action = PLANT.check_action(action, (len(x),))
        substates = acc.simulate_period(x, PLANT.control(action))
        trace.append(substates)
        x = substates[:, -1]
    return np.concatenate(trace, axis=1)


def requirement_robustness(trace: np.ndarray) -> np.ndarray:
    """rho(Phi(p_bar)) of each trace, (B, T, 6) -> (B,)."""
    return np.atleast_1d(robustness(SPEC.formula, SPEC.signals(trace), DT, SPEC.default))


def test_requirement_prints_and_parses_back() -> None:
    assert str(SPEC.formula) == "always[0, 5](d_rel - t_gap * v_ego >= d_default)"
    assert parse(str(SPEC.formula)) == SPEC.formula
    assert SPEC.default == {"d_default": 10.0, "t_gap": 1.4}
    assert SPEC.directions == {"d_default": -1, "t_gap": -1}
    assert str(SPEC.instantiate()) == "always[0, 5](d_rel - 1.4 * v_ego >= 10)"


def test_constant_braking_satisfies_the_requirement_at_the_corners() -> None:
    """The reference the expert is measured against: full braking keeps rho > 3.8."""

    class Brake:
        def predict(self, obs, **_):
            return -np.ones((len(obs), 1)), None

    rho = requirement_robustness(closed_loop(Brake(), corner_starts()))
    assert rho.min() == pytest.approx(3.80, abs=0.01)


@pytest.mark.parametrize(
    ("formula", "parameters", "message"),
    [
        ("G (d_rel - t_gap * t_gap * v_ego >= 0)", ("t_gap",), "t_gap * t_gap is not linear"),
        ("G (abs(d_rel - t_gap) >= 0)", ("t_gap",), "abs(d_rel - t_gap) is not linear"),
        ("G (d_rel >= 10)", ("t_gap",), "parameters ['t_gap'] do not occur"),
    ],
)
def test_spec_rejects_nonlinear_or_unused_parameters(
    formula: str, parameters: tuple[str, ...], message: str
) -> None:
    params = tuple(PSTLParameter(p, 1.0, 0.0, 3.0, -1) for p in parameters)
    with pytest.raises(ValueError, match=re.escape(message)):
        PSTLSpec(parse(formula), params, acc_signals)


def test_mining_a_satisfied_trace_gives_a_monotone_front() -> None:
    """d_rel = 80 m at v_ego = 30 m/s throughout: valid iff d_default + 30 t_gap <= 80."""
    states = np.tile([100.0, 30.0, 0.0, 20.0, 30.0, 0.0], (501, 1))
    assert SPEC.robustness(states, DT) == pytest.approx(80 - 10 - 1.4 * 30)
    front = mine_front(SPEC, states[None], DT, grid=9)
    assert front.bisected == "t_gap" and not front.unsatisfiable.any()
    d_default, t_gap = front.points.T
    np.testing.assert_allclose(t_gap, np.minimum((80 - d_default) / 30, 3.0), atol=front.tol)
    assert np.all(np.diff(t_gap[np.argsort(d_default)]) <= 0)
    assert not front.is_false([10.0, 1.4]) and front.is_false([40.0, 2.0])
    assert check_monotone(SPEC, states[None], DT)


# --------------------------------------------------------------------------------------------
# The expert


@pytest.fixture(scope="module")
def expert() -> AdaptiveCruiseMPC:
    return AdaptiveCruiseMPC()


@pytest.mark.parametrize(
    "starts", [corner_starts(), random_starts(20, seed=0)], ids=["corners", "random"]
)
def test_expert_satisfies_the_requirement(expert: AdaptiveCruiseMPC, starts: np.ndarray) -> None:
    trace = closed_loop(expert, starts)
    assert trace.shape == (len(starts), 501, 6)
    rho = requirement_robustness(trace)
    assert rho.min() > 3.0, f"rho {rho}"
    assert expert.stats.failures == 0


@pytest.mark.slow
def test_expert_satisfies_the_requirement_on_1000_starts(expert: AdaptiveCruiseMPC) -> None:
    """1,000 uniform starts of the training X0 (measured: min rho 4.03, ~4.5 min)."""
    rho = requirement_robustness(closed_loop(expert, random_starts(1000, seed=1)))
    assert rho.min() > 3.0, f"min rho {rho.min()}"


def test_expert_in_env_is_warm_started() -> None:
    env = gym.make("AdaptiveCruise-v0")
    expert = AdaptiveCruiseMPC()
    obs, _ = env.reset(options={"initial_state": START})
    for step in range(cegil_gym.ACC_EPISODE_STEPS):
        action, _ = expert.predict(obs, episode_start=step == 0)
        assert action.dtype == np.float32 and action.shape == (1,)
        obs, _, terminated, truncated, _ = env.step(action)
        assert not terminated
    assert truncated
    assert expert.stats.warm_solves == cegil_gym.ACC_EPISODE_STEPS - 1


def test_warm_start_gives_the_cold_action(expert: AdaptiveCruiseMPC) -> None:
    expert.reset()
    obs = np.r_[START, 0.3]
    action, _ = expert.predict(obs)
    x = acc.simulate_period(START[None], PLANT.control(action[None].astype(float)))[0, -1]
    successor = np.r_[x, action]
    warm_before = expert.stats.warm_solves
    warm, _ = expert.predict(successor)
    assert expert.stats.warm_solves == warm_before + 1
    cold, _ = expert.predict(successor, episode_start=True)
    np.testing.assert_allclose(warm, cold, atol=1e-3)


def test_batch_equals_rows(expert: AdaptiveCruiseMPC) -> None:
    batch = np.c_[random_starts(3, seed=4), [[0.0], [0.5], [-1.0]]]
    expert.reset()
    actions, state = expert.predict(batch)
    assert state is None and actions.shape == (3, 1)
    rows = []
    for obs in batch:
        expert.reset()
        rows.append(expert.predict(obs)[0])
    np.testing.assert_allclose(actions, np.array(rows), atol=1e-5)


def test_expert_pickles_and_shares_solvers(expert: AdaptiveCruiseMPC) -> None:
    expert.reset()
    obs = np.r_[START, 0.0]
    action, _ = expert.predict(obs)
    clone = pickle.loads(pickle.dumps(expert))
    assert clone.horizon == expert.horizon
    np.testing.assert_allclose(clone.predict(obs)[0], action, atol=1e-6)
    assert pickle.loads(pickle.dumps(expert))._solvers is clone._solvers


def test_expert_failure_and_bad_observations() -> None:
    failing = AdaptiveCruiseMPC(tol=1e-12, max_iter=1)
    obs = np.r_[START, 0.0]
    with pytest.raises(ExpertFailure) as caught:
        failing.predict(obs)
    assert caught.value.status == "Maximum_Iterations_Exceeded"
    np.testing.assert_array_equal(caught.value.observation, obs)
    obs[4] = np.nan
    with pytest.raises(ValueError, match="observation v_ego is not finite"):
        failing.predict(obs)
    with pytest.raises(ValueError, match=re.escape("shape (7,) or (B, 7)")):
        failing.predict(np.zeros(6))
    with pytest.raises(ValueError, match="margin must be >= 0"):
        AdaptiveCruiseMPC(margin=-1.0)


# --------------------------------------------------------------------------------------------
# The published networks


def test_polar_networks_load() -> None:
    relu, tanh = acc_peer("relu").network, acc_peer("tanh").network
    assert [w.shape for w in relu.weights] == [(20, 5), *[(20, 20)] * 4, (1, 20)]
    assert relu.activations == ("ReLU",) * 5 + ("Affine",)
    assert [w.shape for w in tanh.weights] == [(20, 5), (20, 20), (20, 20), (1, 20)]
    assert (relu.offset, relu.scale) == (0.0, 1.0)
    assert sorted(ACC_PEERS) == ["relu", "tanh"]


def test_polar_file_of_the_wrong_length_raises(tmp_path) -> None:
    path = tmp_path / "short.polar"
    path.write_text("2 1 1 3 ReLU Affine 1 2 3")
    with pytest.raises(ValueError, match="3 numbers, the layer sizes need 15"):
        PolarNetwork.read(path)


def test_peer_inputs_and_clipping() -> None:
    peer = acc_peer("relu")
    obs = np.r_[START, 0.0]
    inputs = [30.0, 1.4, START[4], START[0] - START[3], START[1] - START[4]]
    a_ego = peer.network(np.array(inputs))[0]
    action, _ = peer.predict(obs)
    assert action.dtype == np.float32 and action.shape == (1,)
    assert action[0] == pytest.approx(np.clip((a_ego + 0.5) / 2.5, -1, 1), abs=1e-6)
    closing_fast = np.r_[200.0, 44.0, 0.0, 94.0, 58.0, 0.0, 0.0]  # the network asks for < -3
    assert peer.network(np.array([30.0, 1.4, 58.0, 106.0, -14.0]))[0] < -3.0
    assert peer.predict(closing_fast[None])[0][0, 0] == -1.0


@pytest.mark.parametrize("name", ["relu", "tanh"])
def test_peers_satisfy_the_requirement_on_the_published_x0(name: str) -> None:
    """The benchmark's claim on its own set (README of the peers: min margin 24.6 and 16.3
    over 1,000 starts)."""
    starts = random_starts(100, seed=3, low=PUBLISHED_X0_LOW, high=PUBLISHED_X0_HIGH)
    rho = requirement_robustness(closed_loop(acc_peer(name), starts))
    assert rho.min() > {"relu": 20.0, "tanh": 15.0}[name], f"min rho {rho.min()}"


def test_relu_peer_violates_on_the_training_x0() -> None:
    """On the wider training set the ReLU network fails from a few percent of the starts
    (measured: 6.6% of 1,000; tanh 7.2%), which is what makes it a peer worth beating."""
    rho = requirement_robustness(closed_loop(acc_peer("relu"), random_starts(1000, seed=5)))
    assert 0.02 < np.mean(rho < 0) < 0.1
