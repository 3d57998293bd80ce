"""The NMPC expert: closed-loop quality from X0, retries and failure reporting, batching and
pickling."""

from __future__ import annotations

import itertools
import os
import pickle
import signal
import subprocess

import casadi as ca
import gymnasium as gym
import numpy as np
import pytest

from cegil_gym import EPISODE_STEPS
from cegil_gym.adaptive_cruise.expert import AdaptiveCruiseMPC
from cegil_gym.experts import (
    FATROP_LADDER,
    LADDER,
    NMPC,
    Attempt,
    ExpertFailure,
    Rung,
    jit_available,
)
from cegil_gym.experts.nmpc import (
    SUCCESS_STATUSES,
    block_layout,
    stage_layout,
)
from cegil_gym.flying_robot import dynamics as dyn
from cegil_gym.flying_robot.expert import FlyingRobotMPC
from cegil_gym.flying_robot.requirement import flying_robot_requirement
from cegil_gym.interrupts import interrupts_kept
from cegil_gym.stl import robustness

X0_LOW = np.array([3.8, 3.8, -2.5, -1.6, -1.6, -0.8])
X0_HIGH = np.array([3.8, 3.8, 2.5, 1.6, 1.6, 0.8])


def random_starts(n: int, seed: int) -> np.ndarray:
    """``n`` states drawn uniformly from X0."""
    return np.random.default_rng(seed).uniform(X0_LOW, X0_HIGH, size=(n, dyn.STATE_DIM))


def corner_starts() -> np.ndarray:
    """The 16 corners of X0 (theta, x1dot, x2dot, thetadot at their bounds)."""
    free = [(X0_LOW[i], X0_HIGH[i]) for i in range(2, 6)]
    return np.array([(3.8, 3.8, *corner) for corner in itertools.product(*free)])


def closed_loop(expert: FlyingRobotMPC, starts: np.ndarray) -> np.ndarray:
    """States of the expert's closed loops from a batch of starts, at dt = 0.05 s incl. t = 0.

    :return: shape (B, 1 + 38 * 8, 6).
    """
    x, action = starts.copy(), np.zeros((len(starts), dyn.ACTION_DIM))
    trace = [x[:, None]]
    for _ in range(EPISODE_STEPS):
        action, _ = expert.predict(np.concatenate([x, action], axis=1))
        substates = dyn.simulate_period(x, dyn.U_MAX * action.astype(float), expert.dynamics)
        trace.append(substates)
        x = substates[:, -1]
    return np.concatenate(trace, axis=1)


def requirement_robustness(trace: np.ndarray) -> np.ndarray:
    """rho(Phi(p_bar)) of each trace, (B, T, 6) -> (B,)."""
    spec = flying_robot_requirement()
    dt = dyn.TS / dyn.N_SUBSTEPS
    return np.atleast_1d(robustness(spec.formula, spec.signals(trace), dt, spec.default))


@pytest.fixture(scope="module")
def expert() -> FlyingRobotMPC:
    return FlyingRobotMPC()


@pytest.mark.parametrize(
    "starts", [random_starts(10, seed=0), corner_starts()], ids=["random", "corners"]
)
def test_closed_loop_satisfies_requirement(expert: FlyingRobotMPC, starts: np.ndarray) -> None:
    trace = closed_loop(expert, starts)
    assert trace.shape == (len(starts), 1 + EPISODE_STEPS * dyn.N_SUBSTEPS, dyn.STATE_DIM)
    rho = requirement_robustness(trace)
    final = np.linalg.norm(trace[:, -1], axis=1)
    assert np.all(rho > 0), f"rho {rho}"
    assert np.all(final < 0.5), f"final ||x|| {final}"
    assert expert.stats.failures == 0


