"""Register your own plant as a problem and train it with the same CEGIL trainer.

A double integrator (a unit mass pushed by a bounded force, state (p, v)) with its own
Gymnasium env, a PSTL requirement, an LQR expert and a ``make_problem()`` factory: everything
:class:`cegil_gym.problems.Problem` asks for. The env reuses the shared plant machinery
(:class:`cegil_gym.envs.plant.Plant`), so one ``Plant`` gives both the single env (the
expert's episodes) and a vectorised twin (the network's batched rollouts in the falsifier,
the validation and the certificate). Nothing in ``trainers/`` is changed.

The requirement, "stay within p_max, and within t_st seconds settle into |p| <= p_st":

    Phi(p_max, t_st, p_st) = always(abs(p) <= p_max) and eventually[0, t_st] always(abs(p) <= p_st)

with p_bar = (2, 5, 0.07); the report draws the Pareto fronts over (t_st, p_st). The default
run takes three iterations: the first network's counter-examples settle too slowly, the
expert's fixes of them give the second network, which nothing falsifies.

Run from the repository root (extra flags go to the trainer and override the defaults here)::

    python examples/custom_problem.py                  # 25-35 s on 2 busy cores
    python examples/custom_problem.py --k-max 2 --output-dir /tmp/runs

or without this script, through the trainer's CLI and the factory's import path (the grid
settings are in this plant's units, so pass them too; see ``TRAINER_FLAGS``)::

    python -m trainers.cegil_dagger --problem examples.custom_problem:make_problem \\
        --eps 0.25 --state-eps 0.05 --fine-eps 0.05 --n-jobs 1

A run of this script records the problem as ``DoubleIntegrator-v0``, an id registered only in
the process that imported this module; ``python -m trainers.evaluate RUN`` or ``--resume RUN``
in a new process finds the problem of a run made with the import path above.
"""

from __future__ import annotations

import functools
import sys

import gymnasium as gym
import numpy as np
import scipy.linalg
from gymnasium.vector import AutoresetMode

from cegil_gym.envs.plant import Plant, PlantEnv
from cegil_gym.envs.plant_vector import PlantVectorEnv
from cegil_gym.envs.rk4 import SinglePeriod, casadi_period, simulate_period
from cegil_gym.problems import Box, Problem, check_problem, list_problems, register_problem
from cegil_gym.specs import PSTLParameter, PSTLSpec
from cegil_gym.stl import parse
from trainers import cegil_dagger

ID = "DoubleIntegrator-v0"
TS, SUBSTEPS, STEPS = 0.2, 4, 50  # control period (s), RK4 substeps per period, 10 s episodes
F_MAX = 1.0  # the force (N) of action +1 on the unit mass
TRAINER_FLAGS = ["--eps", "0.25", "--state-eps", "0.05", "--fine-eps", "0.05", "--n-jobs", "1",
                 "--validation", "10000", "--final-search", "2000",
                 "--certificate", "10000"]  # fmt: skip
"""Grid half sides in this plant's units (16 expert starts, 0.1 x 0.1 state cells), one process
(an LQR action costs microseconds: worker processes would only add start-up time), and fewer
validation and certificate starts than the trainer's 100,000 to keep the run near a minute."""


def _rhs(x, u):  # over components, for NumPy arrays and CasADi symbols alike (cegil_gym.envs.rk4)
    return (x[1], u[0])


PLANT = Plant(
    state_names=("p", "v"), action_names=("a_prev",), state_low=[-3.0, -3.0],
    state_high=[3.0, 3.0], x0_low=[-1.0, -1.0], x0_high=[1.0, 1.0], control_low=[-F_MAX],
    control_high=[F_MAX], control_name="force", ts=TS,
    reward=lambda x: -np.abs(x[..., 0]) * TS,
)  # fmt: skip


