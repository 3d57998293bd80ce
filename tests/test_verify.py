"""trainers.verify and cegil_gym.reach: the tubes hold every simulated trace, a violating
controller is never proven, bad input exits 2 (issue 35)."""

from __future__ import annotations

import dataclasses
import itertools
import json
import pickle
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

pytest.importorskip("jax", reason="the [verify] extra (jax) is not installed")
pytest.importorskip("immrax", reason="the [verify] extra (immrax) is not installed")

import jax
import jax.numpy as jnp

from cegil_gym import reach
from cegil_gym.adaptive_cruise.peers import acc_peer
from cegil_gym.deploy import ExportedPolicy, Network
from cegil_gym.problems import Box, make_problem
from cegil_gym.rollout import RolloutOptions, rollout
from cegil_gym.stl import parse, robustness
from cegil_gym.stl.syntax import Predicate
from trainers import verify as verify_module
from trainers.policies import judging_form, make_policy, save_policy
from trainers.state import read_report
from trainers.storage import CHECKPOINT, commit, stage, write_json
from trainers.verify import (
    bound_formula,
    rho_lower_bound,
    verify,
    without_abs,
)
from trainers.verify.__main__ import load_network, main, record
from trainers.verify.picture import add_section

ACC = "AdaptiveCruise-v0"


@pytest.fixture(scope="module")
def problem():
    return make_problem(ACC)


def random_network(
    rng: np.random.Generator, hidden: tuple[int, ...], activation: str, squash: bool
):
    sizes = [7, *hidden, 1]
    weights = tuple(rng.normal(0, 1.5 / np.sqrt(a), (a, b)) for a, b in itertools.pairwise(sizes))
    biases = tuple(rng.normal(0, 0.3, b) for b in sizes[1:])
    return Network(
        mean=rng.normal(0, 1, 7), std=rng.uniform(0.5, 2, 7), weights=weights, biases=biases,
        activations=(activation,) * len(hidden), squash=squash, low=-np.ones(1), high=np.ones(1),
    )  # fmt: skip


@pytest.mark.parametrize(
    ("hidden", "activation", "squash"),
    [
        ((20, 20), "relu", False), ((20, 20, 20), "tanh", False), ((80, 80), "relu", True),
        ((20, 20, 20), "sigmoid", False), ((80, 80), "sigmoid", True),
    ],
)  # fmt: skip
def test_network_bounds_hold_every_point_of_the_zonotope(hidden, activation, squash):
    """CROWN's affine bounds hold at 20,000 points of a random zonotope, for backward (20
    wide) and forward (80 wide) neuron bounds, clipped and squashed outputs."""
    rng = np.random.default_rng(len(hidden))
    network = random_network(rng, hidden, activation, squash)
    c, g = rng.normal(0, 1, 7), rng.normal(0, 0.5, (7, 5))
    la, lb, ua, ub, _ = (np.asarray(a) for a in reach.network_bounds(network)(c, g))
    xi = rng.uniform(-1, 1, (20_000, 5))
    xi[:32] = np.sign(xi[:32])  # vertices too
    actions = np.asarray(jax.vmap(reach.network_function(network))(jnp.asarray(c + xi @ g.T)))
    assert (actions >= xi @ la.T + lb - 1e-9).all()
    assert (actions <= xi @ ua.T + ub + 1e-9).all()
    assert np.isfinite([la, ua]).all() and np.isfinite([lb, ub]).all()


@pytest.mark.parametrize("activation", sorted(reach.RELAXATIONS))
def test_each_relaxation_encloses_its_activation_on_random_intervals(activation):
    """alpha_l z + beta_l <= f(z) <= alpha_u z + beta_u at 2,001 points of each of 3,000
    random intervals (narrow and wide, centred anywhere from saturation to 0, some of width
    0), against the textbook formula in float64; and both bounds touch f (up to the grid's
    spacing): the intercepts are the gap's extremes, not estimates."""
    rng = np.random.default_rng(46)
    centre = rng.normal(0, 1, 3000) * rng.choice([0.1, 2.0, 10.0, 40.0], 3000)
    width = rng.exponential(1, 3000) * rng.choice([1e-3, 0.5, 5.0, 50.0], 3000)
    width[:100] = 0.0
    low, high = centre - width / 2, centre + width / 2
    al, bl, au, bu = (np.asarray(r) for r in reach.RELAXATIONS[activation](low, high))
    z = low + np.linspace(0, 1, 2001)[:, None] * (high - low)
    reference = {"relu": lambda v: np.maximum(v, 0.0), "tanh": np.tanh,
                 "sigmoid": lambda v: 1 / (1 + np.exp(-v))}  # fmt: skip
    with np.errstate(over="ignore"):  # exp(-v) = inf far left: sigmoid 0, as it should
        f = reference[activation](z)
    below, above = f - (al * z + bl), (au * z + bu) - f
    assert (below >= -1e-12).all() and (above >= -1e-12).all()
    # jnp.tanh's float64 is monotone to an ulp: a chord deep in saturation (|z| > 15) can
    # slope by -1e-12, where 1 - tanh(z) is a few ulps (measured); the bounds still hold
    assert (al >= -1e-9).all() and (au >= -1e-9).all()
    slope = {"relu": 1.0, "tanh": 1.0, "sigmoid": 0.25}[activation]  # the grid misses by this
    assert (below.min(0) <= slope * width / 2000 + 1e-12).all()
    assert (above.min(0) <= slope * width / 2000 + 1e-12).all()


