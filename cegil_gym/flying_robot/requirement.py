"""FlyingRobot-v0's requirement, the paper's (Section II, eq. (3); docs/design.md):
Phi(p) = G (y <= s_ov) and G((y >= s_st) -> F[0, tau_tr] G (y < s_st)), y = ||x||, with
tau_st = +inf. The training requirement is Phi(p_bar), p_bar = (15, 14, 2).
"""

from __future__ import annotations

from cegil_gym.specs import PSTLParameter, PSTLSpec, state_norm_signals
from cegil_gym.stl import parse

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