def test_closed_loop_in_env() -> None:
    """The expert drives FlyingRobot-v0 itself: the env's a_prev convention matches u_{-1}, so
    every step after the first is warm-started."""
    env = gym.make("FlyingRobot-v0")
    expert = FlyingRobotMPC()
    obs, _ = env.reset(options={"initial_state": random_starts(1, seed=5)[0]})
    for step in range(EPISODE_STEPS):
        action, _ = expert.predict(obs, episode_start=step == 0)
        obs, _, terminated, truncated, _ = env.step(action)
        assert not terminated
    assert truncated
    assert np.linalg.norm(obs[: dyn.STATE_DIM]) < 0.5
    assert expert.stats.warm_solves == EPISODE_STEPS - 1


def test_paper_literal_dynamics_does_not_stabilise() -> None:
    """With thetaddot = alpha u1 + beta u2 as the paper prints it, the thrusts act only through
    their sum: the plant has effectively one input and is not stabilisable at the origin
    (Brockett's condition fails). That is why docs/design.md makes the MathWorks model
    (alpha u1 - beta u2, "differential") the default and keeps this one only as a variant.
    """
    expert = FlyingRobotMPC(dynamics="paper-literal")
    trace = closed_loop(expert, random_starts(3, seed=1))
    final = np.linalg.norm(trace[:, -1], axis=1)
    assert np.all(final > 1.0), f"final ||x|| {final}"
    assert expert.stats.failures == 0


def observation(seed: int = 3) -> np.ndarray:
    """One observation from X0 with a nonzero previous action."""
    a_prev = np.random.default_rng(seed).uniform(-1, 1, size=dyn.ACTION_DIM)
    return np.concatenate([random_starts(1, seed)[0], a_prev])


def test_action_converged_at_tighter_tolerance(expert: FlyingRobotMPC) -> None:
    expert.reset()
    obs = observation()
    action, _ = expert.predict(obs)
    tight, _ = FlyingRobotMPC(tol=1e-10).predict(obs)
    assert action.dtype == np.float32 and action.shape == (dyn.ACTION_DIM,)
    assert np.all(np.abs(action) <= 1)
    np.testing.assert_allclose(action, tight, atol=1e-3)


def test_warm_start_only_speeds_up(expert: FlyingRobotMPC) -> None:
    """The step after a solve is warm-started and gives the cold solve's action."""
    expert.reset()
    obs = observation()
    action, _ = expert.predict(obs)
    x = dyn.simulate_period(obs[None, :6], dyn.U_MAX * action[None].astype(float))[0, -1]
    successor = np.concatenate([x, action])
    warm_before = expert.stats.warm_solves
    warm, _ = expert.predict(successor)
    assert expert.stats.warm_solves == warm_before + 1
    cold, _ = expert.predict(successor, episode_start=True)
    assert expert.stats.warm_solves == warm_before + 1
    np.testing.assert_allclose(warm, cold, atol=1e-3)


def test_buffered_solver_gives_the_plain_calls_numbers(expert: FlyingRobotMPC) -> None:
    """The FunctionBuffer path returns what calling the nlpsol returns, bit for bit, cold
    (multipliers left to their defaults) and warm; its arrays are copies, not the buffer."""
    solvers = expert._solvers
    obs = observation()
    bounds = {"lbx": solvers.lbx, "ubx": solvers.ubx, "lbg": solvers.lbg, "ubg": solvers.ubg}
    cold = {"p": obs, "x0": solvers.guess(obs), **bounds}
    buffered = solvers.cold(**cold)
    plain = solvers.cold.function(**cold)
    for name, value in plain.items():
        np.testing.assert_array_equal(buffered[name], np.asarray(value).ravel(), err_msg=name)
    assert solvers.cold.status() in SUCCESS_STATUSES

    warm = {**cold, "x0": buffered["x"], "lam_g0": buffered["lam_g"], "lam_x0": buffered["lam_x"]}
    again = solvers.warm(**warm)
    np.testing.assert_array_equal(
        again["x"], np.asarray(solvers.warm.function(**warm)["x"]).ravel()
    )
    assert solvers.warm.stats()["iter_count"] < solvers.cold.stats()["iter_count"]
    first = buffered["x"].copy()
    solvers.cold(**{**cold, "p": observation() + 0.1})
    np.testing.assert_array_equal(buffered["x"], first)


