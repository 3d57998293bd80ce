"""Fine-tune an imitated policy with stable-baselines3's PPO on the STL robustness reward.

CEGIL trains any SB3 policy by imitation: ``--policy ppo`` is SB3's ``ActorCriticPolicy``,
fitted through its deterministic action (the Gaussian mean, :mod:`trainers.policies`). That
policy drops straight into ``stable_baselines3.PPO``: this script

1. trains one with the CEGIL trainer at small settings (or loads ``policy.pt`` of a run given
   with ``--run``; it must have been trained with ``--policy ppo``),
2. builds PPO on ``STLMonitor(gym.make("FlyingRobot-v0"), reward="robustness")``, whose reward
   is 0 at every step and rho of Phi(p_bar) at the last one, with the same architecture, and
   loads the imitated weights into it,
3. runs ``model.learn`` and compares rho before and after on the same uniform starts of X0,
   through :func:`cegil_gym.rollout.rollout`.

PPO explores with a Gaussian around the imitated mean; its standard deviation starts at
exp(``--log-std``) (SB3's default, exp(0) = 1 on a [-1, 1] action, would wreck the imitation
at the first update). The value function is not trained by imitation: the first updates
learn it from scratch. Whether PPO improves rho depends on the budget; the script reports
what it measured, without a promise.

Run from the repository root (unknown flags go to the trainer of step 1)::

    python examples/sb3_finetune.py                          # about a minute on 2 cores
    python examples/sb3_finetune.py --run runs/FlyingRobot-v0__cegil__0__1700000000
    python examples/sb3_finetune.py --timesteps 50000 --k-max 5
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import DummyVecEnv

import cegil_gym  # registers FlyingRobot-v0 and its problem
from cegil_gym.problems import Problem, make_problem
from cegil_gym.rollout import Policy, RolloutOptions, rollout
from cegil_gym.wrappers import STLMonitor
from trainers import cegil_dagger, load_policy

TRAINER_FLAGS = ["--policy", "ppo", "--eps", "1.2", "--budget", "200", "--k-max", "3",
                 "--neigh-budget", "32", "--validation", "1000", "--final-search", "1000",
                 "--certificate", "1000"]  # fmt: skip
"""Small settings of step 1 (12 expert traces, three iterations, about 25 s): a rough
imitation, which leaves PPO something to improve."""


def imitate(trainer_argv: list[str], output_dir: Path) -> Path:
    """Train a ``--policy ppo`` network with the CEGIL trainer; its run directory.

    :raises RuntimeError: if the trainer stops on bad arguments or an interruption.
    """
    before = set(output_dir.glob("*"))
    code = cegil_dagger.main([*TRAINER_FLAGS, *trainer_argv, "--output-dir", str(output_dir)])
    if code not in cegil_dagger.EXIT_CODES.values():
        raise RuntimeError(f"the trainer exited with {code}")
    (run,) = set(output_dir.glob("*")) - before
    return run


def ppo_from(policy: ActorCriticPolicy, n_envs: int, log_std: float, **ppo_kwargs) -> PPO:
    """PPO on the monitored env's robustness reward, starting from ``policy``'s weights."""
    # SB3's Monitor outside the STLMonitor, so that PPO's ep_rew_mean is the mean rho.
    env = DummyVecEnv(
        [lambda: Monitor(STLMonitor(gym.make("FlyingRobot-v0"), reward="robustness"))] * n_envs
    )
    # The architecture of trainers.policies.make_policy("ppo", ...), so that the weights fit.
    policy_kwargs = {"net_arch": policy.net_arch, "activation_fn": policy.activation_fn}
    model = PPO("MlpPolicy", env, policy_kwargs=policy_kwargs, **ppo_kwargs)
    model.policy.load_state_dict(policy.state_dict())  # strict: every tensor must match
    model.policy.log_std.data.fill_(log_std)
    return model


def robustness(policy: Policy, problem: Problem, starts: np.ndarray) -> np.ndarray:
    """rho of Phi(p_bar) of ``policy``'s closed loop from each start (batched rollouts)."""
    return np.array(
        [t.robustness for t in rollout(policy, problem, starts, RolloutOptions(robustness=True))]
    )


def summary(rho: np.ndarray) -> str:
    return (
        f"min {rho.min():+.3f}, median {np.median(rho):+.3f}, "
        f"{int((rho < 0).sum())} of {len(rho)} violate"
    )


def main(argv: list[str] | None = None) -> int:
    """Imitate (or load), fine-tune with PPO, compare rho; 0 when done."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, help="a run trained with --policy ppo (skip step 1)")
    parser.add_argument("--output-dir", type=Path, default=Path("runs"), help="runs go here")
    parser.add_argument("--timesteps", type=int, default=50_000, help="PPO's total_timesteps")
    parser.add_argument("--n-envs", type=int, default=4, help="monitored envs PPO steps")
    parser.add_argument("--n-steps", type=int, default=2 * cegil_gym.EPISODE_STEPS,
                        help="steps per env between PPO updates")  # fmt: skip
    parser.add_argument("--log-std", type=float, default=-2.0, help="initial log std of PPO")
    parser.add_argument("--lr", type=float, default=1e-4, help="PPO's learning rate")
    parser.add_argument("--starts", type=int, default=1000, help="uniform starts of X0 judged")
    parser.add_argument("--seed", type=int, default=0)
    args, trainer_argv = parser.parse_known_args(argv)
    # PPO's small batches on 2 busy cores: one torch thread made learn() 8x faster (measured).
    torch.set_num_threads(1)

    run = args.run or imitate([*trainer_argv, "--seed", str(args.seed)], args.output_dir)
    imitated = load_policy(run / "policy.pt")
    if not isinstance(imitated, ActorCriticPolicy):
        parser.error(f"{run} holds a {type(imitated).__name__}; train it with --policy ppo")
    problem = make_problem("FlyingRobot-v0")
    x0 = problem.x0
    starts = np.random.default_rng(args.seed).uniform(x0.low, x0.high, (args.starts, x0.dim))
    before = robustness(imitated, problem, starts)
    print(f"imitated policy ({run / 'policy.pt'}): {summary(before)}")

    model = ppo_from(imitated, args.n_envs, args.log_std, n_steps=args.n_steps,
                     batch_size=args.n_steps, learning_rate=args.lr, seed=args.seed)  # fmt: skip
    model.learn(total_timesteps=args.timesteps)
    after = robustness(model.policy, problem, starts)
    print(f"after {model.num_timesteps} PPO timesteps: {summary(after)}")
    model.save(run / "ppo_finetuned.zip")
    print(f"fine-tuned model: {run / 'ppo_finetuned.zip'} (stable_baselines3.PPO.load)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
