"""The vectorised twin of AdaptiveCruise-v0: N car pairs stepped at once with NumPy."""

from __future__ import annotations

from gymnasium.vector import AutoresetMode

from cegil_gym.adaptive_cruise.dynamics import TS, simulate_period
from cegil_gym.adaptive_cruise.env import PLANT
from cegil_gym.envs.plant_vector import SimplePlantVectorEnv


class AdaptiveCruiseVectorEnv(SimplePlantVectorEnv):
    """N independent AdaptiveCruise-v0 car pairs, batch dimension first, one NumPy RK4 for all.

    Made by ``gymnasium.make_vec("AdaptiveCruise-v0", num_envs=N,
    vectorization_mode="vector_entry_point")``. The dynamics, spaces, rewards and episode ends
    are those of :class:`~cegil_gym.adaptive_cruise.env.AdaptiveCruiseEnv`, and a trajectory
    equals the single env's to rounding (the same RK4 evaluated by NumPy instead of CasADi).

    Reset options (``initial_state`` (N, 6) or (6,), ``previous_action`` (N, 1) or (1,),
    ``reset_mask`` (N,)) and autoreset (``AutoresetMode.NEXT_STEP`` by default, or
    ``DISABLED``) are those of :class:`~cegil_gym.envs.plant_vector.PlantVectorEnv`.
    ``info`` holds ``t`` (N,), ``a_ego`` (N, 1) and ``substates`` (N, 10, 6), each with its
    Gymnasium ``_key`` mask.
    """

    metadata = {"render_modes": [], "render_fps": 1 / TS, "autoreset_mode": AutoresetMode.NEXT_STEP}
    PLANT = PLANT
    EPISODE_STEPS = 50
    simulate = staticmethod(simulate_period)
