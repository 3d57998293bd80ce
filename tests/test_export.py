"""The deployed controller: ONNX and NumPy exports of a run, checked against torch."""

from __future__ import annotations

import dataclasses
import io
import itertools
import pickle
import warnings
from contextlib import redirect_stdout
from pathlib import Path

import gymnasium as gym
import numpy as np
import onnx
import pytest
import torch

import cegil_gym  # noqa: F401  (registers the envs)
from cegil_gym.deploy import ACTIVATIONS, BLOCK_ROWS, OPSET, ExportedPolicy, Network
from cegil_gym.errors import CheckpointError
from cegil_gym.problems import make_problem
from trainers import environment, evaluate, export
from trainers.export import (
    ExportCheckError,
    check_actions,
    check_closed_loop,
    network_of,
    rho_tolerance,
)
from trainers.policies import ImitationPolicy, act, judging_form, load_policy, make_policy

STANDARD_OPS = {"Sub", "Div", "Gemm", "Relu", "Tanh", "Mul", "Add"}
"""The operators of the paper's network's graph: scaling, ReLU MLP, tanh onto the box."""
SUFFIX = {"onnx": ".onnx", "numpy": ".npz"}


@pytest.fixture(scope="module")
def exports(
    tiny_run: tuple[Path, int], tmp_path_factory: pytest.TempPathFactory
) -> dict[str, tuple[Path, str]]:
    """Both exports of the tiny run through the CLI: format -> (file, what it printed)."""
    run_dir, _ = tiny_run
    directory = tmp_path_factory.mktemp("exports")
    out = {}
    for fmt, suffix in SUFFIX.items():
        path = directory / f"policy{suffix}"
        stdout = io.StringIO()
        with redirect_stdout(stdout):
            assert export.main([str(run_dir), "--format", fmt, "--output", str(path)]) == 0
        out[fmt] = path, stdout.getvalue()
    return out


@pytest.mark.parametrize("fmt", SUFFIX)
def test_export_passes_both_checks_and_acts_as_torch(
    fmt: str, exports: dict[str, tuple[Path, str]], tiny_run: tuple[Path, int]
) -> None:
    path, printed = exports[fmt]
    assert "actions: max |" in printed and "observations of dataset.npz" in printed
    assert "closed loops from held-out starts, in a batch and one at a time" in printed
    assert "closed loop: the same verdict on Phi(p_bar)" in printed
    assert "from all 1,000 uniform starts of X0" in printed and f"wrote {path}" in printed
    policy, exported = load_policy(tiny_run[0] / "policy.pt"), ExportedPolicy.load(path)
    obs = np.random.default_rng(0).uniform(-4, 4, (50, 8))
    action, state = exported.predict(obs, state="kept", deterministic=True)
    assert action.shape == (50, 2) and action.dtype == np.float32 and state == "kept"
    np.testing.assert_allclose(action, act(policy, obs), atol=1e-5)
    single, _ = exported.predict(obs[0])
    exported.predict(obs[1])  # the ONNX path reuses its buffers: `single` must stay a copy
    assert single.shape == (2,)
    np.testing.assert_allclose(single, action[0], atol=1e-6)
    with pytest.raises(ValueError, match=r"takes observations of shape \(8,\)"):
        exported.predict(obs[:, :6])


def test_onnx_graph_has_only_standard_operators_and_a_dynamic_batch(
    exports: dict[str, tuple[Path, str]],
) -> None:
    model = onnx.load(exports["onnx"][0])
    onnx.checker.check_model(model)
    assert {node.op_type for node in model.graph.node} == STANDARD_OPS
    assert [(o.domain, o.version) for o in model.opset_import] == [("", OPSET)]
    (obs,), (action,) = model.graph.input, model.graph.output
    assert (obs.name, action.name) == ("obs", "action")
    batch, width = obs.type.tensor_type.shape.dim
    assert batch.dim_param == "batch" and width.dim_value == 8
    assert obs.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    exported = ExportedPolicy.load(exports["onnx"][0])
    for n in (1, 7):
        assert exported.predict(np.zeros((n, 8)))[0].shape == (n, 2)