def test_buffered_solver_names_an_unknown_input(expert: FlyingRobotMPC) -> None:
    with pytest.raises(ValueError, match=r"no input.*'x_init'"):
        expert._solvers.cold(x_init=np.zeros(3))


@pytest.mark.parametrize("column", range(8))
def test_non_finite_observation_raises(expert: FlyingRobotMPC, column: int) -> None:
    obs = observation()
    obs[column] = np.nan
    with pytest.raises(
        ValueError,
        match=["x1", "x2", "theta", "x1dot", "x2dot", "thetadot", "a1_prev", "a2_prev"][column],
    ):
        expert.predict(obs)


@pytest.mark.parametrize("shape", [(6,), (3, 6), (2, 2, 8), ()])
def test_wrong_observation_shape_raises(expert: FlyingRobotMPC, shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match="shape"):
        expert.predict(np.zeros(shape))


def test_block_layout_shifts_each_block_by_one_step() -> None:
    # w = (x_1, x_2, x_3, u_0, u_1, u_2) with 2 states and 1 input: values are positions.
    layout = block_layout((2, 1), (2,), horizon=3)
    w = np.arange(9.0)
    np.testing.assert_array_equal(w[layout.x_shift], [2, 3, 4, 5, 4, 5, 7, 8, 8])
    np.testing.assert_array_equal(np.arange(6.0)[layout.g_shift], [2, 3, 4, 5, 4, 5])
    assert layout.states.tolist() == [[0, 1], [2, 3], [4, 5]]
    assert layout.inputs.tolist() == [[6], [7], [8]]


def test_stage_layout_shifts_by_one_stage() -> None:
    # w = (z_0, u_0, z_1, u_1, z_2, u_2, z_3), z of 3 entries whose first 2 are x.
    layout = stage_layout(n_z=3, n_u=1, n_state=2, horizon=3)
    w = np.arange(15.0)
    z = [w[4 * k : 4 * k + 3] for k in range(4)]
    u = [w[4 * k + 3] for k in range(3)]
    expected = np.r_[z[1], u[1], z[2], u[2], z[3], u[2], z[3]]
    np.testing.assert_array_equal(w[layout.x_shift], expected)
    # g = (z_0 - start, gap_0, gap_1, gap_2): the first gap's multipliers pin z_0 next.
    np.testing.assert_array_equal(np.arange(12.0)[layout.g_shift], np.r_[3:12, 9:12])
    assert layout.states.tolist() == [[4, 5], [8, 9], [12, 13]]
    assert layout.inputs.tolist() == [[3], [7], [11]]


STALLING_OBSERVATION = np.array(
    [-0.0102, -0.2921, -0.0106, 0.0086, 0.0427, 0.0049, -0.0095, 0.0137]
)
"""A learner's state near the origin, rounded, from the rollouts of ``benchmarks.bench_expert``:
its cold solve stalls at max_iter = 200 (from the coasting guess it needs 273 iterations)."""


def test_ladder_rescues_a_stalled_solve() -> None:
    alone = FlyingRobotMPC(ladder=(), on_failure="flag", solver="ipopt")
    alone.predict(STALLING_OBSERVATION)
    assert alone.last_status == ["Maximum_Iterations_Exceeded"]

    expert = FlyingRobotMPC(solver="ipopt")
    action, _ = expert.predict(STALLING_OBSERVATION)
    ((cold, retry),) = expert.last_attempts
    assert (cold.name, cold.status, cold.iterations) == ("cold", "Maximum_Iterations_Exceeded", 200)
    assert (retry.name, retry.status) == (LADDER[0].name, "Solve_Succeeded")
    assert expert.stats.retried == 1 and expert.stats.rescues == {LADDER[0].name: 1}
    assert expert.stats.solves == 1 and expert.stats.failures == 0
    assert np.all(np.abs(action) <= 1)
    # A valid solve: the optimum that IPOPT reaches at a tighter tolerance from scratch.
    tight = FlyingRobotMPC(tol=1e-10, max_iter=3000, ladder=(), solver="ipopt")
    np.testing.assert_allclose(action, tight.predict(STALLING_OBSERVATION)[0], atol=1e-4)


