"""Published controllers to compare against, read from POLAR's text format.

:class:`PolarNetwork` reads and evaluates a network as POLAR, JuliaReach and
ClosedLoopReachability.jl distribute the ARCH-COMP AINNCS controllers; each problem wraps its
own published networks as policies on its env (the ACC's:
:mod:`cegil_gym.adaptive_cruise.peers`; the quadrotor's network is
:func:`cegil_gym.quadrotor.peers.published_network`).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ACTIVATIONS = {
    "ReLU": lambda z: np.maximum(z, 0.0),
    "tanh": np.tanh,
    # 1 / (1 + exp(-z)) written through tanh: no overflow warning for large |z|.
    "sigmoid": lambda z: 0.5 * (1.0 + np.tanh(0.5 * z)),
    "Affine": lambda z: z,
}
"""POLAR's activation names and what they compute."""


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
