"""QuadRotor-v0's requirement: ARCH-COMP AINNCS QUAD's reach property with its settling time
and band as parameters, Phi_QUAD(tau, s) = G[tau, 5] (|x3 - 1| <= s), p_bar = (5, 0.06): at
p_bar, 0.94 <= x3(5) <= 1.06, the benchmark's specification. Mining its Pareto front gives
the earliest time from which each controller holds each band until 5 s.

The formula is judged from t = 0 on a trace that should reach 5 s. A trace cut short by
termination (the state left the env's box before 5 s) has no sample in [tau, 5] and satisfies
it vacuously (+inf, :mod:`cegil_gym.stl.semantics`): whoever judges terminated episodes with
it must count them as violations (an open point of the problem factory, issue 46).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from cegil_gym.specs import PSTLParameter, PSTLSpec, is_jax
from cegil_gym.stl import parse


def quadrotor_signals(states: ArrayLike) -> dict[str, np.ndarray]:
    """The altitude x3 of QuadRotor-v0's states.

    :param states: array (..., T, 12); a JAX array stays one, so that ``trainers.verify`` can
        bound the signal over a set.
    :return: ``{"x3": array (..., T)}``.
    """
    if not is_jax(states):
        states = np.asarray(states, dtype=float)
    if states.shape[-1] != 12:
        raise ValueError(f"states must have 12 components on the last axis, got {states.shape}")
    return {"x3": states[..., 2]}


QUADROTOR_FORMULA = "always[tau, 5](abs(x3 - 1) <= s)"


def quadrotor_requirement() -> PSTLSpec:
    """QUAD's Phi(tau, s) with p_bar = (5, 0.06); both: larger is easier.

    A later tau checks fewer samples and a wider band s admits more altitudes. Boxes: tau in
    [0, 5] (the horizon); s in [0, 2] (X0 starts 0.6 to 1.4 m below the band's centre, so at
    tau = 0 a band must be wider than 1.4 m; the published network overshoots to 1.43 m).
    """
    return PSTLSpec(
        formula=parse(QUADROTOR_FORMULA),
        parameters=(
            PSTLParameter("tau", default=5.0, low=0.0, high=5.0, direction=1),
            PSTLParameter("s", default=0.06, low=0.0, high=2.0, direction=1),
        ),
        signals=quadrotor_signals,
    )
