"""The vectorised twin of QuadRotor-v0: N quadrotors stepped at once with NumPy."""

from __future__ import annotations

from gymnasium.vector import AutoresetMode

from cegil_gym.envs.plant_vector import SimplePlantVectorEnv
from cegil_gym.quadrotor.dynamics import TS, simulate_period
from cegil_gym.quadrotor.env import PLANT


class QuadRotorVectorEnv(SimplePlantVectorEnv):
    """N independent QuadRotor-v0 quadrotors, batch dimension first, one NumPy RK4 for all.

    Made by ``gymnasium.make_vec("QuadRotor-v0", num_envs=N,
    vectorization_mode="vector_entry_point")``. The dynamics, spaces, rewards and episode ends
    are those of :class:`~cegil_gym.quadrotor.env.QuadRotorEnv`, and a trajectory equals the
    single env's to rounding (the same RK4 evaluated by NumPy instead of CasADi).

    Reset options (``initial_state`` (N, 12) or (12,), ``previous_action`` (N, 3) or (3,),
    ``reset_mask`` (N,)) and autoreset (``AutoresetMode.NEXT_STEP`` by default, or
    ``DISABLED``) are those of :class:`~cegil_gym.envs.plant_vector.PlantVectorEnv`.
    ``info`` holds ``t`` (N,), ``u`` (N, 3) and ``substates`` (N, 10, 12), each with its
    Gymnasium ``_key`` mask.
    """

    metadata = {"render_modes": [], "render_fps": 1 / TS, "autoreset_mode": AutoresetMode.NEXT_STEP}
    PLANT = PLANT
    EPISODE_STEPS = 50
    simulate = staticmethod(simulate_period)
