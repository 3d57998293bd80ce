"""The published controller of QuadRotor-v0: ARCH-COMP AINNCS QUAD's network, as a policy.

``data/controller_3_64_sigmoid.polar`` is the network as JuliaReach/ClosedLoopReachability.jl
distributes it (``models/Quadrotor/Quadrotor_controller.polar``, MIT licence,
``data/LICENSE-ClosedLoopReachability.jl``); the same network is verivital's
``quad_controller_3_64_torch.onnx``. It reads the 12 states in order and gives (u1, u2, u3)
in physical units (N, N m, N m) through 3 hidden layers of 64 sigmoid units and a linear
output; the benchmark does not clip its output. :class:`QuadRotorPeer` runs it on the env.

>>> net = published_network()
>>> net.weights[0].shape, net.activations
((64, 12), ('sigmoid', 'sigmoid', 'sigmoid', 'Affine'))
>>> quadrotor_peer().predict(np.zeros(15))[0].shape
(3,)
"""

from __future__ import annotations

from importlib import resources
from typing import Any

import numpy as np

from cegil_gym.deploy import Network
from cegil_gym.peers import PolarNetwork
from cegil_gym.quadrotor.dynamics import STATE_DIM
from cegil_gym.quadrotor.env import PLANT

PUBLISHED_NETWORK = "controller_3_64_sigmoid.polar"
"""The packaged network's file name under ``data/``."""


def published_network() -> PolarNetwork:
    """The benchmark's 3 x 64 sigmoid network: states (..., 12) -> physical inputs (..., 3)."""
    with resources.as_file(resources.files(__package__) / "data" / PUBLISHED_NETWORK) as path:
        return PolarNetwork.read(path)


class QuadRotorPeer:
    """A QUAD network as a stable-baselines3-style policy on QuadRotor-v0.

    The network reads the 12 states (not the previous action) and gives (u1, u2, u3) in N,
    N m, N m; :meth:`predict` returns the env's normalised action of it, clipped to [-1, 1].
    The benchmark does not clip, and from X0 the published network's loops never need to:
    they use at most 0.76 of the env's range (:mod:`cegil_gym.quadrotor.env`).

    :param network: the network.
    """

    def __init__(self, network: PolarNetwork):
        self.network = network

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | bool | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Normalised actions (3,) or (B, 3), float32, for observations (15,) or (B, 15)."""
        obs = np.asarray(observation, dtype=float)
        if obs.ndim not in (1, 2) or obs.shape[-1] != STATE_DIM + PLANT.action_dim:
            raise ValueError(f"observation must have shape (15,) or (B, 15), got {obs.shape}")
        action = PLANT.action(self.network(obs[..., :STATE_DIM]))
        return np.clip(action, -1.0, 1.0).astype(np.float32), state

    def network_form(self) -> Network:
        """The same policy as a :class:`~cegil_gym.deploy.Network` on the observation (15,)
        (:meth:`~cegil_gym.peers.PolarNetwork.network_form`: zero weights for the previous
        action, the output's map onto the action folded into the last layer), for
        ``trainers.verify`` and ``trainers.evaluate`` as a ``.npz`` file.

        :raises ValueError: a network whose layers a Network cannot run.
        """
        states = np.eye(STATE_DIM, STATE_DIM + PLANT.action_dim)
        return self.network.network_form(
            states, np.zeros(STATE_DIM), PLANT.control_low, PLANT.control_high
        )


def quadrotor_peer() -> QuadRotorPeer:
    """The packaged network (:data:`PUBLISHED_NETWORK`) as a policy on QuadRotor-v0."""
    return QuadRotorPeer(published_network())
