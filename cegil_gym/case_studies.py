"""The registered problems: the paper's flying robot and the ARCH-COMP adaptive cruise control.

Each factory returns a :class:`cegil_gym.problems.Problem`; ``cegil_gym`` registers them on
import, so ``make_problem("FlyingRobot-v0")`` works after ``import cegil_gym``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from cegil_gym.envs import adaptive_cruise_dynamics as acc_dynamics
from cegil_gym.envs import dynamics as robot_dynamics
from cegil_gym.envs.adaptive_cruise import PLANT as ACC_PLANT
from cegil_gym.envs.adaptive_cruise import PUBLISHED_X0_HIGH, PUBLISHED_X0_LOW
from cegil_gym.envs.flying_robot import PLANT as ROBOT_PLANT
from cegil_gym.envs.plant import Plant
from cegil_gym.experts import AdaptiveCruiseMPC, ExpertFailure, FlyingRobotMPC
from cegil_gym.problems import Box, Problem, Reachability
from cegil_gym.specs import adaptive_cruise_requirement, flying_robot_requirement

ACC_SETTINGS = {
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

ROBOT_SETTINGS = {"settle": 2, "neigh_budget": 256, "margin": 0.05}
"""The flying robot's expert traces end once the robot holds still (0.8 s within one 0.2 cell,
:class:`cegil_gym.rollout.Settle`): the NMPC stabilises it near the origin, where every later
state falls in cells already visited. The ACC gets whole episodes: its cars drive on, so a
slow stretch is no equilibrium.

The loop samples X0 inflated by 5% of each free side (``--margin``): the last violations of
the robot's networks trained on X0 alone were the edges of violating regions just outside X0,
where no phase of the loop trained or looked (docs/design.md, "The training margin").

selectNeigh replays up to 256 counter-example states an iteration, not 128: the falsifier's
first iterations find hundreds of violating traces, and at 128 the run crept through a tail of
iterations that each fixed a little. The measurements behind both: docs/design.md, "The CEGIL
loop"."""


def _boxes(plant: Plant) -> dict[str, Box]:
    return {
        "x0": Box(plant.x0_low, plant.x0_high),
        "state_box": Box(plant.state_low, plant.state_high),
    }


@dataclass(frozen=True)
class _RobotSubstep:
    """The flying robot's substep for ``trainers.verify``: thrusts u = 3 action, held. A
    class, not a closure, so that the problem still pickles (worker processes get it)."""

    dynamics: str

    def __call__(self, state: Any, action: Any) -> Any:
        return robot_dynamics.jax_substep(self.dynamics)(state, ROBOT_PLANT.control(action))


def flying_robot(dynamics: str = "differential") -> Problem:
    """FlyingRobot-v0 with the paper's Phi(s_ov, tau_tr, s_st), X0 and the NMPC expert.

    :param dynamics: the plant model variant, of the env and of the expert alike.
    """
    robot_dynamics.check_dynamics(dynamics)
    plant = ROBOT_PLANT
    return Problem(
        id="FlyingRobot-v0",
        env_id="FlyingRobot-v0",
        **_boxes(plant),
        spec=flying_robot_requirement(),
        expert=FlyingRobotMPC,
        dt=robot_dynamics.TS / robot_dynamics.N_SUBSTEPS,
        control_period=robot_dynamics.TS,
        state_names=plant.state_names,
        env_kwargs={"dynamics": dynamics},
        expert_failures=(ExpertFailure,),
        phase_plane=("x1", "x2"),
        settings=ROBOT_SETTINGS,
        reachability=Reachability(substep=_RobotSubstep(dynamics)),
    )


def _acc_substep(state: Any, action: Any) -> Any:
    """One RK4 substep of AdaptiveCruise-v0 as its env applies a held action in [-1, 1]:
    a_ego = -0.5 + 2.5 action, then the simulator's arithmetic (JAX-traceable)."""
    return _ACC_RK4(state, ACC_PLANT.control(action))


_ACC_RK4 = acc_dynamics.jax_substep()

ACC_REACHABILITY = Reachability(
    substep=_acc_substep,
    x0_sets={"published": Box(PUBLISHED_X0_LOW, PUBLISHED_X0_HIGH)},
)
"""The ACC's substep and ARCH-COMP's initial set for ``trainers.verify``; the spec's own
signals (:func:`cegil_gym.specs.acc_signals`) take JAX arrays."""


def adaptive_cruise() -> Problem:
    """AdaptiveCruise-v0: ARCH-COMP's ACC with Phi_ACC(d_default, t_gap), p_bar = (10, 1.4),
    trained on a wider X0 than the published one, and the soft safe-distance NMPC expert."""
    plant = ACC_PLANT
    return Problem(
        id="AdaptiveCruise-v0",
        env_id="AdaptiveCruise-v0",
        **_boxes(plant),
        spec=adaptive_cruise_requirement(),
        expert=AdaptiveCruiseMPC,
        dt=acc_dynamics.TS / acc_dynamics.N_SUBSTEPS,
        control_period=acc_dynamics.TS,
        state_names=plant.state_names,
        expert_failures=(ExpertFailure,),
        phase_plane=("x_ego", "v_ego"),
        settings=ACC_SETTINGS,
        reachability=ACC_REACHABILITY,
    )
