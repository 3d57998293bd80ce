"""What the problems' PSTL requirements share: the spec types and the signal helpers.

Each problem's own requirement lives in its package (``cegil_gym.flying_robot.requirement``,
``cegil_gym.adaptive_cruise.requirement``); :func:`state_norm_signals` is the norm signal
that the flying robot's requirement and hand-written specs on 6-state plants use.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from cegil_gym.stl.pstl import PSTLParameter, PSTLSpec

__all__ = ["PSTLParameter", "PSTLSpec", "is_jax", "state_norm_signals"]


def is_jax(states: object) -> bool:
    """A JAX array or tracer (which the signals keep as one, for ``trainers.verify``)."""
    return type(states).__module__.split(".")[0] in ("jax", "jaxlib")


def state_norm_signals(states: ArrayLike) -> dict[str, np.ndarray]:
    """y = Euclidean norm of all six state components.

    :param states: array (..., T, 6).
    :return: ``{"y": array (..., T)}``.
    """
    if is_jax(states):  # trainers.verify bounds the signal over a set
        import jax.numpy as jnp

        return {"y": jnp.sqrt(jnp.sum(states * states, axis=-1))}
    states = np.asarray(states, dtype=float)
    if states.shape[-1] != 6:
        raise ValueError(f"states must have 6 components on the last axis, got {states.shape}")
    return {"y": np.linalg.norm(states, axis=-1)}