def test_fatrop_solves_the_state_where_ipopt_stalls() -> None:
    fatrop = FlyingRobotMPC(solver="fatrop")
    action, _ = fatrop.predict(STALLING_OBSERVATION)
    ((cold,),) = fatrop.last_attempts
    assert cold.status == "SOLVER_RET_SUCCESS" and cold.iterations < 200
    tight = FlyingRobotMPC(tol=1e-10, max_iter=3000, ladder=(), solver="ipopt")
    np.testing.assert_allclose(action, tight.predict(STALLING_OBSERVATION)[0], atol=1e-4)


def test_a_failed_fatrop_solve_goes_down_the_ladder_to_ipopt() -> None:
    """A rung runs IPOPT with its options on fatrop's stage-wise NLP (here fatrop is starved
    of iterations so that it fails), and reaches the optimum of a tight IPOPT solve."""
    rung = Rung("ipopt", "cold", (("max_iter", 200),))
    expert = FlyingRobotMPC(solver="fatrop", max_iter=3, ladder=(rung,))
    action, _ = expert.predict(observation())
    ((cold, retry),) = expert.last_attempts
    assert cold.status.startswith("SOLVER_RET_") and cold.status not in SUCCESS_STATUSES
    assert (retry.name, retry.status) == ("ipopt", "Solve_Succeeded")
    assert expert.stats.rescues == {"ipopt": 1} and expert.stats.failures == 0
    tight = FlyingRobotMPC(tol=1e-10, max_iter=3000, ladder=(), solver="ipopt")
    np.testing.assert_allclose(action, tight.predict(observation())[0], atol=1e-4)


class _Interrupting(ca.Callback):
    """A CasADi function that sends this process SIGINT while CasADi runs it, as Ctrl-C does."""

    def __init__(self) -> None:
        ca.Callback.__init__(self)
        self.construct("interrupting", {})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 1

    def eval(self, arg: list) -> list:
        os.kill(os.getpid(), signal.SIGINT)
        return [arg[0]]


def test_ctrl_c_inside_a_casadi_call_stays_a_keyboard_interrupt() -> None:
    """CasADi turns the KeyboardInterrupt raised in its call into a RuntimeError (seen in CI:
    the trainer then exited 1 instead of 130); the solve's guard gives the interrupt back."""
    interrupting = _Interrupting()
    with pytest.raises(RuntimeError, match="KeyboardInterrupt"):
        interrupting(1.0)
    with pytest.raises(KeyboardInterrupt), interrupts_kept():
        interrupting(1.0)
    with pytest.raises(RuntimeError, match="not an interrupt"), interrupts_kept():
        raise RuntimeError("not an interrupt")


ACC_OBSERVATIONS = np.array(
    [
        [100.0, 30.0, 0.0, 10.5, 28.0, 0.0, 0.0],
        [95.0, 25.0, 0.0, 10.0, 30.0, 0.0, 0.5],
        [110.0, 32.0, 0.0, 11.0, 22.0, 0.0, -1.0],
    ]
)
"""Observations of AdaptiveCruise-v0 from its training X0, with several previous actions."""
EXPERTS = {
    "robot": (FlyingRobotMPC, np.stack([observation(seed) for seed in range(3)])),
    "acc": (AdaptiveCruiseMPC, ACC_OBSERVATIONS),
}
"""Each expert class with observations of its plant: the ladder's rules hold for both."""