@pytest.mark.parametrize("shape", ["paper", "arch-relu", "tanh-squash", "sigmoid-clip"])
def test_the_float32_error_bound_holds(shape, problem):
    """The deployed float32 forward (observations rounded to float32 too) is within the
    bound network_bounds gives of the exact arithmetic, over a box of the ACC's observation
    space with positions near 1,000 m (where float32 rounds by 6e-5 m)."""
    rng = np.random.default_rng(3)
    if shape == "arch-relu":
        network = acc_peer("relu").network_form()
    else:
        hidden, activation, squash = {
            "paper": ((256,) * 6, "relu", True),
            "tanh-squash": ((20, 20), "tanh", True),
            "sigmoid-clip": ((20, 20), "sigmoid", False),
        }[shape]
        random = random_network(rng, hidden, activation, squash)
        network = dataclasses.replace(
            random,
            mean=np.array([156.0, 23.5, -1.8, 73.6, 28.2, 0.1, 0.2]),
            std=np.array([34.8, 3.9, 0.49, 40.2, 2.0, 1.4, 0.68]),
        )
    c = np.array([950.0, 30.0, 0.0, 900.0, 28.0, 0.0, 0.0])
    g = np.diag([5.0, 1.0, 0.5, 5.0, 1.0, 0.5, 1.0])
    *_, error = reach.network_bounds(network)(c, g)
    obs = c + rng.uniform(-1, 1, (4000, 7)) @ g.T
    exact = np.asarray(jax.vmap(reach.network_function(network))(jnp.asarray(obs)))
    deviation = np.abs(network.forward(obs) - exact).max(0)
    assert (deviation <= np.asarray(error)).all()
    if shape != "paper":  # there the worst case exceeds the action range (docs/design.md)
        assert (np.asarray(error) < 0.5).all()  # at 950 m; about 2.5e-3 at the ACC's X0


def test_the_formula_bound_is_below_every_trace_inside_the_bounds():
    """Leaves under negation (and left of ->) take their upper bound: the bound is below rho
    of every signal inside the signals' bounds."""
    formula = parse("always[0, 1](x >= 1) and not eventually(y > 2) or (x < 0 -> y >= -1)")
    bounded, _, polarity = bound_formula(formula)
    assert polarity == [1, -1, -1, 1]
    rng = np.random.default_rng(0)
    x, y = rng.normal(0, 2, (2, 64, 50))
    sx, sy = rng.uniform(0, 0.5, (2, 64, 50))
    low = np.stack([x - sx - 1, y - sy - 2, -x - sx, y - sy + 1], axis=-1)
    high = np.stack([x + sx - 1, y + sy - 2, -x + sx, y + sy + 1], axis=-1)
    lower = rho_lower_bound(bounded, polarity, low, high, 0.1)
    rhos = []
    for _ in range(50):
        xs = x + rng.uniform(-1, 1, x.shape) * sx
        ys = y + rng.uniform(-1, 1, y.shape) * sy
        rhos.append(robustness(formula, {"x": xs, "y": ys}, 0.1))
    assert (lower <= np.min(rhos, axis=0) + 1e-12).all()
    assert np.median(np.min(rhos, axis=0) - lower) < 1.0  # a bound, not -inf


