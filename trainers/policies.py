"""The learner: the paper's imitation network as an SB3 policy, and RMSE fitting of any policy.

* :class:`ImitationPolicy` is the network of the paper (Section V): a scaling layer fitted on
  the data, 6 hidden layers of 256 ReLU, a tanh output onto the action box.
* :func:`fit_policy` is ``Train`` (Algorithm 1): Adam on the RMSE loss
  ``sqrt(mean_k ||u_k - u_hat_k||^2)`` (Section III-A), a seeded validation split and early
  stopping on the validation RMSE, restoring the best weights.
* :func:`make_policy` builds a policy by name (``"imitation"``, ``"ppo"``, ``"td3"``) or by the
  import path ``"package.module:ClassName"`` of any SB3 ``BasePolicy`` subclass;
  :func:`save_policy` / :func:`load_policy` store and restore one with its class.
* :func:`act` evaluates a NumPy batch without ``predict``'s per-call checks.

Actions. Every function here works in the env's action units (what ``predict`` returns) and
mirrors ``BasePolicy.predict``: a policy with ``squash_output`` outputs [-1, 1], mapped affinely
onto the action box; any other policy's output is clipped to the box. The training loss uses
the action before clipping, so that its gradient does not vanish outside the box; the reported
RMSEs use the deployed, clipped action (clipping onto a box that holds the targets can only
lower the error).

Adding a policy. :func:`fit_policy` needs a differentiable deterministic action. By default it
is ``policy._predict(obs, deterministic=True)``, which SB3 policies compute without
``no_grad`` (``predict`` adds it): the Gaussian mean for ``ActorCriticPolicy``, the actor for
``TD3Policy``/``SACPolicy``. A class whose ``_predict`` is not differentiable, or which needs
work before or after fitting, registers an :class:`Adapter`::

    register_adapter(MyPolicy, Adapter(action=lambda policy, obs: policy.mean_action(obs)))

Adapters are looked up along the class's MRO, so subclasses inherit them. The class must be
constructible as ``Class(observation_space, action_space, **kwargs)``; an ``lr_schedule``
argument, if required, gets a constant one (the fitter uses its own Adam).
"""

from __future__ import annotations

import copy
import importlib
import inspect
import math
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import FlattenExtractor, create_mlp
from stable_baselines3.common.utils import ConstantSchedule
from stable_baselines3.td3.policies import TD3Policy
from torch import nn
from tqdm.auto import tqdm

from cegil_gym.deploy import ExportedPolicy, Network
from cegil_gym.errors import CheckpointError, ConfigurationError, PolicyTypeError
from cegil_gym.rollout import Policy
from trainers.config import DEFAULT_NET_ARCH, SCHEDULES, Schedule
from trainers.dataset import Dataset
from trainers.storage import atomic_write

POLICY_ALIASES: dict[str, str] = {
    "imitation": "trainers.policies:ImitationPolicy",
    "ppo": "stable_baselines3.common.policies:ActorCriticPolicy",
    "td3": "stable_baselines3.td3.policies:TD3Policy",
}
"""Short names accepted by :func:`make_policy`."""
# Learning rate given to policies that require an lr_schedule (PPO's default); it only sets up
# the policy's own optimizer, which fit_policy does not use.
_DEFAULT_SCHEDULE_LR = 3e-4


