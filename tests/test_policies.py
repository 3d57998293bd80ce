"""Tests of trainers.policies: fitting, saving and loading SB3 policies by RMSE imitation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.logger import configure
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.td3.policies import TD3Policy

import trainers
from cegil_gym.errors import ConfigurationError
from trainers.config import Config
from trainers.dataset import Dataset
from trainers.policies import (
    ImitationPolicy,
    act,
    class_path,
    fit_policy,
    load_policy,
    make_policy,
    network_of,
    outgrown,
    rmse,
    save_policy,
    split_indices,
)

OBS_SPACE = spaces.Box(-5.0, 5.0, shape=(8,), dtype=np.float32)
ACT_SPACE = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
NAMES = ["imitation", "ppo", "td3"]
CLASSES = {"imitation": ImitationPolicy, "ppo": ActorCriticPolicy, "td3": TD3Policy}
# Small networks keep the suite fast; the default architecture is checked separately.
SMALL = {"net_arch": [64, 64]}


def target_data(n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """Observations and a smooth target a = tanh(W obs), the second input unscaled."""
    rng = np.random.default_rng(0)
    obs = rng.uniform(-3.0, 3.0, size=(n, 8)).astype(np.float32)
    obs[:, 1] *= 0.1  # a badly scaled input for the scaling layer
    weights = rng.normal(0.0, 0.4, size=(8, 2))
    return obs, np.tanh(obs @ weights)


def build(name: str, seed: int = 0, **kwargs) -> BasePolicy:
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return make_policy(name, OBS_SPACE, ACT_SPACE, **(SMALL | kwargs))


def quick_fit(policy: BasePolicy, data, **kwargs):
    options = {"epochs": 60, "batch_size": 256, "lr": 1e-3, "patience": 15, "num_threads": 1}
    with torch.random.fork_rng():
        return fit_policy(policy, data, **(options | kwargs))


@pytest.mark.parametrize("name", NAMES)
def test_fit_lowers_validation_rmse(name: str) -> None:
    obs, actions = target_data()
    policy = build(name)
    before = rmse(torch.as_tensor(act(policy, obs)), torch.as_tensor(actions, dtype=torch.float32))
    report = quick_fit(policy, (obs, actions))
    assert report.val_rmse < 0.25 * before.item()
    assert report.val_rmse < 0.15
    assert report.epochs_run == len(report.train_history) == len(report.val_history)
    assert report.val_rmse == pytest.approx(report.val_history[report.best_epoch])


def test_a_sample_stays_on_its_side_of_the_split_as_the_dataset_grows() -> None:
    """The split of the first n samples is the start of the split of n + m: a warm fit is not
    validated on samples that the fit before it trained on."""
    train, val = split_indices(10_000, 0.1, seed=3)
    grown_train, grown_val = split_indices(12_345, 0.1, seed=3)
    np.testing.assert_array_equal(grown_train[: len(train)], train)
    np.testing.assert_array_equal(grown_val[: len(val)], val)
    assert 900 < len(val) < 1100 and len(train) + len(val) == 10_000
    assert not np.array_equal(split_indices(10_000, 0.1, seed=4)[1], val)
    with pytest.raises(ValueError, match="1 samples cannot be split"):
        split_indices(1, 0.1, seed=0)


@pytest.mark.parametrize("name", NAMES)
def test_reported_rmse_matches_an_independent_computation(name: str) -> None:
    obs, actions = target_data(600)
    policy = build(name)
    report = quick_fit(policy, (obs, actions), epochs=5)
    for index, reported in (
        (report.train_index, report.train_rmse),
        (report.val_index, report.val_rmse),
    ):
        predicted, _ = policy.predict(obs[index], deterministic=True)
        expected = np.sqrt(np.mean(np.sum((predicted - actions[index]) ** 2, axis=1)))
        assert reported == pytest.approx(expected, rel=1e-5)
    assert len(np.intersect1d(report.train_index, report.val_index)) == 0
    assert len(report.train_index) + len(report.val_index) == len(obs)


@pytest.mark.parametrize("name", NAMES)
def test_save_load_round_trip(name: str, tmp_path) -> None:
    obs, actions = target_data(300)
    policy = build(name)
    quick_fit(policy, (obs, actions), epochs=2)
    path = tmp_path / "policy.pt"
    save_policy(policy, path)
    loaded = trainers.load_policy(path)
    assert type(loaded) is CLASSES[name]
    np.testing.assert_array_equal(act(loaded, obs), act(policy, obs))
    # SB3's own loader reads the same file.
    reloaded = CLASSES[name].load(str(path))
    np.testing.assert_array_equal(reloaded.predict(obs, deterministic=True)[0], act(policy, obs))


def test_imitation_policy_save_keeps_the_scaling_layer(tmp_path) -> None:
    obs, actions = target_data(300)
    policy = build("imitation")
    quick_fit(policy, (obs, actions), epochs=1)
    path = tmp_path / "policy.pt"
    policy.save(str(path))
    loaded = trainers.load_policy(path)
    torch.testing.assert_close(loaded.normalizer.std, policy.normalizer.std)
    assert loaded.net_arch == [64, 64]


def test_td3_targets_follow_the_fitted_actor() -> None:
    obs, actions = target_data(300)
    policy = build("td3")
    quick_fit(policy, (obs, actions), epochs=2)
    for fitted, target in zip(
        policy.actor.parameters(), policy.actor_target.parameters(), strict=True
    ):
        torch.testing.assert_close(fitted, target)


@pytest.mark.parametrize("name", NAMES)
def test_predict_shapes_dtypes_and_bounds(name: str) -> None:
    policy = build(name)
    # Far-out observations drive unsquashed outputs (PPO's Gaussian mean) past the box.
    obs = np.random.default_rng(1).uniform(-1e3, 1e3, size=(64, 8)).astype(np.float32)
    batch, state = policy.predict(obs, deterministic=True)
    assert state is None
    assert batch.shape == (64, 2)
    assert batch.dtype == np.float32
    assert np.all(np.abs(batch) <= 1.0)
    single, _ = policy.predict(obs[0], deterministic=True)
    assert single.shape == (2,)
    fast = act(policy, obs)
    assert fast.dtype == np.float32
    np.testing.assert_allclose(fast, batch, atol=1e-6)
    assert act(policy, obs[0]).shape == (2,)


def test_default_network_is_the_papers() -> None:
    policy = make_policy("imitation", OBS_SPACE, ACT_SPACE)
    linear = [m for m in policy.mlp if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linear] == [256] * 6 + [2]
    assert isinstance(policy.mlp[-1], torch.nn.Tanh)
    assert sum(isinstance(m, torch.nn.ReLU) for m in policy.mlp) == 6


class UserPolicy(ImitationPolicy):
    """A user policy plugged in by import path (a subclass inherits its parent's adapter)."""


def test_import_path_plug_in(tmp_path) -> None:
    policy = build(class_path(UserPolicy))
    assert type(policy) is UserPolicy
    obs, actions = target_data(400)
    report = quick_fit(policy, (obs, actions), epochs=10, batch_size=32)
    # The inherited adapter fitted the scaling layer.
    torch.testing.assert_close(
        policy.normalizer.mean, torch.as_tensor(obs).mean(0), atol=0.2, rtol=0
    )
    assert report.val_rmse < 0.5 * report.val_history[0]
    path = tmp_path / "policy.pt"
    save_policy(policy, path)
    assert type(trainers.load_policy(path)) is UserPolicy


def test_plug_in_with_default_adapter() -> None:
    # SAC is not registered: fit_policy trains it through its differentiable _predict.
    policy = build("stable_baselines3.sac.policies:SACPolicy")
    obs, actions = target_data(400)
    before = rmse(torch.as_tensor(act(policy, obs)), torch.as_tensor(actions, dtype=torch.float32))
    report = quick_fit(policy, (obs, actions), epochs=10)
    assert report.val_rmse < 0.7 * before.item()


@pytest.mark.parametrize(
    ("name", "error"),
    [
        ("nonsense", ValueError),
        ("gymnasium.spaces:Box", TypeError),
    ],
)
def test_bad_policy_names(name: str, error: type[Exception]) -> None:
    with pytest.raises(error):
        make_policy(name, OBS_SPACE, ACT_SPACE)


def test_load_policy_needs_the_class(tmp_path) -> None:
    path = tmp_path / "plain.pt"
    BasePolicy.save(build("ppo"), str(path))
    with pytest.raises(ValueError, match="policy class"):
        trainers.load_policy(path)


def test_fit_accepts_a_dataset_and_logs(tmp_path) -> None:
    obs, actions = target_data(300)
    data = Dataset(obs, actions, np.zeros(len(obs), dtype=int), np.zeros(len(obs)))
    logger = configure(str(tmp_path), ["csv"])
    report = quick_fit(build("imitation"), data, epochs=3, logger=logger)
    logger.close()
    logged = np.genfromtxt(tmp_path / "progress.csv", delimiter=",", names=True)
    np.testing.assert_allclose(logged["trainval_rmse"], report.val_history, rtol=1e-6)
    np.testing.assert_array_equal(logged["trainepoch"], [0, 1, 2])


def test_cosine_schedule_decays_the_lr_to_zero_at_the_last_epoch() -> None:
    """lr after epoch k of K is lr (1 + cos(pi k / K)) / 2, whatever the batches per epoch;
    constant stays at lr, and an unknown schedule is refused."""
    obs, actions = target_data(300)
    epochs, lr = 4, 2e-3
    kwargs = dict(epochs=epochs, lr=lr, batch_size=64, patience=epochs)
    cosine = fit_policy(build("imitation"), (obs, actions), schedule="cosine", **kwargs)
    k = np.arange(1, epochs + 1)
    np.testing.assert_allclose(cosine.lr_history, lr * (1 + np.cos(np.pi * k / epochs)) / 2,
                               atol=1e-12)  # fmt: skip
    constant = fit_policy(build("imitation"), (obs, actions), **kwargs)
    np.testing.assert_array_equal(constant.lr_history, np.full(epochs, lr))
    with pytest.raises(ValueError, match="schedule must be one of"):
        fit_policy(build("imitation"), (obs, actions), schedule="step")


def test_fit_rejects_bad_data() -> None:
    obs, actions = target_data(100)
    with pytest.raises(ValueError, match="actions"):
        fit_policy(build("imitation"), (obs, actions[:, :1]))
    with pytest.raises(ValueError, match="val_fraction"):
        fit_policy(build("imitation"), (obs, actions), val_fraction=0.0)


def test_fit_is_reproducible() -> None:
    obs, actions = target_data(300)
    first = quick_fit(build("imitation"), (obs, actions), epochs=3)
    second = quick_fit(build("imitation"), (obs, actions), epochs=3)
    np.testing.assert_array_equal(first.val_history, second.val_history)


def test_the_fitted_weights_do_not_depend_on_torch_s_threads() -> None:
    """Why ``torch_threads`` may follow the host's cores: 1 and 2 threads fit the same
    network (the paper's 256-wide layers, where the products split across threads)."""
    obs, actions = target_data(1200)
    fits = []
    for threads in (1, 2):
        policy = build("imitation", net_arch=[256, 256])
        quick_fit(policy, (obs, actions), epochs=3, num_threads=threads)
        fits.append(torch.cat([p.detach().flatten() for p in policy.parameters()]))
    assert torch.equal(*fits)


def test_data_that_outgrew_the_scaling_layer_is_told() -> None:
    obs, actions = target_data()
    narrow = obs.copy()
    narrow[:, 5] *= 1e-3  # an input that barely moved in the first data, as level attitude
    policy = build("imitation")
    quick_fit(policy, (narrow, actions), epochs=1)
    assert not outgrown(policy, narrow) and not outgrown(policy, narrow * 5)
    assert outgrown(policy, obs)  # input 5 now spreads 1,000 times wider
    assert not outgrown(build("ppo"), obs)  # no scaling layer, nothing to outgrow


def test_ignored_inputs_change_nothing_and_export_as_zero_rows(tmp_path) -> None:
    obs, actions = target_data(500)
    policy = build("imitation", ignored=[1, 5])
    quick_fit(policy, (obs, actions), epochs=2)
    moved = obs.copy()
    moved[:, [1, 5]] = np.random.default_rng(1).uniform(-5, 5, (len(obs), 2))
    np.testing.assert_array_equal(act(policy, obs), act(policy, moved))
    network = network_of(policy)
    assert not network.weights[0][[1, 5]].any() and network.weights[0][0].any()
    np.testing.assert_allclose(network.forward(moved), act(policy, obs), atol=1e-6)
    save_policy(policy, tmp_path / "p.pt")
    np.testing.assert_array_equal(act(load_policy(tmp_path / "p.pt"), moved), act(policy, obs))
    with pytest.raises(ConfigurationError, match="not among the 8 inputs"):
        build("imitation", ignored=[8])


def test_ignore_states_are_named_and_need_the_imitation_policy() -> None:
    names = ("a", "b", "c")
    assert Config(ignore_states="c,a").policy_kwargs(names) == {"ignored": [2, 0]}
    with pytest.raises(ConfigurationError, match=r"names \['z'\], which are no states"):
        Config(ignore_states="a,z").policy_kwargs(names)
    with pytest.raises(ConfigurationError, match="needs the imitation policy"):
        Config(ignore_states="a", policy="ppo").policy_kwargs(names)
