"""ARCH-COMP QUAD's published network as a policy on QuadRotor-v0: its predict, its deployed
Network form and their closed loops (issue 46, item 5)."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from cegil_gym.deploy import ExportedPolicy, Network
from cegil_gym.problems import Box, Problem, Reachability
from cegil_gym.quadrotor.env import PLANT, U_MAX
from cegil_gym.quadrotor.peers import QuadRotorPeer, published_network, quadrotor_peer
from cegil_gym.quadrotor.vector import QuadRotorVectorEnv
from cegil_gym.specs import PSTLParameter, PSTLSpec
from cegil_gym.stl import parse

PEER = quadrotor_peer()
FLOAT32 = np.array([2e-6, 5e-4, 5e-4])
"""How far the float32 Network's actions may be from predict's float64 ones. The torques'
last layer sums terms of up to 56 (|W| |h|) into outputs below 0.01 N m; float32's relative
6e-8 of that, times 50 onto the action, is the 2e-4 measured on X0 and the state box."""


def random_observations(rng: np.random.Generator, n: int, scale: float = 1.0) -> np.ndarray:
    """Observations (n, 15): states in ``scale`` times the state box, previous actions in
    [-1, 1]."""
    states = rng.uniform(scale * PLANT.state_low, scale * PLANT.state_high, (n, 12))
    return np.hstack([states, rng.uniform(-1, 1, (n, 3))])


def x0_corners() -> np.ndarray:
    """X0's 64 corners over x1..x6, as observations with no previous action."""
    corners = np.zeros((64, 15))
    corners[:, :6] = list(itertools.product((-0.4, 0.4), repeat=6))
    return corners


