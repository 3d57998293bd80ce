"""cegil-gym: counter-example guided imitation learning of controllers from STL specifications.

Importing the package registers the Gymnasium ids (Gymnasium 1.x has no plugin entry points)
and the problems of :mod:`cegil_gym.problems`; ``gymnasium.make("cegil_gym:FlyingRobot-v0")``
imports it on demand.
"""

from gymnasium.envs.registration import register, registry

from cegil_gym.problems import list_problems, register_problem

__version__ = "0.1.0"

EPISODE_STEPS = 38
"""Control steps per episode: 15 s of the paper, t = 0 ... 15.2 s at Ts = 0.4 s."""

if "FlyingRobot-v0" not in registry:
    register(
        id="FlyingRobot-v0",
        entry_point="cegil_gym.envs.flying_robot:FlyingRobotEnv",
        vector_entry_point="cegil_gym.envs.flying_robot_vector:FlyingRobotVectorEnv",
        max_episode_steps=EPISODE_STEPS,
    )

if "FlyingRobot-v0" not in list_problems():
    register_problem("FlyingRobot-v0", "cegil_gym.case_studies:flying_robot")
