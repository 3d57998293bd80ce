"""``python -m trainers.evaluate RUN_DIR``: an independent check of a trained policy.

Simulates the saved policy from N uniform random starts in X0 plus every corner of X0, in
batches through the vector env, and reports the violations of Phi(p_bar), the minimum
robustness and the start where it occurred. Exit code 0 if nothing is violated, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from cegil_gym.rollout import Policy, rollout
from trainers.cegil_dagger import PROBLEMS, Problem
from trainers.falsify import corners, from_unit
from trainers.policies import load_policy


@dataclass(frozen=True)
class Evaluation:
    """Robustness of a policy from a set of starts.

    :param starts: the initial states, (N, 6).
    :param robustness: rho(Phi(p_bar)) from each, (N,).
    """

    starts: np.ndarray
    robustness: np.ndarray

    @property
    def violations(self) -> int:
        return int((self.robustness < 0).sum())

    @property
    def worst_start(self) -> np.ndarray:
        return self.starts[int(np.argmin(self.robustness))]

    def summary(self) -> str:
        return (
            f"{self.violations} violations of Phi(p_bar) out of {len(self.starts)} starts; "
            f"min robustness {self.robustness.min():+.4f} at x0 = "
            f"{np.array2string(self.worst_start, precision=3)}"
        )


def evaluation_starts(problem: Problem, samples: int, seed: int) -> np.ndarray:
    """``samples`` uniform starts in X0, then its corners."""
    x0 = problem.x0
    rng = np.random.default_rng(seed)
    uniform = rng.uniform(x0.low, x0.high, size=(samples, x0.dim))
    at_corners = from_unit(x0, corners(int((~x0.fixed).sum())))
    return np.concatenate([uniform, at_corners])


def evaluate(
    policy: Policy,
    problem: Problem,
    starts: np.ndarray,
    dynamics: str = "differential",
    batch_size: int = 4096,
) -> Evaluation:
    """Robustness of ``policy``'s closed loop from each start, in batches."""
    rho = [
        t.robustness
        for b in range(0, len(starts), batch_size)
        for t in rollout(
            policy, starts[b : b + batch_size], spec=problem.spec, env_kwargs={"dynamics": dynamics}
        )
    ]
    return Evaluation(starts, np.array(rho))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m trainers.evaluate", description=__doc__)
    parser.add_argument("run_dir", type=Path, help="a run directory of trainers.cegil_dagger")
    parser.add_argument("--samples", type=int, default=10_000, help="uniform starts in X0")
    parser.add_argument("--seed", type=int, default=12345, help="seed of the uniform starts")
    args = parser.parse_args(argv)
    try:
        config = json.loads((args.run_dir / "report.json").read_text())["config"]
        policy = load_policy(args.run_dir / "policy.pt")
    except (OSError, KeyError, ValueError) as e:
        parser.error(f"{args.run_dir} is not a finished run directory: {e}")
    # As the run did: more OpenMP threads than free cores made batched rollouts ~20x slower.
    torch.set_num_threads(config["torch_threads"])
    problem = PROBLEMS[config["env_id"]]
    result = evaluate(
        policy, problem, evaluation_starts(problem, args.samples, args.seed), config["dynamics"]
    )
    print(result.summary())
    return 0 if result.violations == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
