"""FlyingRobot-v0 as a :class:`cegil_gym.problems.Problem`: the trainer's settings for the
robot, the substep that ``trainers.verify`` integrates, and the factory that ``cegil_gym``
registers (``make_problem("FlyingRobot-v0")``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from cegil_gym.errors import ExpertFailure
from cegil_gym.flying_robot import dynamics as robot_dynamics
from cegil_gym.flying_robot.env import PLANT
from cegil_gym.flying_robot.expert import FlyingRobotMPC
from cegil_gym.flying_robot.requirement import flying_robot_requirement
from cegil_gym.problems import Box, Problem, Reachability

SETTINGS = {"settle": 2, "neigh_budget": 256}
"""The flying robot's expert traces end once the robot holds still (0.8 s within one 0.2 cell,
:class:`cegil_gym.rollout.Settle`): the NMPC stabilises it near the origin, where every later
state falls in cells already visited. The ACC gets whole episodes: its cars drive on, so a
slow stretch is no equilibrium.

No training margin by default (``--margin 0``): at 5% of each free side, three of four seeds
violated less often, but one did not converge within k_max (docs/design.md, "The training
margin", BENCHMARKS "Reliability across seeds").

selectNeigh replays up to 256 counter-example states an iteration, not 128: the falsifier's
first iterations find hundreds of violating traces, and at 128 the run crept through a tail of
iterations that each fixed a little. The measurements behind both: docs/design.md, "The CEGIL
loop"."""


@dataclass(frozen=True)
class _Substep:
    """The flying robot's substep for ``trainers.verify``: thrusts u = 3 action, held. A
    class, not a closure, so that the problem still pickles (worker processes get it)."""

    dynamics: str

    def __call__(self, state: Any, action: Any) -> Any:
        return robot_dynamics.jax_substep(self.dynamics)(state, PLANT.control(action))


def flying_robot(dynamics: str = "differential") -> Problem:
    """FlyingRobot-v0 with the paper's Phi(s_ov, tau_tr, s_st), X0 and the NMPC expert.

    :param dynamics: the plant model variant, of the env and of the expert alike.
    """
    robot_dynamics.check_dynamics(dynamics)
    return Problem(
        id="FlyingRobot-v0",
        env_id="FlyingRobot-v0",
        x0=Box(PLANT.x0_low, PLANT.x0_high),
        state_box=Box(PLANT.state_low, PLANT.state_high),
        spec=flying_robot_requirement(),
        expert=FlyingRobotMPC,
        dt=robot_dynamics.TS / robot_dynamics.N_SUBSTEPS,
        control_period=robot_dynamics.TS,
        state_names=PLANT.state_names,
        env_kwargs={"dynamics": dynamics},
        expert_failures=(ExpertFailure,),
        phase_plane=("x1", "x2"),
        settings=SETTINGS,
        reachability=Reachability(substep=_Substep(dynamics)),
    )
