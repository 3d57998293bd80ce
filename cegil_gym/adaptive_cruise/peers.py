"""Published controllers of AdaptiveCruise-v0 to compare against: the ARCH-COMP AINNCS ACC
networks.

``data/`` holds the two networks of the ACC benchmark as JuliaReach/ClosedLoopReachability.jl
distributes them (``models/ACC/``, MIT licence, ``data/LICENSE-ClosedLoopReachability.jl``):
``controller_5_20_relu.polar`` (5 hidden layers of 20 ReLU, the network ARCH-COMP evaluates)
and ``controller_tanh.polar`` (3 hidden layers of 20 tanh, Verisig's).

>>> peer = acc_peer("relu")
>>> peer.predict(np.array([100.0, 32.0, 0.0, 10.0, 30.0, 0.0, 0.0]))[0].shape
(1,)
"""

from __future__ import annotations

from importlib import resources
from typing import Any, Literal

import numpy as np

from cegil_gym.adaptive_cruise.dynamics import T_GAP, V_SET
from cegil_gym.adaptive_cruise.env import PLANT
from cegil_gym.deploy import Network
from cegil_gym.errors import ConfigurationError
from cegil_gym.peers import PolarNetwork

ACC_PEERS = {"relu": "controller_5_20_relu.polar", "tanh": "controller_tanh.polar"}
"""The packaged ACC networks by short name."""


class AdaptiveCruisePeer:
    """An ACC benchmark network as a stable-baselines3-style policy on AdaptiveCruise-v0.

    The network reads (v_set, T_gap, v_ego, D_rel = x_lead - x_ego, v_rel = v_lead - v_ego)
    and gives a_ego in m/s^2; :meth:`predict` builds those inputs from the observation and
    returns the normalised action, clipped to [-1, 1] (the env's a_ego in [-3, 2]; the
    benchmark itself does not clip).

    :param network: the network.
    :param v_set: the set speed input in m/s.
    :param t_gap: the time gap input in s.
    """

    def __init__(self, network: PolarNetwork, v_set: float = V_SET, t_gap: float = T_GAP):
        self.network = network
        self.v_set = v_set
        self.t_gap = t_gap

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | bool | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Normalised actions (1,) or (B, 1), float32, for observations (7,) or (B, 7)."""
        obs = np.asarray(observation, dtype=float)
        if obs.ndim not in (1, 2) or obs.shape[-1] != len(PLANT.state_names) + 1:
            raise ValueError(f"observation must have shape (7,) or (B, 7), got {obs.shape}")
        x_lead, v_lead, _, x_ego, v_ego, _ = np.moveaxis(obs[..., :6], -1, 0)
        inputs = np.stack(
            np.broadcast_arrays(self.v_set, self.t_gap, v_ego, x_lead - x_ego, v_lead - v_ego),
            axis=-1,
        )
        action = PLANT.action(self.network(inputs))
        return np.clip(action, -1.0, 1.0).astype(np.float32), state

    def network_form(self) -> Network:
        """The same policy as a :class:`~cegil_gym.deploy.Network` on the observation (7,)
        (:meth:`~cegil_gym.peers.PolarNetwork.network_form`: the inputs' affine map folds
        into the first layer, the output's map onto the action into the last), for
        ``trainers.verify`` and ``trainers.evaluate`` as a ``.npz`` file.

        :raises ValueError: a network whose layers a Network cannot run.
        """
        # inputs = M obs + k: (v_set, T_gap, v_ego, x_lead - x_ego, v_lead - v_ego).
        m = np.zeros((5, 7))
        m[2, 4] = 1.0
        m[3, 0], m[3, 3] = 1.0, -1.0
        m[4, 1], m[4, 4] = 1.0, -1.0
        k = np.array([self.v_set, self.t_gap, 0.0, 0.0, 0.0])
        return self.network.network_form(m, k, PLANT.control_low, PLANT.control_high)


def acc_peer(name: Literal["relu", "tanh"] = "relu") -> AdaptiveCruisePeer:
    """A packaged ACC network (:data:`ACC_PEERS`) as a policy on AdaptiveCruise-v0."""
    if name not in ACC_PEERS:
        raise ConfigurationError(f"unknown ACC peer {name!r}; expected one of {sorted(ACC_PEERS)}")
    with resources.as_file(resources.files(__package__) / "data" / ACC_PEERS[name]) as path:
        return AdaptiveCruisePeer(PolarNetwork.read(path))
