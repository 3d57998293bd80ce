"""Quick start: the flying robot, its NMPC expert and the STL requirement in one closed loop.

Shows the four pieces every other example builds on:

1. the env, ``gymnasium.make("FlyingRobot-v0")`` (registered by ``import cegil_gym``);
2. the expert, :class:`cegil_gym.experts.FlyingRobotMPC`, with SB3's ``predict``;
3. :class:`cegil_gym.wrappers.STLMonitor`, which judges the episode against the paper's
   Phi(p_bar) on the RK4 substeps and puts the robustness rho in the last step's ``info``;
4. the same closed loop through :func:`cegil_gym.rollout.rollout` on the problem
   ``make_problem("FlyingRobot-v0")``, the function the trainer simulates with.

Both ways must give the same rho (same env, same solver, same start); the script says so and
exits with 1 if they do not. rho > 0 means the trace satisfies Phi(p_bar); an episode cut
short with ``--steps`` usually violates it, the robot having had no time to settle.

Run from the repository root::

    python examples/quick_start.py                # one 15.2 s episode (38 steps) from seed 0
    python examples/quick_start.py --steps 10 --seed 3
"""

from __future__ import annotations

import argparse
import sys

import gymnasium as gym
import numpy as np

import cegil_gym  # registers FlyingRobot-v0 and its problem
from cegil_gym.flying_robot.expert import FlyingRobotMPC
from cegil_gym.problems import make_problem
from cegil_gym.rollout import RolloutOptions, rollout
from cegil_gym.wrappers import STLMonitor


def monitored_episode(steps: int, seed: int) -> tuple[np.ndarray, float]:
    """One closed loop of the expert in the monitored env from a random start of X0.

    :param steps: control steps of the episode (the registered 38 is the paper's 15.2 s).
    :param seed: the seed of the start.
    :return: the start x(0) and rho of Phi(p_bar) on the episode's trace.
    """
    env = STLMonitor(gym.make("FlyingRobot-v0", max_episode_steps=steps))
    expert = FlyingRobotMPC()
    obs, info = env.reset(seed=seed)
    start = info["substates"][0]  # the plant state; obs is (x, u_prev)
    first = True
    while True:
        # episode_start tells the NMPC to drop its warm start, as rollout() does.
        action, _ = expert.predict(obs, episode_start=np.array([first]), deterministic=True)
        first = False
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    env.close()
    print(f"{env.problem.spec.formula}  with p_bar = {env.problem.spec.default}")
    print(f"expert from x0 = {np.round(start, 3)}: {len(env.trace)} samples every {env.dt} s")
    return start, info["stl"]["robustness"]


def rollout_robustness(start: np.ndarray, steps: int) -> float:
    """rho of the expert's closed loop from ``start``, through ``rollout`` on the problem."""
    problem = make_problem("FlyingRobot-v0")
    # batched=False: one episode at a time, so that the solver keeps its warm start along it.
    options = RolloutOptions(steps=steps, robustness=True, batched=False)
    (trace,) = rollout(FlyingRobotMPC(), problem, [start], options)
    return trace.robustness


def main(argv: list[str] | None = None) -> int:
    """Run both closed loops and compare their robustness; 0 if they agree, else 1."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=cegil_gym.EPISODE_STEPS,
                        help="control steps of the episode (default: the paper's 38)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="seed of the start in X0")
    args = parser.parse_args(argv)
    start, rho_monitor = monitored_episode(args.steps, args.seed)
    print(f"STLMonitor:  rho = {rho_monitor:+.4f}")
    rho_rollout = rollout_robustness(start, args.steps)
    print(f"rollout():   rho = {rho_rollout:+.4f}")
    if not np.isclose(rho_monitor, rho_rollout, rtol=0, atol=1e-9):
        print("the two closed loops disagree", file=sys.stderr)
        return 1
    print("satisfied" if rho_rollout > 0 else "violated", "Phi(p_bar)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
