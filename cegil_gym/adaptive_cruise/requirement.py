"""AdaptiveCruise-v0's requirement: ARCH-COMP AINNCS ACC's safety property with its two
constants as parameters, Phi_ACC(d_default, t_gap) = G[0, 5] (x_lead - x_ego - t_gap v_ego >=
d_default), p_bar = (10, 1.4).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from cegil_gym.specs import PSTLParameter, PSTLSpec, is_jax
from cegil_gym.stl import parse


def acc_signals(states: ArrayLike) -> dict[str, np.ndarray]:
    """d_rel = x_lead - x_ego and v_ego of AdaptiveCruise-v0's states.

    :param states: array (..., T, 6) of (x_lead, v_lead, g_lead, x_ego, v_ego, g_ego); a
        JAX array stays one, so that ``trainers.verify`` can bound the signals over a set.
    :return: ``{"d_rel": array (..., T), "v_ego": array (..., T)}``.
    """
    if not is_jax(states):
        states = np.asarray(states, dtype=float)
    if states.shape[-1] != 6:
        raise ValueError(f"states must have 6 components on the last axis, got {states.shape}")
    return {"d_rel": states[..., 0] - states[..., 3], "v_ego": states[..., 4]}


ACC_FORMULA = "always[0, 5](d_rel - t_gap * v_ego >= d_default)"


def adaptive_cruise_requirement() -> PSTLSpec:
    """ACC's Phi(d_default, t_gap) with p_bar = (10, 1.4); both: larger is harder.

    Larger is harder for t_gap because v_ego >= 0 in the env's state box. Boxes: d_default in
    [0, 40] (the training X0 starts 79 to 100 m apart, of which t_gap = 1.4 claims 30.8 to
    44.8 m, so no start has more than 69 m to spare and the worst corner 34.2 m); t_gap in
    [0, 3] (3 s at 32 m/s needs 96 m, more than the closest starts have).
    """
    return PSTLSpec(
        formula=parse(ACC_FORMULA),
        parameters=(
            PSTLParameter("d_default", default=10.0, low=0.0, high=40.0, direction=-1),
            PSTLParameter("t_gap", default=1.4, low=0.0, high=3.0, direction=-1),
        ),
        signals=acc_signals,
    )