@pytest.mark.parametrize(
    "text",
    ["abs(x - 1) <= y", "y >= abs(x - 1)", "abs(x) > y + 1", "y < abs(2 * x)",
     "abs(x) <= abs(y - 0.5)", "not (abs(x - y) < 0.5)"],
)  # fmt: skip
def test_a_side_abs_splits_into_predicates_of_the_same_rho(text):
    """abs(e) on either side of either comparison becomes two predicates without it whose
    and (abs on rho's negative side) or or has the same rho; bound_formula leaves no Abs."""
    formula = parse(f"always[0, 1]({text})")
    bounded, leaves, polarity = bound_formula(formula)
    assert all("abs" not in str(p) for p in leaves) and len(leaves) in (2, 4)
    rng = np.random.default_rng(0)
    signals = {"x": rng.normal(0, 2, (64, 11)), "y": rng.normal(0, 2, (64, 11))}
    rewritten = formula
    if isinstance(formula.arg, Predicate):
        rewritten = dataclasses.replace(formula, arg=without_abs(formula.arg))
    np.testing.assert_allclose(robustness(rewritten, signals, 0.1),
                               robustness(formula, signals, 0.1), rtol=0, atol=1e-12)  # fmt: skip
    values = np.stack([reach.predicate_function(p, lambda v: v)(signals) for p in leaves], -1)
    lower = rho_lower_bound(bounded, polarity, values, values, 0.1)
    np.testing.assert_allclose(lower, robustness(formula, signals, 0.1), rtol=0, atol=1e-12)


@pytest.fixture(scope="module")
def tanh_peer():
    network = acc_peer("tanh").network_form()
    return network, ExportedPolicy.from_network(network)


def test_simulated_traces_stay_inside_the_tubes_of_a_proven_box(problem, tanh_peer):
    """ARCH-COMP's tanh network on the published X0 (a real reachability run): proven, and
    10,000 closed-loop traces of the project's rollout lie in the tubes at every sample."""
    network, policy = tanh_peer
    x0 = problem.reachability.x0_sets["published"]
    bounded, leaves, polarity = bound_formula(problem.spec.instantiate())
    low, high = np.r_[x0.low, 0.0], np.r_[x0.high, 0.0]
    run = reach.make_reach(
        network, problem.reachability.substep, 10,
        [reach.predicate_function(p, problem.spec.signals) for p in leaves],
        problem.state_box.low, problem.state_box.high, low < high, problem.episode_steps,
    )  # fmt: skip
    tubes = run(low[None], high[None])
    margin = rho_lower_bound(bounded, polarity, tubes.predicate_low, tubes.predicate_high, 0.01)
    assert tubes.inside[0] and margin[0] > 0
    rng = np.random.default_rng(35)
    for _ in range(5):
        starts = rng.uniform(x0.low, x0.high, (2000, 6))
        starts[:64] = np.where(rng.random((64, 6)) < 0.5, x0.low, x0.high)  # corners
        traces = rollout(policy, problem, starts, RolloutOptions(robustness=True))
        states = np.stack([t.states for t in traces])
        tol = 1e-9 * (1 + np.abs(states))
        assert (states >= tubes.low[0] - tol).all() and (states <= tubes.high[0] + tol).all()
        assert min(t.robustness for t in traces) >= margin[0]


def accelerate_into_the_lead(gain: float = 0.5, gap: float = 90.0) -> Network:
    """A planted controller: full throttle when x_lead - x_ego < ``gap``, braking above it."""
    w1 = np.zeros((7, 2))
    w1[0], w1[3] = [-gain, gain], [gain, -gain]
    return Network(
        mean=np.zeros(7), std=np.ones(7), weights=(w1, np.array([[1.0], [-1.0]])),
        biases=(np.array([gain * gap, -gain * gap]), np.zeros(1)), activations=("relu",),
        squash=False, low=-np.ones(1), high=np.ones(1),
    )  # fmt: skip


def test_a_violating_controller_is_never_proven_where_a_start_violates(problem):
    network = accelerate_into_the_lead()
    policy = ExportedPolicy.from_network(network)
    result = verify(network, policy, problem, problem.x0, partition=3)
    assert {b.verdict for b in result.boxes} >= {"proven", "falsified"}
    assert len(result.boxes) == 3**4
    assert result.proven_share + result.share("falsified") + result.share("unknown") == (
        pytest.approx(1.0)
    )
    rng = np.random.default_rng(0)
    for box in result.boxes:
        if box.verdict == "proven":
            starts = rng.uniform(box.low, box.high, (300, 6))
            rho = np.array(
                [
                    t.robustness
                    for t in rollout(policy, problem, starts, RolloutOptions(robustness=True))
                ]
            )
            assert rho.min() >= box.margin
        elif box.verdict == "falsified":
            assert Box(box.low, box.high).contains(box.counter_example)
            (trace,) = rollout(
                policy, problem, box.counter_example[None], RolloutOptions(robustness=True)
            )
            assert trace.robustness == pytest.approx(box.robustness) and trace.robustness < 0


