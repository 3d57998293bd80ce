"""Published controllers to compare against, read from POLAR's text format.

:class:`PolarNetwork` reads and evaluates a network as POLAR, JuliaReach and
ClosedLoopReachability.jl distribute the ARCH-COMP AINNCS controllers; each problem wraps its
own published networks as policies on its env (the ACC's:
:mod:`cegil_gym.adaptive_cruise.peers`; the quadrotor's: :mod:`cegil_gym.quadrotor.peers`),
and :meth:`PolarNetwork.network_form` turns one into the deployed
:class:`~cegil_gym.deploy.Network` that ``trainers.verify`` and ``trainers.evaluate`` take.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cegil_gym.deploy import Network

ACTIVATIONS = {
    "ReLU": lambda z: np.maximum(z, 0.0),
    "tanh": np.tanh,
    # 1 / (1 + exp(-z)) written through tanh: no overflow warning for large |z|.
    "sigmoid": lambda z: 0.5 * (1.0 + np.tanh(0.5 * z)),
    "Affine": lambda z: z,
}
"""POLAR's activation names and what they compute."""
NETWORK_ACTIVATIONS = {"ReLU": "relu", "tanh": "tanh", "sigmoid": "sigmoid"}
"""POLAR's hidden activations that a :class:`~cegil_gym.deploy.Network` runs, by its names."""


@dataclass(frozen=True, eq=False)
class PolarNetwork:
    """A feed-forward network read from POLAR's text format, evaluated with NumPy.

    :param weights: per layer, the (outputs, inputs) weight matrix.
    :param biases: per layer, the (outputs,) biases.
    :param activations: per layer, a key of :data:`ACTIVATIONS`.
    :param offset: subtracted from the last layer's output.
    :param scale: multiplies the output after the offset.
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activations: tuple[str, ...]
    offset: float
    scale: float

    @classmethod
    def read(cls, path: str | Path) -> PolarNetwork:
        """Parse a POLAR file: input count, output count, hidden layer count, the hidden
        sizes, one activation per layer (output layer included), then per layer and neuron
        its input weights and its bias, and last the output offset and scale."""
        tokens = Path(path).read_text().split()
        n_in, n_out, n_hidden = (int(t) for t in tokens[:3])
        sizes = [n_in, *(int(t) for t in tokens[3 : 3 + n_hidden]), n_out]
        activations = tuple(tokens[3 + n_hidden : 4 + 2 * n_hidden])
        unknown = set(activations) - set(ACTIVATIONS)
        if unknown:
            raise ValueError(f"{path}: unknown activations {sorted(unknown)}")
        numbers = np.array(tokens[4 + 2 * n_hidden :], dtype=float)
        expected = sum((a + 1) * b for a, b in itertools.pairwise(sizes)) + 2
        if numbers.size != expected:
            raise ValueError(f"{path}: {numbers.size} numbers, the layer sizes need {expected}")
        weights, biases, start = [], [], 0
        for fan_in, fan_out in itertools.pairwise(sizes):
            layer = numbers[start : start + (fan_in + 1) * fan_out].reshape(fan_out, fan_in + 1)
            weights.append(layer[:, :-1])
            biases.append(layer[:, -1])
            start += layer.size
        return cls(tuple(weights), tuple(biases), activations, numbers[-2], numbers[-1])

    def __call__(self, inputs: np.ndarray) -> np.ndarray:
        """Outputs (..., n_out) of inputs (..., n_in)."""
        z = np.asarray(inputs, dtype=float)
        for w, b, name in zip(self.weights, self.biases, self.activations, strict=True):
            z = ACTIVATIONS[name](z @ w.T + b)
        return (z - self.offset) * self.scale

    def network_form(
        self,
        inputs: np.ndarray,
        shift: np.ndarray,
        control_low: np.ndarray,
        control_high: np.ndarray,
    ) -> Network:
        """This network as a policy's :class:`~cegil_gym.deploy.Network` on an env's
        observation (float32, as the learner is deployed): its inputs ``inputs @ obs +
        shift`` fold into the first layer; its output's offset and scale and the map of the
        plant's input box onto the normalised [-1, 1] into the last; and the clip to [-1, 1]
        is the Network's. So ``trainers.verify`` and ``trainers.evaluate`` take a peer as a
        ``.npz`` file, like the learner's export.

        :param inputs: (n_in, obs_dim): the network's inputs as a linear map of the observation.
        :param shift: (n_in,): their constant part.
        :param control_low: the plant's input box, (n_out,), in the network's output units.
        :param control_high: its upper corner.
        :raises ValueError: hidden layers a Network cannot run (:data:`NETWORK_ACTIVATIONS`),
            an output layer that is not affine, or inputs of the wrong shape.
        """
        hidden = self.activations[:-1]
        if self.activations[-1] != "Affine" or not set(hidden) <= set(NETWORK_ACTIVATIONS):
            raise ValueError(f"cannot express activations {self.activations} as a Network")
        inputs, shift = np.asarray(inputs, dtype=float), np.asarray(shift, dtype=float)
        n_in = self.weights[0].shape[1]
        if inputs.ndim != 2 or inputs.shape[0] != n_in or shift.shape != (n_in,):
            raise ValueError(
                f"the network reads {n_in} inputs; got a map {inputs.shape} and shift {shift.shape}"
            )
        weights = [(self.weights[0] @ inputs).T, *(w.T for w in self.weights[1:])]
        biases = [self.biases[0] + self.weights[0] @ shift, *self.biases[1:]]
        # action = (scale (z - offset) - mid) / half, z the last layer's output.
        mid = (np.asarray(control_low) + control_high) / 2
        half = (np.asarray(control_high) - control_low) / 2
        weights[-1] = weights[-1] * (self.scale / half)
        biases[-1] = (self.scale * (biases[-1] - self.offset) - mid) / half
        ones = np.ones(len(biases[-1]))
        obs_dim = inputs.shape[1]
        return Network(
            mean=np.zeros(obs_dim), std=np.ones(obs_dim), weights=tuple(weights),
            biases=tuple(biases), activations=tuple(NETWORK_ACTIVATIONS[a] for a in hidden),
            squash=False, low=-ones, high=ones,
        )  # fmt: skip
