"""The deployed controller: a learned network as plain arrays, run by ONNX Runtime or NumPy.

Inference needs no torch: :class:`Network` holds the weights of an MLP policy (the paper's
network: a scaling layer, ReLU layers, tanh onto the action box) as float32 arrays, with
an ONNX graph of standard operators (:meth:`Network.to_onnx`), a pure-NumPy
:meth:`Network.forward` and ``.npz`` storage. :class:`ExportedPolicy` puts either behind
stable-baselines3's ``predict``, so that :func:`cegil_gym.rollout.rollout`, the certificate and
``python -m trainers.evaluate RUN --policy FILE`` judge the deployed artefact itself::

    from cegil_gym.deploy import ExportedPolicy

    policy = ExportedPolicy.load("policy.onnx")  # or "policy.npz"
    action, _ = policy.predict(obs)  # (obs_dim,) -> (act_dim,), (B, obs_dim) -> (B, act_dim)

``python -m trainers.export RUN_DIR`` writes both files from a run's ``policy.pt`` and checks
them against it. The trainer judges a network as an ONNX Runtime session on its graph
(``trainers.policies.judging_form``): there a state's action does not depend on the batch it is
in or on the threads, where NumPy's OpenBLAS products round with both.
"""

from __future__ import annotations

import functools
import io
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cegil_gym.errors import CheckpointError

OPSET = 17
"""ONNX opset of the exported graph: every operator it uses is in opset 17, which ONNX Runtime
supports since 1.11 (2022)."""
ONNX_IR_VERSION = 8
"""The IR version that goes with opset 17 (onnx's own default would be newer, and runtimes
older than the onnx package refuse a model with a newer IR)."""


def _sigmoid(h: np.ndarray) -> np.ndarray:
    """1 / (1 + exp(-h)) as (1 + tanh(h / 2)) / 2: no overflow for large |h|, and in float32
    the halvings are exact, so it errs by tanh's rounding and one addition's
    (:func:`cegil_gym.reach.network_bounds` bounds both)."""
    return 0.5 * (1.0 + np.tanh(0.5 * h))


ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "relu": lambda h: np.maximum(h, 0.0),
    "tanh": np.tanh,
    "sigmoid": _sigmoid,
}
"""Hidden activations a :class:`Network` may use, by name (sigmoid for published networks
such as ARCH-COMP's quadrotor controller; the learner's are ReLU)."""
BLOCK_ROWS = 512
"""Rows of a batch that :meth:`Network.forward` multiplies at a time. A block's 256-wide
activations (512 KB of float32) stay in a core's 1 MB L2 cache, where a whole 4,096-row batch
does not (docs/design.md, "Why the defaults are what they are"). OpenBLAS rounds a product's
rows differently with its row count, so this fixes a batch's float32 actions as much as the
batch did (within 1e-6 of one row at a time)."""
_ONNX_OPS = {"relu": "Relu", "tanh": "Tanh", "sigmoid": "Sigmoid"}