def test_a_box_the_simulator_shows_violating_is_falsified(problem):
    network = accelerate_into_the_lead()
    policy = ExportedPolicy.from_network(network)
    x0 = Box([90.0, 30.0, 0.0, 10.0, 31.0, 0.0], [91.0, 30.2, 0.0, 10.5, 31.5, 0.0])
    (trace,) = rollout(
        policy, problem, ((x0.low + x0.high) / 2)[None], RolloutOptions(robustness=True)
    )
    assert trace.robustness < 0
    result = verify(network, policy, problem, x0, partition=1)
    (box,) = result.boxes
    assert box.verdict == "falsified" and x0.contains(box.counter_example)
    assert result.proven_share == 0.0


@pytest.fixture
def tanh_file(tmp_path: Path, tanh_peer) -> Path:
    path = tmp_path / "tanh.npz"
    path.write_bytes(tanh_peer[0].to_npz())
    return path


def test_the_command_proves_the_tanh_peer_on_the_published_set(tanh_file, capsys):
    code = main([str(tanh_file), "--problem", ACC, "--x0", "published", "--partition", "1",
                 "--json"])  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["proven_share"] == 1.0 and out["wall_time"] > 0
    assert [b["verdict"] for b in out["boxes"]] == ["proven"]


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--partition", "0"], "--partition must be >= 1"),
        (["--time-limit", "-1"], "--time-limit must be > 0"),
        (["--x0", "nowhere"], "expected one of"),
        (["--x0", "90:110,32,0,10:11,30,0,1"], "comma-separated"),
        (["--x0", "90:110,32,0,10:11,70,0"], "leaves the state box"),
        (["--x0", "110:90,32,0,10:11,30,0"], "LOW <= HIGH"),
        (["--problem", "NoSuch-v0"], "unknown problem"),
        (["--problem", "FlyingRobot-v0", "--problem-kwargs", '{"dynamics": "x"}'], "unknown dyn"),
    ],
)
def test_bad_input_exits_2_with_the_reason(tanh_file, flags, message, capsys):
    argv = [str(tanh_file), *flags] + ([] if "--problem" in flags else ["--problem", ACC])
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_bad_targets_exit_2(tmp_path: Path, capsys):
    onnx = tmp_path / "policy.onnx"
    onnx.write_bytes(b"")
    for target, message in [(tmp_path / "none.pt", "no such"), (onnx, ".pt or .npz")]:
        with pytest.raises(SystemExit) as exit_:
            main([str(target), "--problem", ACC])
        assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_a_pt_is_simulated_as_the_trainer_judged_it(tmp_path: Path, problem):
    """A policy.pt's falsified boxes show the traces the trainer's falsifier computes: its
    actions are the judging form's to the bit (NumPy's products round otherwise)."""
    env = gymnasium.make(ACC)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        policy = make_policy("imitation", env.observation_space, env.action_space,
                             net_arch=[64, 64])  # fmt: skip
    save_policy(policy, tmp_path / "policy.pt")
    _, simulated = load_network(tmp_path / "policy.pt")
    obs = np.random.default_rng(0).uniform(-100, 100, (1031, 7)).astype(np.float32)
    assert np.array_equal(
        simulated.predict(obs, deterministic=True)[0],
        judging_form(policy).predict(obs, deterministic=True)[0],
    )


def acc_without_reachability():
    """A problem factory for the test below: the ACC with no reachability model."""
    return dataclasses.replace(make_problem(ACC), reachability=None)


