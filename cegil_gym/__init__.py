"""cegil-gym: counter-example guided imitation learning of controllers from STL specifications.

Importing the package registers the Gymnasium ids (Gymnasium 1.x has no plugin entry points)
and the problems of :mod:`cegil_gym.problems`; ``gymnasium.make("cegil_gym:FlyingRobot-v0")``
imports it on demand. Plants: the paper's flying robot (``FlyingRobot-v0``), the ARCH-COMP
adaptive cruise control (``AdaptiveCruise-v0``) and the ARCH-COMP quadrotor (``QuadRotor-v0``),
each an env and a problem, one package each
(:mod:`cegil_gym.flying_robot`, :mod:`cegil_gym.adaptive_cruise`, :mod:`cegil_gym.quadrotor`)
over what they share (:mod:`cegil_gym.envs`,
:mod:`cegil_gym.experts`, :mod:`cegil_gym.specs`, :mod:`cegil_gym.problems`).
"""

from gymnasium.envs.registration import register, registry

from cegil_gym.problems import list_problems, register_problem

__version__ = "0.1.0"

EPISODE_STEPS = 38
"""Control steps per episode: 15 s of the paper, t = 0 ... 15.2 s at Ts = 0.4 s."""

ACC_EPISODE_STEPS = 50
"""Control steps per AdaptiveCruise-v0 episode: the benchmark's 5 s at Ts = 0.1 s."""

QUAD_EPISODE_STEPS = 50
"""Control steps per QuadRotor-v0 episode: the benchmark's 5 s at Ts = 0.1 s."""

# id, package, class prefix of its env.py and vector.py (<prefix>Env, <prefix>VectorEnv), steps
_PLANTS = (
    ("FlyingRobot-v0", "flying_robot", "FlyingRobot", EPISODE_STEPS),
    ("AdaptiveCruise-v0", "adaptive_cruise", "AdaptiveCruise", ACC_EPISODE_STEPS),
    ("QuadRotor-v0", "quadrotor", "QuadRotor", QUAD_EPISODE_STEPS),
)
for _id, _package, _prefix, _steps in _PLANTS:
    if _id not in registry:
        register(
            id=_id,
            entry_point=f"cegil_gym.{_package}.env:{_prefix}Env",
            vector_entry_point=f"cegil_gym.{_package}.vector:{_prefix}VectorEnv",
            max_episode_steps=_steps,
        )

for _id, _package, *_ in _PLANTS:
    if _id not in list_problems():
        register_problem(_id, f"cegil_gym.{_package}.problem:{_package}")
