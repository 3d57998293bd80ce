"""The imitation library's DAgger (HumanCompatibleAI ``imitation``) on FlyingRobot-v0, beside CEGIL.

Run: ``python -m benchmarks.bench_imitation --imitation-python VENV/bin/python [--quick]
[--solves N] [--cegil-run RUN_DIR]``; writes the "Learning: the imitation library's DAgger"
section of BENCHMARKS.md (not with ``--quick``). ``VENV`` is a venv holding ``imitation`` and
cegil-gym (``pip install imitation casadi`` then ``pip install --no-deps -e .``).

imitation 1.0.1 pins gymnasium 0.29 and stable-baselines3 2.2, which cannot share a venv with
the project (gymnasium >= 1.2, SB3 >= 2.7), so the benchmark has two halves:

* training, in the imitation venv (``--train-imitation OUT``, launched by the other half):
  ``SimpleDAggerTrainer`` on ``gymnasium.make("FlyingRobot-v0")`` with our NMPC as the expert
  and imitation's defaults (beta schedule, round size, BC epochs, batch size, Adam), the
  learner an SB3 ``ActorCriticPolicy`` with the paper's hidden layers, stopped once the expert
  has solved about N NLPs; it exports the policy's weights as plain tensors (:func:`export`);
* judging, in the project's venv: :func:`load` rebuilds the policy, which is judged like
  ``bench_learning``'s learners (violations of Phi(p_bar) from the trainer's held-out uniform
  starts of X0, min robustness, sigma against the expert on the CEGIL run's judging starts).

Only modules that import under both gymnasium 0.29 and 1.x are imported at the top; each half
imports its own side (imitation, or the trainers) inside its functions. With ``IMITATION_PYTHON``
naming the imitation venv's interpreter, ``pytest -m slow tests/test_benchmarks.py`` runs
``--quick`` (~30 s).
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import os
import subprocess
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from torch import nn

import cegil_gym
from cegil_gym.executors import local
from cegil_gym.flying_robot.expert import FlyingRobotMPC

if TYPE_CHECKING:
    from trainers.config import Config

ROOT = Path(__file__).resolve().parent.parent
TITLE = "Learning: the imitation library's DAgger"
OUTPUT = Path("runs/bench_imitation")
"""Where the full benchmark keeps its runs, one ``tmp*`` folder per training."""
QUICK_EPISODES = 2
"""``--quick``: episodes per DAgger round (two rounds)."""
WEIGHTS, INFO = "policy_state.pt", "imitation.json"
"""The export: the policy's state dict (plain tensors) and a JSON of its architecture and of
the run's figures."""


