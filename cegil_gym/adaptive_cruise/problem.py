"""AdaptiveCruise-v0 as a :class:`cegil_gym.problems.Problem`: the trainer's settings for the
ACC, the substep and published initial set that ``trainers.verify`` takes, and the factory
that ``cegil_gym`` registers (``make_problem("AdaptiveCruise-v0")``)."""

from __future__ import annotations

from typing import Any

from cegil_gym.adaptive_cruise import dynamics as acc_dynamics
from cegil_gym.adaptive_cruise.env import PLANT, PUBLISHED_X0_HIGH, PUBLISHED_X0_LOW
from cegil_gym.adaptive_cruise.expert import AdaptiveCruiseMPC
from cegil_gym.adaptive_cruise.requirement import adaptive_cruise_requirement
from cegil_gym.errors import ExpertFailure
from cegil_gym.problems import Box, Problem, Reachability

SETTINGS = {
    "eps": [2.5, 1.275, 1.0, 0.5, 1.25, 1.0],
    "state_eps": [2.5, 0.5, 0.25, 2.5, 0.5, 0.25],
    "fine_eps": [1.0, 0.5, 1.0, 0.25, 0.5, 1.0],
    "hidden": [32, 32],
}
"""The ACC's grids in its own units (m, m/s, m/s^2; states in the env's order). The
epsilon-net has 4 x 4 x 1 x 4 = 64 starts over X0's free sides (20 m, 10.2 m/s, 1 m,
10 m/s); the state grid's cells are 5 m by 1 m/s by 0.5 m/s^2, a car's scale rather than the
flying robot's 0.2 (docs/design.md, "The adaptive cruise control").

The learner is 2 x 32 ReLU, not the paper's 6 x 256 (``--hidden paper``): the smallest size
that ended "No counter-example found." with a clean certificate on seeds 0-4, 4x cheaper at
batch 1 and provable by ``python -m trainers.verify`` (docs/design.md, "The learner's size")."""


def _substep(state: Any, action: Any) -> Any:
    """One RK4 substep of AdaptiveCruise-v0 as its env applies a held action in [-1, 1]:
    a_ego = -0.5 + 2.5 action, then the simulator's arithmetic (JAX-traceable)."""
    return _RK4(state, PLANT.control(action))


_RK4 = acc_dynamics.jax_substep()

REACHABILITY = Reachability(
    substep=_substep,
    x0_sets={"published": Box(PUBLISHED_X0_LOW, PUBLISHED_X0_HIGH)},
)
"""The ACC's substep and ARCH-COMP's initial set for ``trainers.verify``; the spec's own
signals (:func:`cegil_gym.adaptive_cruise.requirement.acc_signals`) take JAX arrays."""


def adaptive_cruise() -> Problem:
    """AdaptiveCruise-v0: ARCH-COMP's ACC with Phi_ACC(d_default, t_gap), p_bar = (10, 1.4),
    trained on a wider X0 than the published one, and the soft safe-distance NMPC expert."""
    return Problem(
        id="AdaptiveCruise-v0",
        env_id="AdaptiveCruise-v0",
        x0=Box(PLANT.x0_low, PLANT.x0_high),
        state_box=Box(PLANT.state_low, PLANT.state_high),
        spec=adaptive_cruise_requirement(),
        expert=AdaptiveCruiseMPC,
        dt=acc_dynamics.TS / acc_dynamics.N_SUBSTEPS,
        control_period=acc_dynamics.TS,
        state_names=PLANT.state_names,
        expert_failures=(ExpertFailure,),
        phase_plane=("x_ego", "v_ego"),
        settings=SETTINGS,
        reachability=REACHABILITY,
    )
