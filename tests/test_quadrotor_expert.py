"""QuadRotor-v0's NMPC expert and its registered problem."""

from __future__ import annotations

import itertools
import pickle
import re

import gymnasium as gym
import numpy as np
import pytest

import cegil_gym
from cegil_gym.experts import ExpertFailure
from cegil_gym.problems import check_problem, make_problem
from cegil_gym.quadrotor import dynamics as quad
from cegil_gym.quadrotor.env import PLANT, X0_HIGH, X0_LOW
from cegil_gym.quadrotor.expert import QuadRotorMPC
from cegil_gym.quadrotor.problem import SETTINGS
from cegil_gym.quadrotor.requirement import quadrotor_requirement
from cegil_gym.stl import robustness
from trainers.config import configure
from trainers.grid import StateGrid, get_init_samples

SPEC = quadrotor_requirement()
DT = quad.TS / quad.N_SUBSTEPS
LOW_CORNER = np.r_[-0.4, -0.4, -0.4, 0.4, 0.4, 0.4, np.zeros(6)]
"""The hardest start of X0: lowest, and sinking at 0.4 m/s (x3' = -x6 when level)."""


def x0_corners() -> np.ndarray:
    """The 2^6 corners of X0 over x1..x6."""
    corners = np.tile(X0_LOW, (64, 1))
    corners[:, :6] = list(itertools.product((-0.4, 0.4), repeat=6))
    return corners


def closed_loop(policy, starts: np.ndarray) -> np.ndarray:
    """States of a policy's closed loops from a batch of starts, (B, 1 + 50 * 10, 12) at dt."""
    x, action = starts.copy(), np.zeros((len(starts), quad.ACTION_DIM))
    trace = [x[:, None]]
    for step in range(cegil_gym.QUAD_EPISODE_STEPS):
        obs = np.concatenate([x, action], axis=1)
        action, _ = policy.predict(obs, episode_start=np.full(len(x), step == 0))
        substates = quad.simulate_period(x, PLANT.control(action.astype(float)))
        trace.append(substates)
        x = substates[:, -1]
    return np.concatenate(trace, axis=1)


@pytest.fixture(scope="module")
def expert() -> QuadRotorMPC:
    """Interpreted: no C compile, and the few hundred solves here take seconds."""
    return QuadRotorMPC(jit=False)


def test_actions_are_float32_inside_the_action_box(expert: QuadRotorMPC) -> None:
    expert.reset()
    action, state = expert.predict(np.r_[LOW_CORNER, 0.0, 0.0, 0.0])
    assert state is None and action.shape == (3,) and action.dtype == np.float32
    assert action[0] > 0  # climbs
    batch = np.c_[x0_corners()[::21], np.random.default_rng(0).uniform(-1, 1, (4, 3))]
    actions, _ = expert.predict(batch, episode_start=True)
    assert actions.shape == (4, 3) and actions.dtype == np.float32
    assert np.all(np.abs(actions) <= 1)


def test_closed_loops_from_corners_of_x0_satisfy_the_requirement(expert: QuadRotorMPC) -> None:
    """Measured over the 64 corners and 200 uniform starts: |x3(5) - 1| <= 2.3e-6, every loop
    within the band from 1.17 s on."""
    starts = np.vstack([LOW_CORNER, x0_corners()[::9]])
    trace = closed_loop(expert, starts)
    rho = np.atleast_1d(robustness(SPEC.formula, SPEC.signals(trace), DT, SPEC.default))
    assert rho.min() > 0.059, f"rho {rho}"
    early = np.atleast_1d(
        robustness(SPEC.formula, SPEC.signals(trace), DT, {**SPEC.default, "tau": 2.0})
    )
    assert early.min() > 0.05  # held from 2 s on, not only reached at 5 s
    assert np.abs(trace[:, :, 6:8]).max() < 1e-3  # level flight: roll and pitch stay ~0
    assert expert.stats.failures == 0


def test_expert_in_env_is_warm_started(expert: QuadRotorMPC) -> None:
    env = gym.make("QuadRotor-v0")
    obs, _ = env.reset(options={"initial_state": LOW_CORNER})
    warm = expert.stats.warm_solves
    for step in range(cegil_gym.QUAD_EPISODE_STEPS):
        action, _ = expert.predict(obs, episode_start=step == 0)
        obs, _, terminated, truncated, _ = env.step(action)
        assert not terminated
    assert truncated and abs(obs[2] - 1) < 1e-3
    assert expert.stats.warm_solves - warm == cegil_gym.QUAD_EPISODE_STEPS - 1


def test_warm_start_gives_the_cold_action(expert: QuadRotorMPC) -> None:
    expert.reset()
    start = np.r_[0.1, -0.2, 0.3, 0.2, -0.1, 0.3, 0.05, -0.1, 0.2, 0.1, -0.2, 0.0]
    action, _ = expert.predict(np.r_[start, 0.3, 0.0, 0.0])
    x = quad.simulate_period(start[None], PLANT.control(action[None].astype(float)))[0, -1]
    successor = np.r_[x, action]
    warm_before = expert.stats.warm_solves
    warm, _ = expert.predict(successor)
    assert expert.stats.warm_solves == warm_before + 1
    cold, _ = expert.predict(successor, episode_start=True)
    np.testing.assert_allclose(warm, cold, atol=1e-4)