@pytest.mark.parametrize(("make", "batch"), EXPERTS.values(), ids=EXPERTS.keys())
def test_ladder_leaves_first_try_solves_alone(make: type[NMPC], batch: np.ndarray) -> None:
    """Only failed solves go down the ladder, so the labels of the others stay the same."""
    expert = make()
    with_ladder, _ = expert.predict(batch)
    assert [len(a) for a in expert.last_attempts] == [1, 1, 1]
    without, _ = make(ladder=()).predict(batch)
    np.testing.assert_array_equal(with_ladder, without)


@pytest.mark.parametrize(("make", "batch"), EXPERTS.values(), ids=EXPERTS.keys())
def test_solver_failure_names_every_attempt(make: type[NMPC], batch: np.ndarray) -> None:
    ladder = (
        Rung("restart", "last"),
        Rung("zero, adaptive", "zero", (("mu_strategy", "adaptive"),)),
    )
    # IPOPT's statuses throughout (fatrop's: test_a_failed_fatrop_solve_goes_down_the_ladder...).
    kwargs = {"solver": "ipopt"} if make is FlyingRobotMPC else {}
    expert = make(tol=1e-12, max_iter=1, ladder=ladder, **kwargs)
    obs = batch[0]
    with pytest.raises(ExpertFailure) as caught:
        expert.predict(obs)
    failure = caught.value
    assert [a.name for a in failure.attempts] == ["cold", "restart", "zero, adaptive"]
    assert failure.attempts[-1] == Attempt("zero, adaptive", "Maximum_Iterations_Exceeded", 1)
    assert failure.status == "Maximum_Iterations_Exceeded"
    for attempt in failure.attempts:
        assert f"{attempt.name} 'Maximum_Iterations_Exceeded' after 1 iterations" in str(failure)
    np.testing.assert_array_equal(failure.observation, obs)
    assert str(obs) in str(failure)
    assert expert.stats.failures == 1 and expert.stats.retried == 1
    assert expert.stats.rescues == {} and expert.stats.iterations == 3
    # It crosses process boundaries (joblib workers) intact.
    copy = pickle.loads(pickle.dumps(failure))
    assert copy.attempts == failure.attempts and str(copy) == str(failure)
    np.testing.assert_array_equal(copy.observation, obs)


def test_acc_expert_goes_down_the_default_ladder() -> None:
    """The ACC expert gets the flying robot's ladder by default, and keeps it when pickled."""
    expert = AdaptiveCruiseMPC(tol=1e-12, max_iter=1, on_failure="flag")
    expert.predict(ACC_OBSERVATIONS)
    names = [["cold", *(rung.name for rung in LADDER)]] * len(ACC_OBSERVATIONS)
    assert [[a.name for a in row] for row in expert.last_attempts] == names
    assert expert.stats.failures == expert.stats.retried == len(ACC_OBSERVATIONS)
    clone = pickle.loads(pickle.dumps(expert))
    clone.predict(ACC_OBSERVATIONS[0])
    assert [a.name for a in clone.last_attempts[0]] == names[0]


def test_bad_rung_raises() -> None:
    with pytest.raises(ValueError, match="rung 'shifted plan': guess must be one of"):
        FlyingRobotMPC(ladder=[Rung("shifted plan", "plan")])  # type: ignore[arg-type]


def test_failure_without_attempts_raises() -> None:
    with pytest.raises(ValueError, match="needs the attempts that failed"):
        ExpertFailure(observation(), [])


def test_solver_failure_flagged() -> None:
    expert = FlyingRobotMPC(tol=1e-12, max_iter=1, on_failure="flag")
    batch = np.stack([observation(1), observation(2)])
    actions, _ = expert.predict(batch)
    assert actions.shape == (2, dyn.ACTION_DIM) and np.all(np.abs(actions) <= 1)
    np.testing.assert_array_equal(expert.last_failed, [True, True])
    assert expert.last_status == ["Maximum_Iterations_Exceeded"] * 2
    names = [["cold", *(rung.name for rung in FATROP_LADDER)]] * 2
    assert [[a.name for a in row] for row in expert.last_attempts] == names
    assert expert.stats.failures == 2 and expert.stats.retried == 2