class Standardize(nn.Module):
    """The scaling layer: ``(x - mean) / std`` with statistics fitted on data.

    The statistics are buffers, so they are saved and loaded with the weights.

    :param dim: input size.
    """

    def __init__(self, dim: int, ignored: Sequence[int] = ()) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        keep = torch.ones(dim)
        keep[list(ignored)] = 0.0
        # Not saved: the policy's ``ignored`` argument rebuilds it, and older files load as is.
        self.register_buffer("keep", keep, persistent=False)

    def fit(self, x: torch.Tensor) -> None:
        """Set the statistics from samples ``x`` of shape (N, dim)."""
        std = x.std(dim=0, unbiased=False)
        self.mean.copy_(x.mean(dim=0))
        # A constant input (e.g. u_{k-1} = 0 on every sample) is centred but not scaled.
        self.std.copy_(torch.where(std > 1e-8, std, torch.ones_like(std)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std * self.keep


class ImitationPolicy(BasePolicy):
    """The paper's imitation network as a stable-baselines3 policy (deterministic).

    Observation -> :class:`Standardize` -> hidden ReLU layers -> linear -> tanh. The tanh output
    is SB3's squashed action, which ``predict`` maps onto the action box.

    :param observation_space: a 1-D ``Box``, e.g. (x, u_{k-1}) of FlyingRobot-v0.
    :param action_space: a 1-D bounded ``Box``.
    :param net_arch: sizes of the hidden layers.
    :param activation_fn: activation of the hidden layers.
    :param ignored: indices of observation inputs the network does not read (the scaling
        layer gives 0 there), e.g. states the expert's action does not depend on, so that the
        learner cannot depend on them where its data is thin.
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        ignored: Sequence[int] = (),
    ) -> None:
        named_spaces = {"observation_space": observation_space, "action_space": action_space}
        for name, space in named_spaces.items():
            if not isinstance(space, spaces.Box) or len(space.shape) != 1:
                raise ConfigurationError(f"ImitationPolicy needs a 1-D Box {name}, got {space}")
        if not action_space.is_bounded():
            raise ConfigurationError(
                f"ImitationPolicy needs a bounded action_space, got {action_space}"
            )
        super().__init__(observation_space, action_space, squash_output=True)
        self.net_arch = list(DEFAULT_NET_ARCH if net_arch is None else net_arch)
        self.activation_fn = activation_fn
        obs_dim, act_dim = observation_space.shape[0], action_space.shape[0]
        outside = [i for i in ignored if not 0 <= i < obs_dim]
        if outside:
            raise ConfigurationError(
                f"ImitationPolicy: ignored inputs {outside} are not among the {obs_dim} inputs"
            )
        self.ignored = sorted(set(ignored))
        self.normalizer = Standardize(obs_dim, self.ignored)
        self.mlp = nn.Sequential(
            *create_mlp(obs_dim, act_dim, self.net_arch, activation_fn, squash_output=True)
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Squashed action in [-1, 1], shape (B, act_dim)."""
        obs = preprocess_obs(obs, self.observation_space)
        return self.mlp(self.normalizer(obs))

    def _predict(self, observation: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        return self(observation)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        del data["normalize_images"]
        data.update(net_arch=self.net_arch, activation_fn=self.activation_fn)
        if self.ignored:
            data.update(ignored=self.ignored)
        return data

    def save(self, path: str) -> None:
        """Save like SB3 (``ImitationPolicy.load`` reads it) and record the class for
        :func:`load_policy`."""
        save_policy(self, path)


@dataclass(frozen=True)
class Adapter:
    """What :func:`fit_policy` needs to train a policy class.

    :param action: differentiable deterministic action of a batch of observations, in the
        policy's output units (squashed [-1, 1] if ``policy.squash_output``).
    :param before_fit: called with the training observations before the first step, e.g. to
        fit a scaling layer.
    :param after_fit: called once the best weights are restored, e.g. to sync target networks.
    """

    action: Callable[[BasePolicy, torch.Tensor], torch.Tensor]
    before_fit: Callable[[BasePolicy, torch.Tensor], None] | None = None
    after_fit: Callable[[BasePolicy], None] | None = None


def _predict_action(policy: BasePolicy, obs: torch.Tensor) -> torch.Tensor:
    return policy._predict(obs, deterministic=True)


def _fit_scaling_layer(policy: BasePolicy, obs: torch.Tensor) -> None:
    policy.normalizer.fit(obs)


OUTGROWN = 10.0
"""How many times its scaling layer's std the data may spread along an input before a
network is not worth going on training (:func:`outgrown`)."""


def outgrown(policy: BasePolicy, obs: np.ndarray) -> bool:
    """Whether ``obs`` spread along some input more than :data:`OUTGROWN` times the std that
    ``policy``'s scaling layer was fitted with (policies without one: never).

    Such inputs reach the first layer at tens of stds or more: the previous network has
    nothing to say there, and a warm fit from it cannot fix that. QuadRotor-v0's first data
    has level attitude (X0's roll and pitch are 0, std ~1e-2 rad); the falsifier's traces tilt
    and yaw by 10 to 100 times that, and the warm fits went from RMSE 0.01 to 0.43 where a
    fresh fit of the same data reached 0.004.
    """
    normalizer = getattr(policy, "normalizer", None)
    if not isinstance(normalizer, Standardize):
        return False
    spread = np.asarray(obs, dtype=np.float64).std(axis=0)
    return bool((spread > OUTGROWN * normalizer.std.cpu().numpy()).any())


def _sync_td3_targets(policy: BasePolicy) -> None:
    # TD3 fine-tuning starts from actor_target; a stale target would undo the imitation.
    policy.actor_target.load_state_dict(policy.actor.state_dict())


DEFAULT_ADAPTER = Adapter(action=_predict_action)
"""Used for classes without a registered adapter: SB3's ``_predict``, deterministic."""
_ADAPTERS: dict[type[BasePolicy], Adapter] = {
    ImitationPolicy: Adapter(action=_predict_action, before_fit=_fit_scaling_layer),
    TD3Policy: Adapter(action=_predict_action, after_fit=_sync_td3_targets),
}


def register_adapter(policy_class: type[BasePolicy], adapter: Adapter) -> None:
    """Tell :func:`fit_policy` how to train ``policy_class`` and its subclasses."""
    _ADAPTERS[policy_class] = adapter


def adapter_for(policy: BasePolicy) -> Adapter:
    """The adapter of the nearest class in ``policy``'s MRO, else :data:`DEFAULT_ADAPTER`."""
    return next(
        (_ADAPTERS[cls] for cls in type(policy).__mro__ if cls in _ADAPTERS), DEFAULT_ADAPTER
    )


def box_action(policy: BasePolicy, obs: torch.Tensor) -> torch.Tensor:
    """Differentiable deterministic action in the env's units, before clipping to the box."""
    action = adapter_for(policy).action(policy, obs)
    if policy.squash_output:
        low, high = _action_bounds(policy)
        action = low + 0.5 * (action + 1.0) * (high - low)
    return action


def deployed_action(policy: BasePolicy, obs: torch.Tensor) -> torch.Tensor:
    """The action ``predict(obs, deterministic=True)`` returns, as a tensor (B, act_dim)."""
    low, high = _action_bounds(policy)
    return torch.clamp(box_action(policy, obs), low, high)


def act(policy: BasePolicy, obs: np.ndarray) -> np.ndarray:
    """Deterministic actions of a batch, as ``predict`` gives them but without its overhead.

    :param obs: observations, shape (B, obs_dim) or (obs_dim,).
    :return: float32 actions in the action box, shape (B, act_dim) or (act_dim,).
    """
    policy.set_training_mode(False)
    obs_tensor = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=policy.device)
    with torch.no_grad():
        action = deployed_action(policy, obs_tensor.reshape(-1, obs_tensor.shape[-1]))
    return action.cpu().numpy().reshape(*obs_tensor.shape[:-1], -1)


_ACTIVATION_NAMES = {nn.ReLU: "relu", nn.Tanh: "tanh"}


def network_of(policy: BasePolicy) -> Network:
    """The deployed action of an MLP policy as a :class:`Network` of its weights.

    Handles the paper's :class:`ImitationPolicy` (scaling layer, squashed), TD3's actor
    (squashed) and PPO's ``ActorCriticPolicy`` (the Gaussian mean, clipped), with flat
    observations and ReLU or Tanh layers.

    :raises ValueError: a class or a layer that a Network cannot express, naming it.
    """
    overridden = _overrides(policy)
    if overridden:
        raise ValueError(
            f"cannot take {type(policy).__name__}'s action from its weights: it overrides "
            f"{', '.join(overridden)}, so its action is its own code's, not its layers'"
        )
    obs_dim = policy.observation_space.shape[0]
    mean, std = np.zeros(obs_dim), np.ones(obs_dim)
    if isinstance(policy, ImitationPolicy):
        mean, std = policy.normalizer.mean.cpu().numpy(), policy.normalizer.std.cpu().numpy()
        extractors, modules = [], list(policy.mlp)
    elif isinstance(policy, TD3Policy):
        extractors, modules = [policy.actor.features_extractor], list(policy.actor.mu)
    elif isinstance(policy, ActorCriticPolicy):
        extractors = [policy.pi_features_extractor]
        modules = [*policy.mlp_extractor.policy_net, policy.action_net]
    else:
        raise ValueError(
            f"cannot export a {type(policy).__name__}: trainers.export knows ImitationPolicy, "
            "TD3Policy and ActorCriticPolicy"
        )
    if not all(isinstance(e, FlattenExtractor) for e in extractors):
        raise ValueError(
            f"cannot export {type(policy).__name__} with a features extractor "
            f"{[type(e).__name__ for e in extractors]}: only FlattenExtractor"
        )
    weights, biases, activations = [], [], []
    for i, module in enumerate(modules):
        if isinstance(module, nn.Linear):
            weights.append(module.weight.detach().cpu().numpy().T)
            biases.append(module.bias.detach().cpu().numpy())
        elif type(module) in _ACTIVATION_NAMES and len(activations) < len(weights):
            activations.append(_ACTIVATION_NAMES[type(module)])
        else:
            raise ValueError(f"cannot export layer {i} of {type(policy).__name__}: {module}")
    if isinstance(policy, ImitationPolicy):  # an ignored input's row of the first layer is 0
        weights[0] = weights[0] * policy.normalizer.keep.cpu().numpy()[:, None]
    # create_mlp(squash_output=True) ends with a Tanh: the squash, not a hidden layer's.
    squash = len(activations) == len(weights)
    if squash != policy.squash_output or (squash and activations.pop() != "tanh"):
        raise ValueError(
            f"{type(policy).__name__}: squash_output={policy.squash_output} but its last layer "
            f"is {modules[-1]}"
        )
    low, high = policy.action_space.low, policy.action_space.high
    return Network(mean, std, tuple(weights), tuple(biases), tuple(activations), squash, low, high)


_ACTION_METHODS = {
    ImitationPolicy: ("predict", "_predict", "forward"),
    TD3Policy: ("predict", "_predict", "forward"),
    ActorCriticPolicy: (
        "predict", "_predict", "forward", "get_distribution", "_get_action_dist_from_latent",
        "extract_features",
    ),
}  # fmt: skip
"""The methods through which each class :func:`network_of` knows computes its action."""


def _overrides(policy: BasePolicy) -> list[str]:
    """The action methods that ``policy``'s class (a user's subclass) defines anew."""
    for base, names in _ACTION_METHODS.items():
        if isinstance(policy, base):
            cls = type(policy)
            return [f"{cls.__name__}.{n}" for n in names if getattr(cls, n) is not getattr(base, n)]
    return []


def judging_form(policy: Policy) -> Policy:
    """``policy`` as the trainer simulates it to judge it: its :func:`network_of` as an ONNX
    Runtime session on one thread (float32, the deployed controller), or ``policy`` unchanged
    where a :class:`Network` cannot express it: a user's subclass that overrides how the
    action is computed (then it is falsified, validated and certified through its own
    ``predict``, as it was trained), or no SB3 policy at all (the expert).

    The same function as ``predict`` in float32 rounding (rho within 2e-4 of float64's),
    without SB3's per-call overhead. ONNX Runtime rather than NumPy: a state's action is the
    same bits in a batch of any size and on any number of threads, so a counter-example's rho
    is the one the falsifier saw, whatever batch validation or a replay puts it in (OpenBLAS
    rounds with both); and it is the faster path measured (docs/design.md, "Simulating and
    deploying the network").
    """
    if not isinstance(policy, BasePolicy):
        return policy
    try:
        network = network_of(policy)
    except ValueError:
        return policy
    source = f"the ONNX form of a {type(policy).__name__}"
    return ExportedPolicy.from_onnx(network.to_onnx(), source)


@dataclass(frozen=True, eq=False)
class FitReport:
    """Outcome of :func:`fit_policy`.

    :param train_rmse: RMSE of the returned policy's deployed action on the training split.
    :param val_rmse: the same on the validation split (the early-stopping criterion).
    :param epochs_run: epochs trained before stopping.
    :param best_epoch: epoch (0-based) whose weights were restored; -1 if no epoch improved on
        the initial weights, which are then returned.
    :param train_history: per epoch, the RMSE over that epoch's minibatches (raw action,
        weights changing during the epoch).
    :param val_history: per epoch, the validation RMSE after the epoch.
    :param lr_history: per epoch, the learning rate after its last step.
    :param train_index: indices of the training samples in the fitted data.
    :param val_index: indices of the validation samples.
    """

    train_rmse: float
    val_rmse: float
    epochs_run: int
    best_epoch: int
    train_history: np.ndarray
    val_history: np.ndarray
    lr_history: np.ndarray
    train_index: np.ndarray
    val_index: np.ndarray


def rmse(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The paper's loss ``sqrt(mean over samples of ||u - u_hat||^2)``, norm over components."""
    return torch.sqrt(torch.mean(torch.sum((prediction - target) ** 2, dim=-1)))


VAL_FRACTION = 0.1
"""Share of the samples that :func:`fit_policy` holds out for early stopping by default."""


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A seeded random split of ``range(n)`` into sorted (train, validation) indices, each index
    held out with probability ``val_fraction``, and on the same side for every ``n``.

    The trainer's dataset only grows at its end, so a sample keeps its side from one iteration
    to the next: a network that goes on training is validated on samples that no earlier fit
    trained on. A fresh permutation of ``range(n)`` each iteration (the split before) held out
    samples the previous network had fitted, so a warm fit started from a flattered validation
    RMSE and often stopped with no epoch better than it.
    """
    if not 0.0 < val_fraction < 1.0:
        raise ConfigurationError(f"val_fraction must be in (0, 1), got {val_fraction}")
    # One double per index, drawn in order: the first m of n draws are the m draws of range(m).
    held_out = np.random.default_rng(seed).random(n) < val_fraction
    if held_out.all() or not held_out.any():
        raise ValueError(f"{n} samples cannot be split with val_fraction={val_fraction}")
    return np.flatnonzero(~held_out), np.flatnonzero(held_out)


def fit_policy(
    policy: BasePolicy,
    data: Dataset | tuple[np.ndarray, np.ndarray],
    *,
    epochs: int = 200,
    batch_size: int = 1024,
    lr: float = 1e-3,
    val_fraction: float = VAL_FRACTION,
    patience: int = 20,
    seed: int = 0,
    progress: bool = False,
    logger: Logger | None = None,
    num_threads: int | None = None,
    prepare: bool = True,
    schedule: Schedule = "constant",
) -> FitReport:
    """``Train``: fit ``policy`` to the expert's actions by minimising the RMSE with Adam.

    The split and the batch order are drawn from ``seed``; weight initialisation is the
    caller's (seed torch before building the policy). Training stops after ``patience`` epochs
    without a better validation RMSE, and the best weights are restored.

    :param policy: the policy to train in place (any class :func:`adapter_for` can handle).
    :param data: a :class:`Dataset`, or ``(obs (N, obs_dim), actions (N, act_dim))``.
    :param epochs: maximum number of passes over the training split.
    :param batch_size: minibatch size; large batches keep CPU training fast.
    :param lr: Adam's learning rate.
    :param val_fraction: share of the samples held out for validation.
    :param patience: epochs without improvement of the validation RMSE before stopping.
    :param seed: seed of the split and of the shuffling.
    :param progress: show a tqdm bar over epochs.
    :param logger: if given, records ``train/rmse``, ``train/val_rmse`` and ``train/epoch``
        and dumps them once per epoch, with the epoch as step.
    :param num_threads: torch's intra-op threads during the fit, restored afterwards; None keeps
        the current setting. Use 1 when other processes load the CPU (e.g. expert workers):
        OpenMP threads that outnumber the free cores slow an epoch many times over.
    :param prepare: run the adapter's ``before_fit`` (the imitation network refits its input
        scaling); False when continuing to train a fitted policy, whose scaling its weights
        were trained for.
    :param schedule: the learning rate over the steps: ``"constant"``, or ``"cosine"`` from
        ``lr`` down to 0 at the last step of ``epochs`` (a half cosine, per minibatch).
    :return: the RMSEs of the returned policy and the learning curves.
    """
    if schedule not in SCHEDULES:
        raise ConfigurationError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    obs, actions = (data.obs, data.actions) if isinstance(data, Dataset) else data
    obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=policy.device)
    act_t = torch.as_tensor(np.asarray(actions), dtype=torch.float32, device=policy.device)
    if obs_t.ndim != 2 or act_t.shape != (len(obs_t), *policy.action_space.shape):
        raise ValueError(
            f"need obs (N, d) and actions (N, {policy.action_space.shape}), "
            f"got {tuple(obs_t.shape)} and {tuple(act_t.shape)}"
        )
    train_index, val_index = split_indices(len(obs_t), val_fraction, seed)
    train_obs, train_act = obs_t[train_index], act_t[train_index]
    val_obs, val_act = obs_t[val_index], act_t[val_index]

    with _torch_threads(num_threads):
        adapter = adapter_for(policy)
        if prepare and adapter.before_fit is not None:
            adapter.before_fit(policy, train_obs)
        # One fused kernel per tensor instead of a dozen element-wise ops: a faster step, with
        # the unfused step's weights to float32 rounding (docs/design.md, "Why the defaults
        # are what they are").
        optimizer = torch.optim.Adam(
            [p for p in policy.parameters() if p.requires_grad], lr=lr, fused=True
        )
        steps = epochs * -(-len(train_obs) // batch_size)
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer,
            (lambda step: 0.5 * (1 + math.cos(math.pi * step / steps)))
            if schedule == "cosine"
            else (lambda step: 1.0),
        )
        generator = torch.Generator().manual_seed(seed)
        best_val = _evaluate(policy, val_obs, val_act)
        best_epoch, best_state = -1, _snapshot(policy)
        train_history: list[float] = []
        val_history: list[float] = []
        lr_history: list[float] = []
        bar = tqdm(range(epochs), desc="fit", disable=not progress)
        for epoch in bar:
            policy.set_training_mode(True)
            squared_error = 0.0
            for batch in torch.randperm(len(train_obs), generator=generator).split(batch_size):
                loss = rmse(box_action(policy, train_obs[batch]), train_act[batch])
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                scheduler.step()
                squared_error += loss.item() ** 2 * len(batch)
            train_history.append(float(np.sqrt(squared_error / len(train_obs))))
            lr_history.append(scheduler.get_last_lr()[0])
            val_history.append(_evaluate(policy, val_obs, val_act))
            if logger is not None:
                logger.record("train/rmse", train_history[-1])
                logger.record("train/val_rmse", val_history[-1])
                logger.record("train/epoch", epoch)
                logger.dump(step=epoch)
            bar.set_postfix(rmse=train_history[-1], val_rmse=val_history[-1])
            if val_history[-1] < best_val:
                best_val, best_epoch, best_state = val_history[-1], epoch, _snapshot(policy)
            elif epoch - best_epoch >= patience:
                break
        bar.close()

        policy.load_state_dict(best_state)
        if adapter.after_fit is not None:
            adapter.after_fit(policy)
        return FitReport(
            train_rmse=_evaluate(policy, train_obs, train_act),
            val_rmse=_evaluate(policy, val_obs, val_act),
            epochs_run=len(val_history),
            best_epoch=best_epoch,
            train_history=np.array(train_history),
            val_history=np.array(val_history),
            lr_history=np.array(lr_history),
            train_index=train_index,
            val_index=val_index,
        )


def make_policy(
    name_or_path: str,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    **kwargs: Any,
) -> BasePolicy:
    """Build a fresh policy by short name (see :data:`POLICY_ALIASES`) or import path.

    :param name_or_path: ``"imitation"``, ``"ppo"``, ``"td3"`` or ``"package.module:ClassName"``
        of a ``BasePolicy`` subclass.
    :param kwargs: passed to the class, e.g. ``net_arch``; a required ``lr_schedule`` defaults to
        a constant one.
    :raises ConfigurationError: an unknown name or a path that does not import
        (:class:`~cegil_gym.errors.PolicyTypeError`: one that is no BasePolicy).
    """
    policy_class = _resolve_class(POLICY_ALIASES.get(name_or_path, name_or_path))
    if "lr_schedule" in inspect.signature(policy_class).parameters:
        kwargs.setdefault("lr_schedule", ConstantSchedule(_DEFAULT_SCHEDULE_LR))
    return policy_class(observation_space, action_space, **kwargs)


def class_path(policy_class: type) -> str:
    """The ``"package.module:ClassName"`` import path of a class."""
    return f"{policy_class.__module__}:{policy_class.__qualname__}"


def save_policy(policy: BasePolicy, path: str | os.PathLike[str]) -> None:
    """Save like ``BasePolicy.save``, atomically, plus the class path for :func:`load_policy`.

    The file holds SB3's ``{"state_dict", "data"}`` and ``"policy_class"``, so ``Class.load``
    reads it too.
    """
    payload = {
        "state_dict": policy.state_dict(),
        "data": policy._get_constructor_parameters(),
        "policy_class": class_path(type(policy)),
    }
    with atomic_write(path) as fh:
        torch.save(payload, fh)


def load_policy(path: str | os.PathLike[str], device: torch.device | str = "auto") -> BasePolicy:
    """Load a policy written by :func:`save_policy`, as an instance of its saved class.

    :raises CheckpointError: the file does not record its class (saved by SB3's own save).
    """
    # weights_only=False as in SB3's load: the constructor data holds gymnasium spaces.
    saved = torch.load(path, map_location="cpu", weights_only=False)
    if "policy_class" not in saved:
        raise CheckpointError(
            f"{os.fspath(path)!r} does not record its policy class (saved by SB3's save?); "
            "load it with PolicyClass.load(path) or save it with trainers.policies.save_policy"
        )
    return _resolve_class(saved["policy_class"]).load(os.fspath(path), device=device)


def _resolve_class(import_path: str) -> type[BasePolicy]:
    """Import ``"package.module:ClassName"`` and check that it names a BasePolicy subclass."""
    module_name, sep, qualname = import_path.partition(":")
    if not sep or not module_name or not qualname:
        raise ConfigurationError(
            f"unknown policy {import_path!r}: expected one of {sorted(POLICY_ALIASES)} "
            "or an import path 'package.module:ClassName'"
        )
    choices = f"choose one of {sorted(POLICY_ALIASES)} or 'package.module:ClassName'"
    try:
        obj: Any = importlib.import_module(module_name)
        for part in qualname.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as e:
        raise ConfigurationError(f"policy {import_path!r} cannot be loaded ({e}); {choices}") from e
    if not (isinstance(obj, type) and issubclass(obj, BasePolicy)):
        raise PolicyTypeError(f"{import_path!r} is not a stable_baselines3 BasePolicy subclass")
    return obj


def _action_bounds(policy: BasePolicy) -> tuple[torch.Tensor, torch.Tensor]:
    """The action box's bounds as tensors on the policy's device."""
    low, high = policy.action_space.low, policy.action_space.high
    return (
        torch.as_tensor(low, dtype=torch.float32, device=policy.device),
        torch.as_tensor(high, dtype=torch.float32, device=policy.device),
    )


def _evaluate(policy: BasePolicy, obs: torch.Tensor, actions: torch.Tensor) -> float:
    """RMSE of the deployed action, in evaluation mode and without gradients."""
    policy.set_training_mode(False)
    with torch.no_grad():
        return rmse(deployed_action(policy, obs), actions).item()


@contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    """Set torch's intra-op thread count inside the block only (None: leave it)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(previous if n is None else n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _snapshot(policy: BasePolicy) -> dict[str, torch.Tensor]:
    """A detached copy of the policy's weights and buffers."""
    return copy.deepcopy(policy.state_dict())
