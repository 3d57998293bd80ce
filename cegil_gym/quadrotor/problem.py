"""QuadRotor-v0 as a :class:`cegil_gym.problems.Problem`: the trainer's settings for the
quadrotor, the substep and published initial set that ``trainers.verify`` takes, and the
factory that ``cegil_gym`` registers (``make_problem("QuadRotor-v0")``)."""

from __future__ import annotations

from typing import Any

from cegil_gym.errors import ExpertFailure
from cegil_gym.problems import Box, Problem, Reachability
from cegil_gym.quadrotor import dynamics as quad_dynamics
from cegil_gym.quadrotor.env import PLANT, X0_HIGH, X0_LOW
from cegil_gym.quadrotor.expert import QuadRotorMPC
from cegil_gym.quadrotor.requirement import quadrotor_requirement

SETTINGS = {
    "eps": [0.2] * 12,
    "state_eps": [20.0, 20.0, 0.1, 0.2, 0.2, 0.1, 0.05, 0.05, 3.2, 0.1, 0.1, 2.0],
    "fine_eps": [0.1] * 12,
    "hidden": [32, 32],
    "ignore_states": "x1,x2,x9",
}
"""The quadrotor's grids in its own units (m, m/s, rad, rad/s; states in the env's order).
The epsilon-net has 2 starts per free side
of X0 (x1..x6, sides 0.8 m and 0.8 m/s), 2^6 = 64 in all (any eps in [0.2, 0.4) gives that
net; 0.14, 3 a side, 729); the fixed attitude and rates get one cell whatever their eps. The
coverage grid halves that, 4^6 = 4,096 cells over X0.

The state grid's cells are 0.2 m of altitude and of its body velocity x6, 0.4 m/s of the
horizontal velocities, 0.1 rad of roll and pitch and 0.2 rad/s of their rates. The north and
east positions, yaw and the yaw rate get one cell each (eps at least half the state box's
side): the altitude's dynamics do not depend on x1, x2 or x9 (they only enter x1' and x2'),
and no input turns x12 (Jx = Jy), so states that differ there alone show the expert nothing
new; and selectNeigh looks at 3^d - 1 neighbours of a cell, d the axes of more than one
cell, 3^8 here instead of 3^12 = 531,441. Cells of 0.1 m of altitude and x6 were tried on
seeds 0-4 (BENCHMARKS "Reliability across seeds (QuadRotor-v0)"): each grid left one seed
unconverged (0.2: seed 3, "Counter-examples do not add new data.", 101 of 100,000 fresh starts
violating; 0.1: seed 4, k_max, 386), and the finer one cost 1.28x, so the coarser stays.

The learner does not read x1, x2 and yaw (``ignore_states``): they enter no equation but x1'
and x2', and the expert's cost does not weigh them, so its action does not depend on them;
but the horizontal drift carries them past the data (x1 up to ~3 m in 5 s), and a learner
that read them answered there with full thrust (a first run: hovering at 1.1 m until x1 passed
1.2 m at 2.8 s, then climbing to 17 m).

The learner is 2 x 32 ReLU, the ACC's size, a guess: the expert's action from X0 is a
function of the altitude, x6 and the previous thrust alone (the torques stay near 0)."""


def _substep(state: Any, action: Any) -> Any:
    """One RK4 substep of QuadRotor-v0 as its env applies a held action in [-1, 1]:
    u = (20, 0.02, 0.02) action, then the simulator's arithmetic (JAX-traceable)."""
    return _RK4(state, PLANT.control(action))


_RK4 = quad_dynamics.jax_substep()

REACHABILITY = Reachability(
    substep=_substep,
    x0_sets={"published": Box(X0_LOW, X0_HIGH)},
)
"""The quadrotor's substep and ARCH-COMP's initial set for ``trainers.verify`` (the training X0
is the published one); the spec's own signals
(:func:`cegil_gym.quadrotor.requirement.quadrotor_signals`) take JAX arrays."""


def quadrotor() -> Problem:
    """QuadRotor-v0: ARCH-COMP's quadrotor with Phi_QUAD(tau, s), p_bar = (5, 0.06), its X0,
    and the NMPC expert that climbs to 1 m and hovers."""
    return Problem(
        id="QuadRotor-v0",
        env_id="QuadRotor-v0",
        x0=Box(PLANT.x0_low, PLANT.x0_high),
        state_box=Box(PLANT.state_low, PLANT.state_high),
        spec=quadrotor_requirement(),
        expert=QuadRotorMPC,
        dt=quad_dynamics.TS / quad_dynamics.N_SUBSTEPS,
        control_period=quad_dynamics.TS,
        state_names=PLANT.state_names,
        expert_failures=(ExpertFailure,),
        phase_plane=("x3", "x6"),
        settings=SETTINGS,
        reachability=REACHABILITY,
    )