class SolvingExpert(BasePolicy):
    """Our NMPC as the SB3 ``BasePolicy`` that ``SimpleDAggerTrainer`` takes as its expert.

    imitation calls ``predict(..., deterministic=True)``, which refuses a plain callable; SB3's
    ``predict`` hands the observations here and clips the result to the action box (a no-op:
    the NMPC's actions lie in it). The NMPC's ``stats.solves`` counts the expert's queries.
    """

    def __init__(self, expert: FlyingRobotMPC, env: gym.Env) -> None:
        super().__init__(env.observation_space, env.action_space)
        self.expert = expert

    def _predict(self, observation: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        action, _ = self.expert.predict(observation.cpu().numpy())
        return torch.as_tensor(action)


def export(policy: ActorCriticPolicy, directory: Path, info: dict[str, Any]) -> None:
    """Write ``policy`` so that :func:`load` rebuilds it without imitation (any SB3 2.x).

    :param info: figures of the run, stored beside the architecture in ``imitation.json``.
    """
    directory.mkdir(parents=True, exist_ok=True)
    torch.save({k: v.detach().cpu() for k, v in policy.state_dict().items()}, directory / WEIGHTS)
    architecture = {"net_arch": policy.net_arch, "activation_fn": policy.activation_fn.__name__}
    (directory / INFO).write_text(json.dumps({**architecture, **info}, indent=2) + "\n")


def load(directory: Path) -> tuple[ActorCriticPolicy, dict[str, Any]]:
    """The exported policy and its ``imitation.json``.

    The policy is the same SB3 class that imitation trained, so ``predict(obs,
    deterministic=True)`` acts as it did there: the Gaussian's mean, clipped to the action box.
    """
    from trainers.policies import make_policy  # the project's venv only

    info = json.loads((directory / INFO).read_text())
    env = gym.make("FlyingRobot-v0")
    policy = make_policy(
        "ppo",  # SB3's ActorCriticPolicy
        env.observation_space,
        env.action_space,
        net_arch=info["net_arch"],
        activation_fn=getattr(nn, info["activation_fn"]),
    )
    policy.load_state_dict(torch.load(directory / WEIGHTS, weights_only=True))
    policy.set_training_mode(False)
    return policy, info


# -- the training half: runs in the imitation venv --------------------------------------------


def train_imitation(
    output: Path, solves: int, net_arch: Sequence[int], quick: bool = False, seed: int = 0
) -> None:
    """DAgger by imitation's ``SimpleDAggerTrainer`` until the NMPC has solved ~``solves``
    NLPs, exported to ``output`` with :func:`export`.

    One env, so that every expert query labels a kept transition (imitation drops the partial
    episodes of the other envs at the end of a round, and queries the expert for them too).
    The NMPC flags instead of raising on a failed solve: imitation cannot drop a trace, a
    failed solve keeps the solver's last iterate as the label and is counted.

    :param net_arch: hidden layers of the policy's mean (the value head gets none: BC does
        not train it).
    :param quick: rounds of two episodes instead of imitation's default size.
    """
    import datasets  # the imitation venv only: imitation saves each demo as a HF dataset
    import imitation
    import stable_baselines3
    from imitation.algorithms import bc
    from imitation.algorithms.dagger import DAggerTrainer, SimpleDAggerTrainer
    from imitation.data.wrappers import RolloutInfoWrapper
    from imitation.util import logger as imitation_logger
    from imitation.util.util import make_vec_env

    datasets.disable_progress_bars()  # one bar per saved episode otherwise
    torch.set_num_threads(1)  # as CEGIL's trainer: the machine has 2 cores, shared
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    venv = make_vec_env(
        "FlyingRobot-v0", rng=rng, n_envs=1, post_wrappers=[lambda env, _: RolloutInfoWrapper(env)]
    )
    env = gym.make("FlyingRobot-v0")
    policy = ActorCriticPolicy(
        env.observation_space,
        env.action_space,
        lambda _: torch.finfo(torch.float32).max,  # as imitation's default: BC has its own Adam
        net_arch={"pi": list(net_arch), "vf": []},
        activation_fn=nn.ReLU,
    )
    logger = imitation_logger.configure(output / "log", ["csv"])
    learner = bc.BC(
        observation_space=env.observation_space,
        action_space=env.action_space,
        rng=rng,
        policy=policy,
        custom_logger=logger,
    )
    expert = SolvingExpert(FlyingRobotMPC(on_failure="flag"), env)
    trainer = SimpleDAggerTrainer(
        venv=venv,
        scratch_dir=output / "dagger",
        expert_policy=expert,
        rng=rng,
        bc_trainer=learner,
        custom_logger=logger,
    )
    defaults = inspect.signature(SimpleDAggerTrainer.train).parameters
    round_size = (
        {
            "rollout_round_min_episodes": QUICK_EPISODES,
            "rollout_round_min_timesteps": QUICK_EPISODES * cegil_gym.EPISODE_STEPS,
        }
        if quick
        else {k: defaults[k].default for k in ("rollout_round_min_episodes",
                                                "rollout_round_min_timesteps")}
    )  # fmt: skip
    started = time.perf_counter()
    trainer.train(solves, bc_train_kwargs={"progress_bar": False}, **round_size)
    wall = time.perf_counter() - started
    stats = expert.expert.stats
    schedule, optimizer = trainer.beta_schedule, learner.optimizer
    parameters = ", ".join(f"{k}={v}" for k, v in vars(schedule).items())
    export(
        learner.policy,
        output,
        {
            "imitation": imitation.__version__,
            "gymnasium": gym.__version__,
            "stable_baselines3": stable_baselines3.__version__,
            "rounds": trainer.round_num,
            "expert_solves": stats.solves,
            "expert_solver": expert.expert.solver,
            "expert_failures": stats.failures,
            "warm_solves": stats.warm_solves,
            "expert_seconds": sum(stats.solve_times),
            "beta_schedule": f"{type(schedule).__name__}({parameters})",
            **round_size,
            "bc_epochs_per_round": DAggerTrainer.DEFAULT_N_EPOCHS,
            "batch_size": learner.batch_size,
            "optimizer": f"{type(optimizer).__name__}(lr={optimizer.defaults['lr']})",
            "ent_weight": learner.loss_calculator.ent_weight,
            "wall_time": wall,
        },
    )


# -- the judging half: runs in the project's venv ---------------------------------------------


def judge_export(
    policy: ActorCriticPolicy, info: dict[str, Any], samples: int, reference: Path, config: Config
) -> dict[str, Any]:
    """The exported policy's row of ``bench_learning.table``.

    :param info: the export's ``imitation.json`` (rounds, solves, wall time).
    :param reference: a run directory whose cached expert traces give sigma's reference (the
        CEGIL run's, so both learners are compared with the same expert traces); written
        there if missing.
    :param config: that run's settings (problem, n_jobs).
    """
    from benchmarks.bench_learning import judge_policy
    from cegil_gym.problems import make_problem
    from cegil_gym.stl.mining import similarity_from_fronts
    from trainers.judging import expert_reference, learner_front

    problem = make_problem(config.problem, **config.problem_kwargs)
    expert = expert_reference(
        reference, problem, max_starts=config.judging, executor=local(config.workers.n_jobs)
    )
    front = learner_front(policy, expert.starts, problem)
    return {
        **judge_policy(policy, samples),
        "sigma": similarity_from_fronts(expert.front, front),
        "status": "-",
        "iterations": info["rounds"],
        "solves": info["expert_solves"],
        "wall": info["wall_time"],
        "setting": "imitation's defaults",
    }


def run(
    python: str, solves: int, samples: int, output: Path, cegil_run: Path | None, quick: bool
) -> tuple[list[tuple[str, dict]], dict[str, Any]]:
    """Train in the imitation venv, then judge; the table's rows (CEGIL's first, if given)
    and the export's ``imitation.json``."""
    from benchmarks import bench_learning
    from trainers.config import DEFAULT_NET_ARCH, Config

    folder = Path(tempfile.mkdtemp(dir=output))
    command = [python, "-m", "benchmarks.bench_imitation", "--train-imitation", str(folder),
               "--solves", str(solves), "--net-arch", *map(str, DEFAULT_NET_ARCH)]  # fmt: skip
    subprocess.run([*command, *(["--quick"] if quick else [])], cwd=ROOT, check=True)
    rows = []
    if cegil_run is None:
        reference, config = output, Config()
    else:
        reference = cegil_run
        config = Config.from_settings(json.loads((cegil_run / "report.json").read_text())["config"])
        rows.append(("CEGIL", bench_learning.row(cegil_run, samples, "defaults")))
    policy, info = load(folder)
    row = judge_export(policy, info, samples, reference, config)
    rows.append((f"imitation {info['imitation']} DAgger", row))
    return rows, info


def section(
    rows: list[tuple[str, dict]], info: dict[str, Any], cegil_run: Path | None, load: str
) -> str:
    """The section's text around ``bench_learning.table``; ``load`` from ``load_note``."""
    from benchmarks.bench_learning import table

    layers = "-".join(map(str, info["net_arch"]["pi"]))
    budget = "CEGIL's expert solves in that run" if cegil_run is not None else "the given solves"
    return (
        f"imitation {info['imitation']} (gymnasium {info['gymnasium']}, stable-baselines3 "
        f"{info['stable_baselines3']}) in a separate venv with casadi and cegil-gym "
        "(`--no-deps`); the vector envs are imported only by their registrations, so "
        '`gymnasium.make("FlyingRobot-v0")` and the NMPC run there unchanged. '
        "`SimpleDAggerTrainer` on one `FlyingRobot-v0` (imitation's `make_vec_env` with "
        "`RolloutInfoWrapper`), our NMPC as the expert (an SB3 `BasePolicy` adapter), stopped "
        f"after the first round that reaches {budget}; imitation labels every visited state "
        "with the expert, whichever action is executed. imitation's defaults otherwise: "
        f"{info['beta_schedule']} beta schedule, rounds of at least "
        f"{info['rollout_round_min_timesteps']} steps and {info['rollout_round_min_episodes']} "
        f"episodes, {info['bc_epochs_per_round']} BC epochs per round over all data, batch "
        f"{info['batch_size']}, {info['optimizer']}; the learner's rollouts sample its Gaussian "
        "(imitation calls its `predict` without `deterministic`). The learner: an SB3 "
        f"`ActorCriticPolicy` with hidden layers {layers} ReLU like the paper's network, but "
        "no input scaling layer, a linear mean clipped to the action box instead of tanh, and "
        f"trained by BC's Gaussian log-likelihood (plus {info['ent_weight']:g} x entropy), not "
        'by our RMSE. It is judged like the learners of "Learning": violations of '
        "Phi(p_bar) out of 100,000 held-out uniform starts of X0, sigma against the expert on "
        f"the held-out judging starts. Expert failures ({info['expert_solver']} with its "
        f"ladder, flagged and kept as labels): {info['expert_failures']}. Wall: DAgger's "
        f"`train` call (imitation), of which the NMPC's solves took {info['expert_seconds']:.0f} s "
        f"({info['warm_solves'] / info['expert_solves']:.0%} warm-started: an executed learner "
        f"action breaks the NMPC's plan); the run's iterations (CEGIL). {load}.\n\n" + table(rows)
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--imitation-python", help="the interpreter of the imitation venv")
    parser.add_argument("--quick", action="store_true", help="tiny run, no BENCHMARKS.md")
    parser.add_argument("--solves", type=int, help="expert solves (default: the CEGIL run's)")
    parser.add_argument("--cegil-run", type=Path, help="the finished CEGIL run to compare with")
    parser.add_argument(
        "--output",
        type=Path,
        help=f"keep the runs here (default: {OUTPUT}; with --quick a temporary folder, removed)",
    )
    parser.add_argument("--train-imitation", type=Path, metavar="OUT",
                        help="(imitation venv) train, export to OUT")  # fmt: skip
    parser.add_argument("--net-arch", type=int, nargs="+", help="(with --train-imitation)")
    args = parser.parse_args(argv)
    if args.train_imitation is not None:
        if args.solves is None or args.net_arch is None:
            parser.error("--train-imitation needs --solves and --net-arch")
        train_imitation(args.train_imitation, args.solves, args.net_arch, args.quick)
        return
    if args.imitation_python is None:
        parser.error("--imitation-python is required")
    from benchmarks.bench_learning import expert_solves
    from benchmarks.common import load_note, write_section  # trainers: gymnasium 1.x only

    if args.solves is not None:
        solves = args.solves
    elif args.quick:
        solves = 2 * QUICK_EPISODES * cegil_gym.EPISODE_STEPS
    elif args.cegil_run is not None:
        solves = expert_solves(args.cegil_run)
    else:
        parser.error("give --cegil-run (its expert solves are the budget) or --solves")
    load_before = os.getloadavg()[0]
    with contextlib.ExitStack() as stack:
        output = args.output or (
            Path(stack.enter_context(tempfile.TemporaryDirectory())) if args.quick else OUTPUT
        )
        output.mkdir(parents=True, exist_ok=True)
        rows, info = run(
            args.imitation_python, solves, 200 if args.quick else 100_000, output,
            args.cegil_run, args.quick,
        )  # fmt: skip
    body = section(rows, info, args.cegil_run, load_note(load_before))
    print(body)
    if not args.quick:
        write_section(
            TITLE,
            body,
            f"python -m benchmarks.bench_imitation --imitation-python {args.imitation_python}"
            + ("" if args.cegil_run is None else f" --cegil-run {args.cegil_run}")
            + ("" if args.solves is None else f" --solves {args.solves}"),
        )


if __name__ == "__main__":
    main()