def test_each_solver_gets_its_default_ladder() -> None:
    assert FlyingRobotMPC(solver="fatrop")._config["ladder"] == FATROP_LADDER
    assert FlyingRobotMPC(solver="ipopt")._config["ladder"] == LADDER
    assert FlyingRobotMPC(solver="fatrop", ladder=())._config["ladder"] == ()


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_an_expert_says_which_solver_it_runs_also_once_unpickled(solver: str) -> None:
    assert pickle.loads(pickle.dumps(FlyingRobotMPC(solver=solver))).solver == solver


def test_batch_equals_rows(expert: FlyingRobotMPC) -> None:
    batch = np.stack([observation(seed) for seed in range(4)])
    expert.reset()
    actions, state = expert.predict(batch)
    assert state is None and actions.shape == (4, dyn.ACTION_DIM) and actions.dtype == np.float32
    rows = []
    for obs in batch:
        expert.reset()
        rows.append(expert.predict(obs)[0])
    np.testing.assert_allclose(actions, np.array(rows), atol=1e-4)
    np.testing.assert_array_equal(expert.last_failed, [False])


def test_pickle_round_trip(expert: FlyingRobotMPC) -> None:
    expert.reset()
    obs = observation()
    action, _ = expert.predict(obs)
    clone = pickle.loads(pickle.dumps(expert))
    assert clone.dynamics == expert.dynamics and clone.horizon == expert.horizon
    np.testing.assert_allclose(clone.predict(obs)[0], action, atol=1e-6)
    # A joblib worker unpickles once per task; the second copy reuses the first one's solvers.
    assert pickle.loads(pickle.dumps(expert))._solvers is clone._solvers


def test_jit_by_default_where_gcc_is(expert: FlyingRobotMPC) -> None:
    """The default expert compiles where gcc is on PATH; the decision is pickled with it, so a
    worker loads the same library instead of deciding again."""
    assert expert._config["jit"] is jit_available()
    assert pickle.loads(pickle.dumps(expert))._config["jit"] is jit_available()


def test_jit_falls_back_when_the_compiler_fails(tmp_path, monkeypatch) -> None:
    """A gcc that fails (here a script exiting 1) leaves an interpreted expert and a warning
    that says so; an explicit ``jit=True`` raises instead."""
    fake = tmp_path / "bin" / "gcc"
    fake.parent.mkdir()
    fake.write_text("#!/bin/sh\necho 'gcc: broken' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake.parent}{os.pathsep}{os.environ['PATH']}")
    with pytest.warns(UserWarning, match="expert runs interpreted.*gcc: broken"):
        expert = FlyingRobotMPC(horizon=3, cache_dir=tmp_path / "cache")
    assert expert._config["jit"] is False
    assert np.isfinite(expert.predict(observation())[0]).all()
    with pytest.raises(subprocess.CalledProcessError):
        FlyingRobotMPC(horizon=3, jit=True, cache_dir=tmp_path / "cache")


@pytest.mark.slow
def test_jit_matches_interpreted(tmp_path) -> None:
    """JIT compiles once (~20 s) into the cache and loads it the second time."""
    obs = observation()
    action, _ = FlyingRobotMPC(jit=False).predict(obs)
    compiled = FlyingRobotMPC(jit=True, cache_dir=tmp_path)
    libraries = list(tmp_path.glob("*.so"))
    assert len(libraries) == 1
    np.testing.assert_allclose(compiled.predict(obs)[0], action, atol=1e-6)
    reloaded = FlyingRobotMPC(jit=True, cache_dir=tmp_path)
    assert list(tmp_path.glob("*.so")) == libraries
    np.testing.assert_allclose(reloaded.predict(obs)[0], action, atol=1e-6)