@dataclass(frozen=True, eq=False)
class Network:
    """A deterministic MLP policy as float32 arrays: its action in the env's action units.

    ``h = (obs - mean) / std``, then ``h = activation_i(h @ weights[i] + biases[i])`` for the
    hidden layers, then the output layer ``z``: with ``squash``, ``center + half * tanh(z)``
    (SB3's squashed action mapped onto the box, which tanh keeps it in), else ``z`` clipped
    to [low, high] (as SB3's ``predict`` clips an unsquashed action).

    :param mean: the scaling layer's mean, (obs_dim,); zeros for a network without one.
    :param std: its standard deviation, (obs_dim,), positive.
    :param weights: per layer, (in, out), the first in = obs_dim, the last out = act_dim.
    :param biases: per layer, (out,).
    :param activations: per hidden layer (all but the last), a name of :data:`ACTIVATIONS`.
    :param squash: tanh on the output, mapped affinely onto the box.
    :param low: the action box's lower bounds, (act_dim,).
    :param high: its upper bounds, (act_dim,).
    """

    mean: np.ndarray
    std: np.ndarray
    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activations: tuple[str, ...]
    squash: bool
    low: np.ndarray
    high: np.ndarray
    _center: np.ndarray = field(init=False, repr=False)
    _half: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = functools.partial(object.__setattr__, self)
        for name in ("mean", "std", "low", "high"):
            set_(name, _float32(getattr(self, name)))
        set_("weights", tuple(map(_float32, self.weights)))
        set_("biases", tuple(map(_float32, self.biases)))
        set_("activations", tuple(map(str, self.activations)))
        set_("squash", bool(self.squash))
        arrays = {"mean": self.mean, "std": self.std}
        arrays.update({f"weight_{i}": w for i, w in enumerate(self.weights)})
        arrays.update({f"bias_{i}": b for i, b in enumerate(self.biases)})
        for name, array in arrays.items():
            bad = int((~np.isfinite(array)).sum())
            if bad:
                raise ValueError(
                    f"Network's {name} holds {bad:,} NaN or infinite entries of {array.size:,}: "
                    "a fit that diverged, or a damaged file"
                )
        if not self.weights or len(self.biases) != len(self.weights):
            raise ValueError(
                f"Network needs one bias per weight matrix, at least one layer; got "
                f"{len(self.weights)} weights and {len(self.biases)} biases"
            )
        width = self.mean.shape
        if self.std.shape != width or len(width) != 1 or not (self.std > 0).all():
            raise ValueError(
                f"Network needs mean and std of shape (obs_dim,), std > 0; got "
                f"{self.mean.shape}, {self.std.shape}, min std {self.std.min()}"
            )
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if w.ndim != 2 or w.shape[0] != width[0] or b.shape != w.shape[1:]:
                raise ValueError(
                    f"Network layer {i}: weights {w.shape} and bias {b.shape} do not take an "
                    f"input of width {width[0]} to (out,)"
                )
            width = b.shape
        if self.low.shape != width or self.high.shape != width or (self.low > self.high).any():
            raise ValueError(
                f"Network's action box {self.low}..{self.high} does not fit its "
                f"output width {width[0]}"
            )
        unknown = set(self.activations) - set(ACTIVATIONS)
        if len(self.activations) != len(self.weights) - 1 or unknown:
            raise ValueError(
                f"Network needs one activation of {sorted(ACTIVATIONS)} per hidden layer "
                f"({len(self.weights) - 1}), got {self.activations}"
            )
        set_("_center", 0.5 * (self.low + self.high))
        set_("_half", 0.5 * (self.high - self.low))

    @property
    def obs_dim(self) -> int:
        return self.mean.shape[0]

    @property
    def act_dim(self) -> int:
        return self.low.shape[0]

    def forward(self, obs: np.ndarray) -> np.ndarray:
        """Actions of observations (..., obs_dim) as float32 (..., act_dim), NumPy only.

        Give a single observation as (obs_dim,): a vector-matrix product is faster than a
        (1, obs_dim) matrix product.
        A batch goes through in blocks of :data:`BLOCK_ROWS` rows.
        """
        h = (np.asarray(obs, dtype=np.float32) - self.mean) / self.std
        if h.ndim == 1:
            return self._layers(h)
        rows = h.reshape(-1, self.obs_dim)
        blocks = [self._layers(rows[i : i + BLOCK_ROWS]) for i in range(0, len(rows), BLOCK_ROWS)]
        actions = np.concatenate(blocks) if blocks else self._layers(rows)
        return actions.reshape(*h.shape[:-1], self.act_dim)

    def _layers(self, h: np.ndarray) -> np.ndarray:
        """The layers on standardised observations (obs_dim,) or (B, obs_dim)."""
        for weight, bias, name in zip(self.weights, self.biases, self.activations, strict=False):
            h = ACTIVATIONS[name](h @ weight + bias)
        z = h @ self.weights[-1] + self.biases[-1]
        if self.squash:
            return self._center + self._half * np.tanh(z)
        return np.clip(z, self.low, self.high)

    def to_npz(self) -> bytes:
        """The arrays as the bytes of an ``.npz`` file (:meth:`load` reads it back)."""
        layers = {f"weight_{i}": w for i, w in enumerate(self.weights)}
        layers.update({f"bias_{i}": b for i, b in enumerate(self.biases)})
        buffer = io.BytesIO()
        np.savez(
            buffer,
            mean=self.mean,
            std=self.std,
            low=self.low,
            high=self.high,
            activations=np.array(self.activations, dtype=str),
            squash=np.array(self.squash),
            **layers,
        )
        return buffer.getvalue()

    @classmethod
    def load(cls, file: str | os.PathLike[str] | io.BytesIO) -> Network:
        """Read a network written by :meth:`save` (a path, or a file object)."""
        with np.load(file, allow_pickle=False) as data:
            missing = {"mean", "std", "low", "high", "activations", "squash", "weight_0"}
            missing -= set(data.files)
            if missing:
                raise CheckpointError(f"{file!r} is not a cegil-gym network: no {sorted(missing)}")
            n = sum(name.startswith("weight_") for name in data.files)
            try:
                return cls(
                    mean=data["mean"],
                    std=data["std"],
                    weights=tuple(data[f"weight_{i}"] for i in range(n)),
                    biases=tuple(data[f"bias_{i}"] for i in range(n)),
                    activations=tuple(data["activations"].tolist()),
                    squash=bool(data["squash"]),
                    low=data["low"],
                    high=data["high"],
                )
            except ValueError as e:
                raise CheckpointError(f"{file!r} is not a usable network: {e}") from e

    def to_onnx(self) -> bytes:
        """The network as a serialised ONNX model of standard operators, opset :data:`OPSET`.

        Input ``obs`` float32 (batch, obs_dim), output ``action`` float32 (batch, act_dim)
        in the env's action units, the batch dimension dynamic. Operators: Sub and Div (the
        scaling layer), Gemm, Relu, Tanh or Sigmoid, then Tanh, Mul and Add (the squash onto
        the box) or Max and Min (the clip of an unsquashed output).
        """
        import onnx

        helper, numpy_helper = onnx.helper, onnx.numpy_helper
        constants = {"mean": self.mean, "std": self.std}
        nodes = [
            helper.make_node("Sub", ["obs", "mean"], ["centred"]),
            helper.make_node("Div", ["centred", "std"], ["h0"]),
        ]
        h = "h0"
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            constants.update({f"weight_{i}": weight, f"bias_{i}": bias})
            nodes.append(helper.make_node("Gemm", [h, f"weight_{i}", f"bias_{i}"], [f"z{i}"]))
            h = f"z{i}"
            if i < len(self.activations):
                nodes.append(helper.make_node(_ONNX_OPS[self.activations[i]], [h], [f"h{i + 1}"]))
                h = f"h{i + 1}"
        if self.squash:
            constants.update(center=self._center, half=self._half)
            nodes += [
                helper.make_node("Tanh", [h], ["squashed"]),
                helper.make_node("Mul", ["squashed", "half"], ["scaled"]),
                helper.make_node("Add", ["scaled", "center"], ["action"]),
            ]
        else:
            constants.update(low=self.low, high=self.high)
            nodes += [
                helper.make_node("Max", [h, "low"], ["above_low"]),
                helper.make_node("Min", ["above_low", "high"], ["action"]),
            ]
        graph = helper.make_graph(
            nodes,
            "cegil_gym_policy",
            [helper.make_tensor_value_info("obs", onnx.TensorProto.FLOAT, ["batch", self.obs_dim])],
            [
                helper.make_tensor_value_info(
                    "action", onnx.TensorProto.FLOAT, ["batch", self.act_dim]
                )
            ],
            initializer=[numpy_helper.from_array(a, name) for name, a in constants.items()],
        )
        model = helper.make_model(
            graph,
            opset_imports=[helper.make_opsetid("", OPSET)],
            ir_version=ONNX_IR_VERSION,
            producer_name="cegil-gym",
        )
        onnx.checker.check_model(model, full_check=True)
        return model.SerializeToString()


