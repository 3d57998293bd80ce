"""The registered problems: the paper's flying robot (and further case studies).

Each factory returns a :class:`cegil_gym.problems.Problem`; ``cegil_gym`` registers them on
import, so ``make_problem("FlyingRobot-v0")`` works after ``import cegil_gym``.
"""

from __future__ import annotations

import numpy as np

from cegil_gym.envs.dynamics import N_SUBSTEPS, TS, Dynamics, check_dynamics
from cegil_gym.envs.flying_robot import STATE_BOUND, STATE_NAMES, X0_HIGH, X0_LOW
from cegil_gym.experts.mpc import ExpertFailure, FlyingRobotMPC
from cegil_gym.problems import Box, Problem
from cegil_gym.specs import flying_robot_requirement


def flying_robot(dynamics: Dynamics = "differential") -> Problem:
    """FlyingRobot-v0 with the paper's Phi(s_ov, tau_tr, s_st), X0 and the NMPC expert.

    :param dynamics: the plant model variant, of the env and of the expert alike.
    """
    check_dynamics(dynamics)
    n = len(STATE_NAMES)
    return Problem(
        id="FlyingRobot-v0",
        env_id="FlyingRobot-v0",
        x0=Box(X0_LOW, X0_HIGH),
        state_box=Box(np.full(n, -STATE_BOUND), np.full(n, STATE_BOUND)),
        spec=flying_robot_requirement(),
        expert=FlyingRobotMPC,
        dt=TS / N_SUBSTEPS,
        control_period=TS,
        state_names=STATE_NAMES,
        env_kwargs={"dynamics": dynamics},
        expert_failures=(ExpertFailure,),
        phase_plane=("x1", "x2"),
    )