def test_expert_pickles_and_shares_solvers(expert: QuadRotorMPC) -> None:
    expert.reset()
    obs = np.r_[LOW_CORNER, 0.2, 0.0, 0.0]
    action, _ = expert.predict(obs)
    clone = pickle.loads(pickle.dumps(expert))
    assert clone.horizon == expert.horizon and clone._config == expert._config
    np.testing.assert_allclose(clone.predict(obs)[0], action, atol=1e-6)
    assert pickle.loads(pickle.dumps(expert))._solvers is clone._solvers


def test_expert_failure_bad_observations_and_bad_config() -> None:
    failing = QuadRotorMPC(tol=1e-12, max_iter=1, ladder=(), jit=False)
    obs = np.r_[LOW_CORNER, 0.0, 0.0, 0.0]
    with pytest.raises(ExpertFailure) as caught:
        failing.predict(obs)
    assert caught.value.status == "Maximum_Iterations_Exceeded"
    obs[7] = np.nan
    with pytest.raises(ValueError, match="observation x8 is not finite"):
        failing.predict(obs)
    with pytest.raises(ValueError, match=re.escape("shape (15,) or (B, 15)")):
        failing.predict(np.zeros(12))
    with pytest.raises(ValueError, match="state_weights needs 12 numbers"):
        QuadRotorMPC(state_weights=(1.0, 1.0), jit=False)
    with pytest.raises(ValueError, match="rate_weight must be >= 0"):
        QuadRotorMPC(rate_weight=-1.0, jit=False)
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        QuadRotorMPC(horizon=0, jit=False)


def test_the_registered_problem_keeps_the_env_contract() -> None:
    problem = make_problem("QuadRotor-v0")
    check_problem(problem)  # the expert as the trainer builds it (JIT: compiled once, cached)
    assert (problem.id, problem.env_id, problem.expert) == ("QuadRotor-v0",) * 2 + (QuadRotorMPC,)
    np.testing.assert_array_equal(problem.x0.low, X0_LOW)
    np.testing.assert_array_equal(problem.x0.high, X0_HIGH)
    assert (problem.dt, problem.control_period, problem.episode_steps) == (0.01, 0.1, 50)
    assert problem.spec.default == {"tau": 5.0, "s": 0.06}
    assert problem.state_names == PLANT.state_names and problem.phase_plane == ("x3", "x6")
    assert ExpertFailure in problem.expert_failures
    assert pickle.loads(pickle.dumps(problem)).id == problem.id  # workers get it

    # verify's substep is the simulator's: one RK4 substep of dt under the held action
    action = np.array([0.3, -0.5, 0.2])
    ours = np.asarray(problem.reachability.substep(LOW_CORNER, action), dtype=float)
    theirs = quad.simulate_period(LOW_CORNER[None], PLANT.control(action)[None], DT, 1)[0, -1]
    np.testing.assert_allclose(ours, theirs, atol=1e-6)
    assert set(problem.reachability.x0_sets) == {"published"}


def test_the_trainer_s_grids_for_the_quadrotor() -> None:
    config, problem = configure({"problem": "QuadRotor-v0"})
    assert config.net_arch == SETTINGS["hidden"] == [32, 32]
    assert len(get_init_samples(problem.x0, config.eps)) == 64  # 2 a side of x1..x6
    grid = StateGrid(problem.state_box, config.state_eps)
    single = [problem.state_names[i] for i in np.flatnonzero(grid.shape == 1)]
    assert single == ["x1", "x2", "x9", "x12"]  # what the climb does not depend on


def test_the_trainer_trains_the_quadrotor_end_to_end(tmp_path) -> None:
    """The tiny run on QuadRotor-v0 with a Sobol initial design: the expert's first traces
    start at the design's points, and the learner reads neither x1, x2 nor yaw."""
    import json

    from tests.conftest import TINY_RUN
    from trainers.cegil_dagger import main
    from trainers.dataset import Dataset
    from trainers.policies import act, load_policy

    flags = [*TINY_RUN, "--problem", "QuadRotor-v0", "--init-samples", "sobol:8"]
    assert main([*flags, "--output-dir", str(tmp_path)]) in (0, 4, 6)
    (run,) = tmp_path.iterdir()
    report = json.loads((run / "report.json").read_text())
    assert report["config"]["init_samples"] == "sobol:8" and len(report["iterations"]) >= 1
    data = Dataset.load(run / "dataset.npz")
    sobol = get_init_samples(make_problem("QuadRotor-v0").x0, 1.2, "sobol:8", seed=0)
    first = data.obs[(data.time == 0) & (data.traj_id < 8)][:, :12]  # the first 8 traces
    assert len(first) > 0 and {tuple(s) for s in first} <= {tuple(s) for s in sobol}
    policy = load_policy(run / "policy.pt")
    obs = np.zeros((4, 15))
    moved = obs.copy()
    moved[:, [0, 1, 8]] = [[2.0, -3.0, 0.5]] * 4
    np.testing.assert_array_equal(act(policy, obs), act(policy, moved))