def test_evaluate_certifies_the_exported_file(
    exports: dict[str, tuple[Path, str]],
    tiny_run: tuple[Path, int],
    capsys: pytest.CaptureFixture[str],
) -> None:
    run_dir, _ = tiny_run
    printed = {}
    for name, path in (("pt", run_dir / "policy.pt"), ("onnx", exports["onnx"][0])):
        evaluate.main([str(run_dir), "--policy", str(path), "--samples", "64", "--seed", "7"])
        printed[name] = capsys.readouterr().out
    assert printed["onnx"].startswith("certificate: ") and "corners of X0: " in printed["onnx"]
    assert verdicts(printed["onnx"]) == verdicts(printed["pt"])
    with pytest.raises(SystemExit):
        evaluate.main([str(run_dir), "--policy", str(run_dir / "report.json")])
    assert "no policy" in capsys.readouterr().err


def test_evaluate_judges_an_onnx_file_alike_on_one_or_two_workers(
    exports: dict[str, tuple[Path, str]],
    tiny_run: tuple[Path, int],
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Three batches: on two workers each rebuilds the ONNX Runtime session from the bytes."""
    run_dir, _ = tiny_run
    printed = []
    for n_jobs in ("1", "2"):
        evaluate.main([str(run_dir), "--policy", str(exports["onnx"][0]), "--samples", "4100",
                       "--seed", "7", "--n-jobs", n_jobs])  # fmt: skip
        printed.append(capsys.readouterr().out)
    assert printed[0] == printed[1] and "of 4,100 uniform starts" in printed[0]


def test_evaluate_takes_torch_s_threads_from_this_host_not_the_run(
    tiny_run: tuple[Path, int], monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """A run recorded on a larger host must not oversubscribe this one."""
    monkeypatch.setattr(environment, "usable_cores", lambda: 1)
    before = torch.get_num_threads()
    try:
        evaluate.main([str(tiny_run[0]), "--samples", "16", "--seed", "7", "--n-jobs", "1"])
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    capsys.readouterr()


def test_an_onnx_policy_pickles_as_its_model() -> None:
    rng = np.random.default_rng(0)
    network = Network(
        np.zeros(3),
        np.ones(3),
        (rng.normal(size=(3, 4)), rng.normal(size=(4, 2))),
        (np.zeros(4), np.zeros(2)),
        ("relu",),
        True,
        -np.ones(2),
        np.ones(2),
    )
    policy = ExportedPolicy.from_onnx(network.to_onnx())
    obs = rng.uniform(-1, 1, (5, 3)).astype(np.float32)
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(policy)).forward(obs),
                                  policy.forward(obs))  # fmt: skip


REFERENCE = {
    "relu": lambda z: np.maximum(z, 0.0),
    "tanh": np.tanh,
    "sigmoid": lambda z: 1.0 / (1.0 + np.exp(-z)),
}
"""Each hidden activation in float64, the textbook way."""


@pytest.mark.parametrize("squash", [True, False])
@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
def test_every_activation_acts_alike_in_numpy_onnx_and_a_saved_file(
    activation: str, squash: bool
) -> None:
    """Each hidden activation: NumPy's float32 forward is the float64 network's to float32
    rounding, ONNX Runtime's graph (with the activation's standard operator) and a reloaded
    ``.npz`` act the same."""
    rng = np.random.default_rng(4)
    sizes = (5, 16, 16, 2)
    weights = tuple(rng.normal(0, 2 / np.sqrt(a), (a, b)) for a, b in itertools.pairwise(sizes))
    biases = tuple(rng.normal(0, 1, b) for b in sizes[1:])
    network = Network(
        rng.normal(0, 1, 5), rng.uniform(0.5, 2, 5), weights, biases, (activation,) * 2,
        squash, np.array([-1.0, -2.0]), np.array([1.0, 0.5]),
    )  # fmt: skip
    obs = rng.uniform(-4, 4, (300, 5)).astype(np.float32)
    h = (obs.astype(float) - network.mean) / network.std
    for w, b in zip(network.weights[:-1], network.biases[:-1], strict=True):
        h = REFERENCE[activation](h @ w.astype(float) + b)
    z = h @ network.weights[-1].astype(float) + network.biases[-1]
    low, high = network.low.astype(float), network.high.astype(float)
    expected = (low + high) / 2 + (high - low) / 2 * np.tanh(z) if squash else z.clip(low, high)
    actions = network.forward(obs)
    assert actions.dtype == np.float32
    np.testing.assert_allclose(actions, expected, atol=1e-5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # exp(800) would overflow: sigmoid goes through tanh
        far = ACTIVATIONS[activation](np.array([-800.0, 800.0], np.float32))
    ends = {"relu": [0.0, 800.0], "tanh": [-1.0, 1.0], "sigmoid": [0.0, 1.0]}[activation]
    assert far.dtype == np.float32 and far.tolist() == ends
    model = network.to_onnx()
    ops = {node.op_type for node in onnx.load_from_string(model).graph.node}
    assert {"relu": "Relu", "tanh": "Tanh", "sigmoid": "Sigmoid"}[activation] in ops
    np.testing.assert_allclose(ExportedPolicy.from_onnx(model).forward(obs), actions, atol=1e-5)
    loaded = Network.load(io.BytesIO(network.to_npz()))
    assert loaded.activations == (activation,) * 2
    np.testing.assert_array_equal(loaded.forward(obs), actions)


def verdicts(printed: str) -> list[str]:
    """The violation counts and the bound that evaluate printed, without the rho figures."""
    certificate, _, at_corners = printed.splitlines()
    return [certificate.split("; rho")[0], at_corners.split(";")[0]]


def test_a_perturbed_weight_fails_the_checks_with_the_figure(
    exports: dict[str, tuple[Path, str]], tiny_run: tuple[Path, int]
) -> None:
    run_dir, _ = tiny_run
    policy, dataset_obs = (
        load_policy(run_dir / "policy.pt"),
        np.load(run_dir / "dataset.npz")["obs"],
    )
    with np.load(exports["numpy"][0]) as data:
        arrays = dict(data)
    arrays["bias_6"] = arrays["bias_6"] + np.float32(1e-3)  # the output layer, before tanh
    corrupted = ExportedPolicy.from_network(Network.load(_npz(**arrays)), "the corrupted export")
    with pytest.raises(ExportCheckError, match=r"the corrupted export differs from the torch "
                       r"policy by \d\.\d{3}e-0[34] > 1e-05 at observation \d+ of"):  # fmt: skip
        check_actions(policy, corrupted, dataset_obs)
    with pytest.raises(ExportCheckError, match=r"the corrupted export differs"):
        check_actions(policy, corrupted, dataset_obs[:20], one_at_a_time=True)
    arrays["bias_6"] = arrays["bias_6"] + np.float32(0.5)
    wrong = ExportedPolicy.from_network(Network.load(_npz(**arrays)), "the wrong export")
    with pytest.raises(ExportCheckError, match=r"in closed loop from start \d+ of 32 \(seed 7\), "
                       r"x0 = \[.*\]: rho .* with the wrong export"):  # fmt: skip
        check_closed_loop(policy, wrong, make_problem("FlyingRobot-v0"), samples=32, seed=7)


def test_the_closed_loop_tolerance_grows_with_rho_and_matches_infinities_exactly() -> None:
    # The tiny run's export once differed by 1.07e-3 at rho -23.88: rounding, not a defect.
    assert rho_tolerance(np.array([0.0, -23.88, 2.0]))[1] > 1.07e-3
    assert rho_tolerance(0.0) == pytest.approx(1e-3)
    assert rho_tolerance(np.array([np.inf, -np.inf])).tolist() == [0.0, 0.0]


@pytest.mark.parametrize(
    ("name", "kwargs"),
    [
        ("imitation", {"net_arch": [16, 16]}),
        ("td3", {"net_arch": [16]}),
        ("ppo", {"net_arch": {"pi": [16], "vf": []}}),
    ],
)
def test_sb3_policies_export_as_they_act(name: str, kwargs: dict) -> None:
    env = gym.make("FlyingRobot-v0")
    with torch.random.fork_rng():
        torch.manual_seed(1)
        policy = make_policy(name, env.observation_space, env.action_space, **kwargs)
    obs = np.random.default_rng(0).uniform(-3, 3, (64, 8)).astype(np.float32)
    if name == "imitation":
        policy.normalizer.fit(torch.as_tensor(obs))
    if name == "ppo":  # the Gaussian mean leaves the box: the export clips it as predict does
        with torch.no_grad():
            policy.action_net.bias.copy_(torch.tensor([1.5, 0.0]))
    expected = act(policy, obs)
    network = network_of(policy)
    assert network.squash == (name != "ppo")
    onnx_policy = ExportedPolicy.from_onnx(network.to_onnx())
    for exported in (ExportedPolicy.from_network(network), onnx_policy):
        assert check_actions(policy, exported, obs) <= 1e-6
    np.testing.assert_allclose(network.forward(obs[0]), expected[0], atol=1e-6)
    if name == "ppo":
        assert (expected[:, 0] == 1.0).all()


@pytest.mark.parametrize("rows", [0, 1, BLOCK_ROWS, 2 * BLOCK_ROWS + 37])
def test_a_batch_in_blocks_acts_as_the_policy(rows: int) -> None:
    """Blocks of BLOCK_ROWS rows, the last one short, and batches of any leading shape."""
    env = gym.make("FlyingRobot-v0")
    with torch.random.fork_rng():
        torch.manual_seed(2)
        policy = make_policy("imitation", env.observation_space, env.action_space)
    obs = np.random.default_rng(3).uniform(-3, 3, (rows, 8)).astype(np.float32)
    policy.normalizer.fit(torch.as_tensor(np.r_[obs, -obs, np.ones((2, 8), np.float32)]))
    network = network_of(policy)
    actions = network.forward(obs)
    assert actions.shape == (rows, 2) and actions.dtype == np.float32
    expected = act(policy, obs) if rows else np.zeros((0, 2), np.float32)
    np.testing.assert_allclose(actions, expected, atol=1e-6)
    np.testing.assert_array_equal(network.forward(obs[None]), actions[None])


def test_a_policy_it_cannot_express_is_refused_by_name() -> None:
    env = gym.make("FlyingRobot-v0")
    sac = make_policy("stable_baselines3.sac.policies:SACPolicy", env.observation_space,
                      env.action_space, net_arch=[8])  # fmt: skip
    with pytest.raises(ValueError, match="cannot export a SACPolicy"):
        network_of(sac)
    with pytest.raises(ValueError, match="is not a cegil-gym network: no"):
        Network.load(_npz(mean=np.zeros(8)))


def test_judging_form_is_the_network_where_a_network_can_express_it(
    tiny_run: tuple[Path, int],
) -> None:
    """What the trainer simulates to judge its network: the ONNX export of an MLP policy, any
    other policy (or the expert, no SB3 policy) as it is."""
    policy = load_policy(tiny_run[0] / "policy.pt")
    fast = judging_form(policy)
    assert isinstance(fast, ExportedPolicy) and "ImitationPolicy" in fast.source
    obs = np.random.default_rng(1).uniform(-4, 4, (64, 8))
    np.testing.assert_allclose(fast.predict(obs)[0], policy.predict(obs, deterministic=True)[0],
                               atol=1e-5)  # fmt: skip
    env = gym.make("FlyingRobot-v0")
    sac = make_policy("stable_baselines3.sac.policies:SACPolicy", env.observation_space,
                      env.action_space, net_arch=[8])  # fmt: skip
    assert judging_form(sac) is sac
    assert judging_form(fast) is fast


def test_the_judging_form_acts_the_same_in_any_batch_and_on_any_threads(
    tiny_run: tuple[Path, int],
) -> None:
    """A state's action is the same bits alone, in a batch of any size and on 1 or 2 threads:
    what makes a counter-example's rho the one the falsifier saw, whatever batch validation or
    a replay puts it in. NumPy's OpenBLAS products round with the batch's rows."""
    policy = load_policy(tiny_run[0] / "policy.pt")
    judged = judging_form(policy)
    obs = np.random.default_rng(3).uniform(-4, 4, (1031, 8)).astype(np.float32)
    actions = judged.predict(obs)[0]
    for rows in (1, 2, 7, 64, 513):
        np.testing.assert_array_equal(judged.predict(obs[:rows])[0], actions[:rows])
    np.testing.assert_array_equal(judged.predict(obs[5])[0], actions[5])
    two = ExportedPolicy.from_onnx(network_of(policy).to_onnx(), threads=2)
    np.testing.assert_array_equal(two.predict(obs)[0], actions)


def _npz(**arrays: np.ndarray) -> io.BytesIO:
    """An in-memory .npz file of ``arrays``, ready to read."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    buffer.seek(0)
    return buffer