def closed_loop(policy, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The env's closed loops of ``policy`` from states (B, 12) over 5 s: the observations
    (B, 51, 15) and the applied inputs (B, 50, 3)."""
    venv = QuadRotorVectorEnv(num_envs=len(starts))
    obs, _ = venv.reset(options={"initial_state": starts})
    observations, inputs = [obs], []
    for _ in range(venv.EPISODE_STEPS):
        obs, _, terminated, _, info = venv.step(policy.predict(obs)[0])
        assert not terminated.any()
        observations.append(obs)
        inputs.append(info["u"])
    return np.stack(observations, axis=1), np.stack(inputs, axis=1)


def test_predict_is_the_network_mapped_onto_the_action_and_clipped() -> None:
    """The 12 states in, the previous action ignored; (u1, u2, u3) / (20, 0.02, 0.02),
    clipped: far from X0 (e.g. 20 m below the target) the network asks for more."""
    rng = np.random.default_rng(0)
    obs = random_observations(rng, 500, scale=0.25)
    expected = np.clip(published_network()(obs[:, :12]) / U_MAX, -1, 1)
    action, state = PEER.predict(obs, state="kept")
    assert action.dtype == np.float32 and action.shape == (500, 3) and state == "kept"
    np.testing.assert_allclose(action, expected, rtol=1e-6, atol=1e-7)
    assert (np.abs(expected) == 1).any() and (np.abs(expected) < 1).any()
    single, _ = PEER.predict(obs[0])
    assert single.shape == (3,)
    np.testing.assert_array_equal(single, action[0])
    moved = obs.copy()
    moved[:, 12:] = -moved[:, 12:]
    np.testing.assert_array_equal(PEER.predict(moved)[0], action)
    with pytest.raises(ValueError, match=r"shape \(15,\) or \(B, 15\), got \(12,\)"):
        PEER.predict(obs[0, :12])


def test_network_form_acts_as_predict_to_float32_rounding() -> None:
    network = PEER.network_form()
    assert (network.obs_dim, network.act_dim) == (15, 3)
    assert network.activations == ("sigmoid",) * 3 and not network.squash
    assert not network.weights[0][12:].any()  # the previous action has no weight
    rng = np.random.default_rng(1)
    obs = np.vstack([random_observations(rng, 2000, scale=0.25), x0_corners()])
    assert (np.abs(network.forward(obs) - PEER.predict(obs)[0]).max(0) < FLOAT32).all()


def test_a_network_it_cannot_express_is_refused_by_name() -> None:
    net = published_network()
    odd = QuadRotorPeer(type(net)(net.weights, net.biases, ("sigmoid",) * 4, 0.0, 1.0))
    with pytest.raises(ValueError, match="cannot express activations"):
        odd.network_form()


@pytest.fixture(scope="module")
def corner_loops() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The closed loops of the peer and of its Network form from X0's 64 corners."""
    starts = x0_corners()[:, :12]
    return {
        "predict": closed_loop(PEER, starts),
        "network": closed_loop(ExportedPolicy.from_network(PEER.network_form()), starts),
    }


@pytest.mark.parametrize("form", ["predict", "network"])
def test_the_closed_loop_from_x0_corners_stays_in_the_action_box_and_climbs(
    form: str, corner_loops: dict[str, tuple[np.ndarray, np.ndarray]]
) -> None:
    """The benchmark's loops need no clipping in the env (its bounds: env.py's docstring,
    max |u| = 15.16 N, 9.1e-3 and 2.8e-3 N m at X0's corners) and end in the band
    0.94 <= x3(5) <= 1.06 (measured: within 0.014 of 1 m)."""
    observations, inputs = corner_loops[form]
    peak = np.abs(inputs).max(axis=(0, 1))
    np.testing.assert_allclose(peak, [15.1557, 9.088e-3, 2.764e-3], rtol=1e-3)
    assert (np.abs(observations[:, 1:, 12:]) < 0.8).all()  # the actions, inside [-1, 1]
    assert np.abs(observations[:, -1, 2] - 1.0).max() < 0.02


def test_the_network_forms_loops_are_the_peers_to_rounding(
    corner_loops: dict[str, tuple[np.ndarray, np.ndarray]],
) -> None:
    (obs_p, u_p), (obs_n, u_n) = corner_loops["predict"], corner_loops["network"]
    np.testing.assert_allclose(obs_n[..., :12], obs_p[..., :12], rtol=0, atol=1e-4)
    # the states part by the rounding too (measured: the torques by up to 1.7 FLOAT32)
    assert (np.abs(u_n - u_p).max(axis=(0, 1)) < 4 * FLOAT32 * U_MAX).all()


def test_a_saved_npz_loads_and_predicts_the_same(tmp_path: Path) -> None:
    network = PEER.network_form()
    path = tmp_path / "quad_peer.npz"
    path.write_bytes(network.to_npz())
    loaded = ExportedPolicy.load(path)
    obs = random_observations(np.random.default_rng(2), 300, scale=0.25)
    np.testing.assert_array_equal(loaded.predict(obs)[0], network.forward(obs))
    assert (np.abs(loaded.predict(obs)[0] - PEER.predict(obs)[0]).max(0) < FLOAT32).all()
    assert Network.load(path).activations == ("sigmoid",) * 3


# --------------------------------------------------------------------------------------------
# Reachability of the peer's closed loop (cegil_gym.reach, the [verify] extra)

SIDE = 0.05
"""Side of the boxes of X0 the tubes start from: 1/16 of X0's 0.8 m (and m/s)."""
STEPS = 5
"""Control periods of the tubes: 0.5 s, where they are still tight; the worst-case float32
rounding widens them from 1 s on (docs/design.md, "Verification")."""


@pytest.fixture(scope="module")
def reach_module():
    pytest.importorskip("jax", reason="the [verify] extra (jax) is not installed")
    pytest.importorskip("immrax", reason="the [verify] extra (immrax) is not installed")
    from cegil_gym import reach

    return reach


def quadrotor_substep():
    """One RK4 substep of QuadRotor-v0 as its env applies a held action in [-1, 1]."""
    from cegil_gym.quadrotor.dynamics import jax_substep

    rk4 = jax_substep()
    return lambda state, action: rk4(state, PLANT.control(action))


def test_the_float32_error_bound_holds_for_the_peer_on_x0(reach_module) -> None:
    """network_bounds' bound of the float32 forward's distance from its exact arithmetic
    holds at 20,000 points of X0. A worst case: half the torques' range, against 2e-4
    measured (docs/design.md, "Verification")."""
    import jax
    import jax.numpy as jnp

    network = PEER.network_form()
    c, g = np.zeros(15), np.zeros((15, 6))
    g[np.arange(6), np.arange(6)] = 0.4
    *_, error = reach_module.network_bounds(network)(c, g)
    obs = c + np.random.default_rng(3).uniform(-1, 1, (20_000, 6)) @ g.T
    exact = np.asarray(jax.vmap(reach_module.network_function(network))(jnp.asarray(obs)))
    deviation = np.abs(network.forward(obs) - exact).max(0)
    assert (deviation <= np.asarray(error)).all()
    assert (np.asarray(error) < [2e-3, 0.6, 0.6]).all()


def test_simulated_loops_stay_inside_the_peers_tubes(reach_module) -> None:
    """The tubes of the peer's Network on two boxes of X0 (side :data:`SIDE`, at X0's centre
    and at its upper corner) over :data:`STEPS` periods hold every substate of 1,000 env loops
    from each box (its 64 corners among them), and the bounds of the predicate x3 - 1 hold
    its values; at 0.5 s the altitude's tube is still tight. One call for both boxes, so JAX
    compiles once (the test takes about 40 s here, most of it compiling)."""
    network = PEER.network_form()
    free = np.r_[np.ones(6, bool), np.zeros(9, bool)]
    centres = np.outer([0.0, 0.4 - SIDE / 2], free)
    lows, highs = centres - free * SIDE / 2, centres + free * SIDE / 2
    run = reach_module.make_reach(
        network, quadrotor_substep(), 10, [lambda x: x[2] - 1.0], PLANT.state_low,
        PLANT.state_high, free, STEPS,
    )  # fmt: skip
    tubes = run(lows, highs)
    assert tubes.inside.all() and tubes.low.shape == (2, 1 + 10 * STEPS, 12)
    rng = np.random.default_rng(46)
    corners = np.array(list(itertools.product((0, 1), repeat=6)), dtype=bool)
    policy = ExportedPolicy.from_network(network)
    for box, (low, high) in enumerate(zip(lows[:, :12], highs[:, :12], strict=True)):
        starts = rng.uniform(low, high, (1000, 12))
        starts[:64, :6] = np.where(corners, high[:6], low[:6])
        venv = QuadRotorVectorEnv(num_envs=len(starts))
        obs, info = venv.reset(options={"initial_state": starts})
        states = [info["substates"]]
        for _ in range(STEPS):
            obs, *_, info = venv.step(policy.predict(obs)[0])
            states.append(info["substates"])
        states = np.concatenate(states, axis=1)  # (B, 1 + 10 STEPS, 12)
        tol = 1e-9 * (1 + np.abs(states))
        assert (states >= tubes.low[box] - tol).all() and (states <= tubes.high[box] + tol).all()
        x3 = states[..., 2] - 1.0
        assert (x3 >= tubes.predicate_low[box, :, 0] - 1e-9).all()
        assert (x3 <= tubes.predicate_high[box, :, 0] + 1e-9).all()
        spread = np.ptp(states[:, -1, 2])
        width = tubes.high[box, -1, 2] - tubes.low[box, -1, 2]
        assert width < 1.5 * spread  # measured: 1.19 and 1.37 times the loops' spread


def quadrotor_problem() -> Problem:
    """QuadRotor-v0 as a Problem for ``trainers.verify`` alone (the real one, with its
    expert, is ``cegil_gym/quadrotor/problem.py``'s): the peer as a stand-in expert, the
    benchmark's band widened to 1.8 m over the first 0.5 s so that 5 periods of tubes judge
    it (``abs``, as in the benchmark's formula)."""
    from cegil_gym.quadrotor.requirement import quadrotor_signals

    spec = PSTLSpec(
        formula=parse("always[0, 0.5](abs(x3 - 1) <= s)"),
        parameters=(PSTLParameter("s", default=1.8, low=0.0, high=2.0, direction=1),),
        signals=quadrotor_signals,
    )
    return Problem(
        id="QuadRotorPeerCheck", env_id="QuadRotor-v0", x0=Box(PLANT.x0_low, PLANT.x0_high),
        state_box=Box(PLANT.state_low, PLANT.state_high), spec=spec,
        expert=lambda **_: quadrotor_peer(), dt=0.01, control_period=0.1,
        state_names=PLANT.state_names, settings={"eps": [0.4] * 12},
        reachability=Reachability(substep=quadrotor_substep(), steps=STEPS),
    )  # fmt: skip


@pytest.mark.slow  # about 50 s, most of it JAX compiling a 32-box call
def test_the_verify_command_proves_the_peers_npz_on_a_box(
    reach_module, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``python -m trainers.verify peer.npz --problem ...`` takes the sigmoid Network and
    the abs in the requirement, and proves a box of X0 of side :data:`SIDE`."""
    from trainers.verify.__main__ import main

    path = tmp_path / "quad_peer.npz"
    path.write_bytes(PEER.network_form().to_npz())
    box = ",".join([f"0:{SIDE}"] * 6 + ["0"] * 6)
    problem = "tests.test_quadrotor_peer:quadrotor_problem"
    code = main([str(path), "--problem", problem, "--x0", box, "--partition", "1", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert code == 0 and result["counts"] == {"proven": 1, "falsified": 0, "unknown": 0}
    assert result["steps"] == STEPS and result["min_proven_margin"] > 0
