"""What every plant's environments share: :class:`~cegil_gym.envs.plant.Plant` (one
description that gives the single env and, in :mod:`cegil_gym.envs.plant_vector`, its
vectorised twin) and the fixed-step RK4 of :mod:`cegil_gym.envs.rk4`.

The plants themselves live in their problems' packages (:mod:`cegil_gym.flying_robot`,
:mod:`cegil_gym.adaptive_cruise`). Each keeps its vector env in a module of its own, imported
only by the registration's ``vector_entry_point``, because the vector envs need gymnasium >=
1.0 (``gymnasium.vector.AutoresetMode``) while the single env, its dynamics and the expert
also import under gymnasium 0.29 (the imitation library's pin, ``benchmarks/bench_imitation.py``).
"""
