"""The published controller of QuadRotor-v0: ARCH-COMP AINNCS QUAD's network.

``data/controller_3_64_sigmoid.polar`` is the network as JuliaReach/ClosedLoopReachability.jl
distributes it (``models/Quadrotor/Quadrotor_controller.polar``, MIT licence,
``data/LICENSE-ClosedLoopReachability.jl``); the same network is verivital's
``quad_controller_3_64_torch.onnx``. It reads the 12 states in order and gives (u1, u2, u3)
in physical units (N, N m, N m) through 3 hidden layers of 64 sigmoid units and a linear
output; the benchmark does not clip its output.

>>> net = published_network()
>>> net.weights[0].shape, net.activations
((64, 12), ('sigmoid', 'sigmoid', 'sigmoid', 'Affine'))
"""

from __future__ import annotations

from importlib import resources

from cegil_gym.peers import PolarNetwork

PUBLISHED_NETWORK = "controller_3_64_sigmoid.polar"
"""The packaged network's file name under ``data/``."""


def published_network() -> PolarNetwork:
    """The benchmark's 3 x 64 sigmoid network: states (..., 12) -> physical inputs (..., 3)."""
    with resources.as_file(resources.files(__package__) / "data" / PUBLISHED_NETWORK) as path:
        return PolarNetwork.read(path)