class DoubleIntegratorEnv(PlantEnv):
    """p' = v, v' = force in [-1, 1] N (action 1:1); observation (p, v, a_prev); the episode
    ends after 10 s or when |p| or |v| exceeds 3; ``info["substates"]`` every 0.05 s."""

    metadata = {"render_modes": [], "render_fps": 1 / TS}

    def __init__(self, render_mode: str | None = None):
        period = SinglePeriod(casadi_period("double_integrator", _rhs, 2, 1, TS, SUBSTEPS))
        super().__init__(PLANT, period, render_mode)


class DoubleIntegratorVectorEnv(PlantVectorEnv):
    """N double integrators stepped at once by one NumPy RK4 (the same dynamics)."""

    metadata = {"render_modes": [], "render_fps": 1 / TS, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, max_episode_steps: int = STEPS, **kwargs):
        simulate = functools.partial(simulate_period, _rhs, period=TS, n_substeps=SUBSTEPS)
        super().__init__(PLANT, simulate, num_envs, max_episode_steps, **kwargs)


class LQRExpert:
    """The infinite-horizon discrete LQR of the exact discretisation, saturated to [-1, 1];
    SB3's ``predict`` for one observation (3,) or a batch (B, 3)."""

    def __init__(self, q: tuple[float, float] = (1.0, 1.0), r: float = 1.0):
        a = np.array([[1.0, TS], [0.0, 1.0]])
        b = F_MAX * np.array([[TS**2 / 2], [TS]])
        p = scipy.linalg.solve_discrete_are(a, b, np.diag(q), np.array([[r]]))
        self.gain = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)  # u = -K x, K of shape (1, 2)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        x = np.asarray(observation, dtype=np.float64)[..., :2]  # the expert ignores a_prev
        return np.clip(-x @ self.gain.T, -1.0, 1.0).astype(np.float32), state


def position_signal(states: np.ndarray) -> dict[str, np.ndarray]:
    """The spec's signal p from states (..., T, 2)."""
    return {"p": np.asarray(states)[..., 0]}


def make_problem() -> Problem:
    """The double integrator problem; X0 = [-1, 1]^2 and the env's state box for the grids."""
    spec = PSTLSpec(
        parse("always(abs(p) <= p_max) and eventually[0, t_st] always(abs(p) <= p_st)"),
        parameters=(  # every parameter: larger is easier (direction +1)
            PSTLParameter("p_max", default=2.0, low=0.0, high=3.0, direction=1),
            PSTLParameter("t_st", default=5.0, low=0.0, high=10.0, direction=1),
            PSTLParameter("p_st", default=0.07, low=0.0, high=1.0, direction=1),
        ),
        signals=position_signal,
    )
    return Problem(
        id=ID, env_id=ID, x0=Box(PLANT.x0_low, PLANT.x0_high),
        state_box=Box(PLANT.state_low, PLANT.state_high), spec=spec, expert=LQRExpert,
        dt=TS / SUBSTEPS, control_period=TS, state_names=PLANT.state_names,
        phase_plane=("p", "v"),
    )  # fmt: skip


# Registered on import, so that the import path above works in a fresh trainer process too.
if ID not in gym.registry:
    gym.register(ID, entry_point=DoubleIntegratorEnv, max_episode_steps=STEPS,
                 vector_entry_point=DoubleIntegratorVectorEnv)  # fmt: skip
if ID not in list_problems():
    register_problem(ID, make_problem)


def main(argv: list[str] | None = None) -> int:
    """Check the problem, then train it; ``argv`` goes to the trainer after ``TRAINER_FLAGS``.

    :return: the trainer's exit code (0 "No counter-example found.", 3, 4; see its docstring).
    """
    check_problem(make_problem())  # the env contract, before any expert time is spent
    print(f"{ID}: the env contract holds; training with the CEGIL trainer")
    argv = sys.argv[1:] if argv is None else argv
    return cegil_dagger.main(["--problem", ID, *TRAINER_FLAGS, *argv])


if __name__ == "__main__":
    sys.exit(main())
