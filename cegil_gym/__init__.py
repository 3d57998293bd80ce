"""cegil-gym: counter-example guided imitation learning of controllers from STL specifications.

Importing the package registers the Gymnasium ids (Gymnasium 1.x has no plugin entry points)
and the problems of :mod:`cegil_gym.problems`; ``gymnasium.make("cegil_gym:FlyingRobot-v0")``
imports it on demand. Plants: the paper's flying robot (``FlyingRobot-v0``), the ARCH-COMP
adaptive cruise control (``AdaptiveCruise-v0``) and the ARCH-COMP quadrotor (``QuadRotor-v0``,
an env and a requirement so far, not yet a problem), one package each
(:mod:`cegil_gym.flying_robot`, :mod:`cegil_gym.adaptive_cruise`, :mod:`cegil_gym.quadrotor`)
over what they share (:mod:`cegil_gym.envs`,
:mod:`cegil_gym.experts`, :mod:`cegil_gym.specs`, :mod:`cegil_gym.problems`).
"""

from gymnasium.envs.registration import register, registry

from cegil_gym.problems import list_problems, register_problem

__version__ = "0.1.0"

EPISODE_STEPS = 38
"""Control steps per episode: 15 s of the paper, t = 0 ... 15.2 s at Ts = 0.4 s."""

if "FlyingRobot-v0" not in registry:
    register(
        id="FlyingRobot-v0",
        entry_point="cegil_gym.flying_robot.env:FlyingRobotEnv",
        vector_entry_point="cegil_gym.flying_robot.vector:FlyingRobotVectorEnv",
        max_episode_steps=EPISODE_STEPS,
    )

ACC_EPISODE_STEPS = 50
"""Control steps per AdaptiveCruise-v0 episode: the benchmark's 5 s at Ts = 0.1 s."""

if "AdaptiveCruise-v0" not in registry:
    register(
        id="AdaptiveCruise-v0",
        entry_point="cegil_gym.adaptive_cruise.env:AdaptiveCruiseEnv",
        vector_entry_point="cegil_gym.adaptive_cruise.vector:AdaptiveCruiseVectorEnv",
        max_episode_steps=ACC_EPISODE_STEPS,
    )

QUAD_EPISODE_STEPS = 50
"""Control steps per QuadRotor-v0 episode: the benchmark's 5 s at Ts = 0.1 s."""

if "QuadRotor-v0" not in registry:
    register(
        id="QuadRotor-v0",
        entry_point="cegil_gym.quadrotor.env:QuadRotorEnv",
        vector_entry_point="cegil_gym.quadrotor.vector:QuadRotorVectorEnv",
        max_episode_steps=QUAD_EPISODE_STEPS,
    )

# QuadRotor-v0 has an env and a requirement but no expert yet, so no problem (issue 46).
for _id, _package in (("FlyingRobot-v0", "flying_robot"), ("AdaptiveCruise-v0", "adaptive_cruise")):
    if _id not in list_problems():
        register_problem(_id, f"cegil_gym.{_package}.problem:{_package}")