def _float32(array: Any) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.float32)


class ExportedPolicy:
    """A deployed controller behind stable-baselines3's ``predict`` (deterministic, stateless).

    :param forward: float32 observations (obs_dim,) or (B, obs_dim) -> actions (act_dim,) or
        (B, act_dim).
    :param obs_dim: the observation width it takes.
    :param source: what it runs, for messages (e.g. the file).
    """

    def __init__(
        self,
        forward: Callable[[np.ndarray], np.ndarray],
        obs_dim: int,
        source: str,
        rebuild: tuple[Callable[..., ExportedPolicy], tuple[Any, ...]] | None = None,
    ) -> None:
        self.forward = forward
        self.obs_dim = obs_dim
        self.source = source
        self._rebuild = rebuild

    def __reduce_ex__(self, protocol: Any) -> Any:
        """Pickled, e.g. to a worker process, as the call that ``rebuild`` names where the
        forward cannot travel itself (an ONNX Runtime session: rebuilt from the model's
        bytes), else as it is."""
        return self._rebuild if self._rebuild is not None else super().__reduce_ex__(protocol)

    @classmethod
    def from_network(cls, network: Network, source: str = "NumPy network") -> ExportedPolicy:
        return cls(network.forward, network.obs_dim, source)

    @classmethod
    def from_onnx(
        cls, model: bytes | str | os.PathLike[str], source: str = "", threads: int = 1
    ) -> ExportedPolicy:
        """An ONNX Runtime session on a model file or its bytes, on ``threads`` CPU threads.

        One intra-op thread by default: a batch-1 step of the 6 x 256 network is too small to
        share (docs/design.md, "Why the defaults are what they are"). Not thread-safe: the
        single-observation path reuses its buffers, so give each thread its own policy.
        """
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        data = model if isinstance(model, bytes) else Path(model).read_bytes()
        session = ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])
        (obs_input,), outputs = session.get_inputs(), session.get_outputs()
        if obs_input.name != "obs" or [o.name for o in outputs] != ["action"]:
            raise CheckpointError(
                f"{source or 'the ONNX model'} is not an exported policy: it needs "
                "one input 'obs' and one output 'action'"
            )
        # A single observation runs on buffers bound once, faster than session.run, which
        # converts its input and allocates its output every call.
        obs_buffer = np.zeros((1, obs_input.shape[1]), dtype=np.float32)
        action_buffer = np.zeros((1, outputs[0].shape[1]), dtype=np.float32)
        binding = session.io_binding()
        binding.bind_cpu_input("obs", obs_buffer)
        binding.bind_output(
            "action", "cpu", 0, np.float32, action_buffer.shape, action_buffer.ctypes.data
        )

        def forward(obs: np.ndarray) -> np.ndarray:
            if obs.ndim == 2:
                return session.run(["action"], {"obs": obs})[0]
            obs_buffer[0] = obs
            session.run_with_iobinding(binding)
            return action_buffer[0].copy()

        source = source or "ONNX model"
        return cls(forward, obs_buffer.shape[1], source, (cls.from_onnx, (data, source, threads)))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ExportedPolicy:
        """An exported ``.onnx`` or ``.npz`` file, by its suffix."""
        path = Path(path)
        if path.suffix == ".onnx":
            return cls.from_onnx(path, source=str(path))
        if path.suffix == ".npz":
            return cls.from_network(Network.load(path), source=str(path))
        raise CheckpointError(f"{path}: an exported policy is a .onnx or .npz file")

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3's ``predict``: actions of one observation (obs_dim,) or a batch (B, obs_dim).

        :return: float32 actions (act_dim,) or (B, act_dim) in the action box, and ``state``
            unchanged (the controller has none).
        """
        obs = np.asarray(observation, dtype=np.float32)
        if obs.ndim not in (1, 2) or obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"{self.source} takes observations of shape ({self.obs_dim},) or "
                f"(batch, {self.obs_dim}), got {obs.shape}"
            )
        return self.forward(obs), state
