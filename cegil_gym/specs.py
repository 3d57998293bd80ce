"""The PSTL requirements of the plants.

FlyingRobot-v0, the paper's (Section II, eq. (3); docs/design.md):
Phi(p) = G (y <= s_ov) and G((y >= s_st) -> F[0, tau_tr] G (y < s_st)), y = ||x||, with
tau_st = +inf. The training requirement is Phi(p_bar), p_bar = (15, 14, 2).

AdaptiveCruise-v0, ARCH-COMP AINNCS ACC's safety property with its two constants as
parameters: Phi_ACC(d_default, t_gap) = G[0, 5] (x_lead - x_ego - t_gap v_ego >= d_default),
p_bar = (10, 1.4).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from cegil_gym.stl import parse
from cegil_gym.stl.pstl import PSTLParameter, PSTLSpec

__all__ = [
    "PSTLParameter",
    "PSTLSpec",
    "acc_signals",
    "adaptive_cruise_requirement",
    "flying_robot_requirement",
    "state_norm_signals",
]


def _is_jax(states: object) -> bool:
    """A JAX array or tracer (which the signals keep as one, for ``trainers.verify``)."""
    return type(states).__module__.split(".")[0] in ("jax", "jaxlib")


def state_norm_signals(states: ArrayLike) -> dict[str, np.ndarray]:
    """y = Euclidean norm of all six state components.

    :param states: array (..., T, 6).
    :return: ``{"y": array (..., T)}``.
    """
    if _is_jax(states):  # trainers.verify bounds the signal over a set
        import jax.numpy as jnp

        return {"y": jnp.sqrt(jnp.sum(states * states, axis=-1))}
    states = np.asarray(states, dtype=float)
    if states.shape[-1] != 6:
        raise ValueError(f"states must have 6 components on the last axis, got {states.shape}")
    return {"y": np.linalg.norm(states, axis=-1)}


FLYING_ROBOT_FORMULA = (
    "always(y <= s_ov) and always((y >= s_st) -> eventually[0, tau_tr] always(y < s_st))"
)


def flying_robot_requirement() -> PSTLSpec:
    """The paper's Phi(s_ov, tau_tr, s_st) with p_bar = (15, 14, 2); all three: larger is easier.

    Boxes: s_ov in [0, 20] (X0 starts at ||x|| between 5.4 and 6.4, so s_ov < 5.4 is never met
    and 20 leaves room above p_bar's 15); tau_tr in [0, 15.2] (the episode lasts 15.2 s, past
    which the window is clipped anyway); s_st in [0, 5] (a stabilisation radius below the
    initial norm, so that the stabilisation clause is not vacuous).
    """
    return PSTLSpec(
        formula=parse(FLYING_ROBOT_FORMULA),
        parameters=(
            PSTLParameter("s_ov", default=15.0, low=0.0, high=20.0, direction=1),
            PSTLParameter("tau_tr", default=14.0, low=0.0, high=15.2, direction=1),
            PSTLParameter("s_st", default=2.0, low=0.0, high=5.0, direction=1),
        ),
        signals=state_norm_signals,
    )


def acc_signals(states: ArrayLike) -> dict[str, np.ndarray]:
    """d_rel = x_lead - x_ego and v_ego of AdaptiveCruise-v0's states.

    :param states: array (..., T, 6) of (x_lead, v_lead, g_lead, x_ego, v_ego, g_ego); a
        JAX array stays one, so that ``trainers.verify`` can bound the signals over a set.
    :return: ``{"d_rel": array (..., T), "v_ego": array (..., T)}``.
    """
    if not _is_jax(states):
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