def test_a_network_with_nan_or_inf_weights_is_refused_by_name() -> None:
    good = Network(np.zeros(2), np.ones(2), (np.eye(2),), (np.zeros(2),), (), True,
                   -np.ones(2), np.ones(2))  # fmt: skip
    weight = np.eye(2)
    weight[0, 1] = np.nan
    with pytest.raises(ValueError, match=r"weight_0 holds 1 NaN or infinite entries of 4"):
        dataclasses.replace(good, weights=(weight,))
    broken = good.to_npz()  # a saved file whose bias went infinite
    arrays = dict(np.load(io.BytesIO(broken)))
    arrays["bias_0"] = np.array([np.inf, 0.0], np.float32)
    with pytest.raises(CheckpointError, match=r"not a usable network: Network's bias_0 holds 1"):
        Network.load(_npz(**arrays))


class HalfAction(ImitationPolicy):
    """A user's network whose action is its own code's: half the network's squashed action."""

    def _predict(self, observation, deterministic=True):
        return 0.5 * super()._predict(observation, deterministic)


def test_a_subclass_that_overrides_the_action_is_judged_as_it_acts() -> None:
    """The loop falsifies, validates and certifies what it trained: a subclass overriding
    ``_predict`` is simulated through its own ``predict``, not as its base network, and
    export refuses it by name."""
    env = gym.make("FlyingRobot-v0")
    policy = make_policy("tests.test_export:HalfAction", env.observation_space, env.action_space)
    assert judging_form(policy) is policy
    with pytest.raises(ValueError, match=r"overrides HalfAction\._predict"):
        network_of(policy)
    obs = np.random.default_rng(2).uniform(-4, 4, (16, 8))
    plain = ImitationPolicy(env.observation_space, env.action_space)
    plain.load_state_dict(policy.state_dict())
    ours, base = policy.predict(obs)[0], judging_form(plain).predict(obs)[0]
    assert not np.allclose(ours, base, atol=1e-3)  # judging the base network would differ


def test_an_adaptive_cruise_run_exports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A one-iteration ACC run (~7 s of CPU, 20 s wall on a loaded 2-core machine), exported."""
    from trainers.cegil_dagger import main

    main(["--problem", "AdaptiveCruise-v0", "--eps", "10,5.1,1,1,5,1", "--k-max", "1",
          "--epochs", "5", "--budget", "24", "--validation", "16", "--final-search", "64",
          "--certificate", "16",
          "--n-jobs", "1", "--no-progress", "--output-dir", str(tmp_path)])  # fmt: skip
    (run_dir,) = tmp_path.iterdir()
    capsys.readouterr()
    assert export.main([str(run_dir)]) == 0
    assert "closed loop: the same verdict" in capsys.readouterr().out
    exported = ExportedPolicy.load(run_dir / "policy.onnx")
    assert exported.predict(np.zeros(7))[0].shape == (1,)