def test_a_problem_without_a_reachability_model_exits_2(tanh_file, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([str(tanh_file), "--problem", "tests.test_verify:acc_without_reachability"])
    assert exit_.value.code == 2 and "no reachability model" in capsys.readouterr().err


@pytest.mark.parametrize("problem_id", [ACC, "FlyingRobot-v0"])
def test_the_jax_substeps_are_the_simulators(problem_id):
    """Reachability.substep iterated over a period gives the env's substates (to 1e-12),
    and the problem with it still pickles."""
    problem = pickle.loads(pickle.dumps(make_problem(problem_id)))  # workers get it pickled
    rng = np.random.default_rng(1)
    state = rng.uniform(problem.x0.low, problem.x0.high)
    action = rng.uniform(-1, 1, problem.action_dim)
    env = gymnasium.make(problem.env_id, **problem.env_kwargs)
    env.reset(options={"initial_state": state, "previous_action": np.zeros(problem.action_dim)})
    expected = env.step(action.astype(np.float32))[-1]["substates"]
    substep = jax.jit(problem.reachability.substep)
    x, got = jnp.asarray(state), []
    for _ in range(len(expected)):
        x = substep(x, jnp.asarray(action.astype(np.float32), dtype=jnp.float64))
        got.append(np.asarray(x))
    np.testing.assert_allclose(np.array(got), expected, rtol=1e-12, atol=1e-12)


def test_without_the_extra_the_command_names_it_and_exits_2(tanh_file, monkeypatch, capsys):
    real = verify_module.importlib.import_module

    def missing(name: str, *args):
        if name in ("jax", "immrax"):
            raise ImportError(f"No module named {name!r}")
        return real(name, *args)

    monkeypatch.setattr(verify_module.importlib, "import_module", missing)
    with pytest.raises(SystemExit) as exit_:
        main([str(tanh_file), "--problem", ACC])
    assert exit_.value.code == 2 and 'pip install "cegil-gym[verify]"' in capsys.readouterr().err


def test_record_adds_verification_and_keeps_the_checkpoint_whole(tmp_path: Path, problem):
    report = {"config": {"problem": ACC}, "iterations": []}
    digest = stage(tmp_path, "report.json", lambda path: write_json(path, report))
    commit(tmp_path, {"report.json": digest}, {"iteration": 1, "status": "done"})
    box = verify_module.BoxVerdict(problem.x0.low, problem.x0.high, "unknown", None)
    result = verify_module.Verification(ACC, problem.x0, (box,), 1.0, 0.5, 50)
    record(tmp_path, result)
    checkpoint, saved = read_report(tmp_path)  # checks every file's SHA-256
    assert saved["verification"]["proven_share"] == 0.0
    assert saved["verification"]["boxes"][0]["verdict"] == "unknown"
    assert checkpoint["iteration"] == 1 and json.loads((tmp_path / CHECKPOINT).read_text())


def test_the_section_and_picture_are_replaced_not_repeated(tmp_path: Path, problem):
    (tmp_path / "report.md").write_text("# Run\n\n| | |\n|---|---|\n")
    low, high = problem.x0.low, problem.x0.high
    mid = low.copy()
    mid[0] = (low[0] + high[0]) / 2
    left_high = high.copy()
    left_high[0] = mid[0]
    boxes = (
        verify_module.BoxVerdict(low, left_high, "proven", 3.0),
        verify_module.BoxVerdict(mid, high, "falsified", None, mid, -1.0),
    )
    result = verify_module.Verification(ACC, problem.x0, boxes, 1.0, 0.5, 50)
    assert result.proven_share == pytest.approx(0.5)
    for _ in range(2):
        add_section(tmp_path, result, problem.state_names)
    page = (tmp_path / "report.md").read_text()
    assert page.startswith("# Run") and page.count("## Verification") == 1
    assert "50.00% of X0's volume proven" in page
    assert (tmp_path / "verification.png").read_bytes().startswith(b"\x89PNG")


def test_a_run_directory_gets_its_verification(tmp_path: Path, problem, capsys):
    """The user's path on a run: policy.pt verified, report.json's "verification" added with
    the checkpoint still whole, the picture and report.md's section written; --problem is
    refused for a run directory."""
    env = gymnasium.make(ACC)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        policy = make_policy("imitation", env.observation_space, env.action_space, net_arch=[8])
    digests = {"policy.pt": stage(tmp_path, "policy.pt", lambda p: save_policy(policy, p))}
    report = {"config": {"problem": ACC, "problem_kwargs": {}}, "iterations": []}
    digests["report.json"] = stage(tmp_path, "report.json", lambda p: write_json(p, report))
    commit(tmp_path, digests, {"iteration": 1, "status": "done"})
    code = main([str(tmp_path), "--x0", "published", "--partition", "1", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == (0 if out["proven_share"] == 1.0 else 1)
    _, saved = read_report(tmp_path)
    assert saved["verification"]["boxes"] == out["boxes"]
    assert "## Verification" in (tmp_path / "report.md").read_text()
    assert (tmp_path / "verification.png").exists()
    with pytest.raises(SystemExit) as exit_:
        main([str(tmp_path), "--problem", ACC])
    assert exit_.value.code == 2 and "for a policy file" in capsys.readouterr().err
