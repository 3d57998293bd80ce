"""The scripts of ``examples/`` run, at tiny settings, and do what their docstrings say.

As the imitation library does, each example's ``main(argv)`` is called in-process (fast);
one test runs them as a user does, in subprocesses from the repository root.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from cegil_gym.problems import check_problem, list_problems, make_problem
from cegil_gym.rollout import RolloutOptions, rollout
from examples import custom_problem, quick_start, sb3_finetune
from trainers import cegil_dagger, load_policy
from trainers.cegil_dagger import EXIT_CODES
from trainers.certificate import judge, uniform_starts

from .conftest import TINY_RUN

REPO = Path(__file__).resolve().parent.parent
TINY_CUSTOM = ["--eps", "0.5", "--budget", "24", "--epochs", "10", "--k-max", "2",
               "--validation", "256", "--certificate", "1000", "--no-progress"]  # fmt: skip
"""Trainer flags of a double-integrator run that takes seconds (4 expert traces)."""


def _rho(text: str, label: str) -> float:
    (value,) = re.findall(rf"{label}\s+rho = ([-+]\d+\.\d+)", text)
    return float(value)


def check_run(directory: Path, code: int | None, problem_id: str) -> dict:
    """A finished run directory: its files, and the exit code of its last status."""
    assert directory.name.startswith(f"{problem_id}__cegil__0__")
    report = json.loads((directory / "report.json").read_text())
    status = report["iterations"][-1]["status"]
    assert status in EXIT_CODES
    assert code is None or code == EXIT_CODES[status]
    for name in ("policy.pt", "dataset.npz", "report.md", "checkpoint.json"):
        assert (directory / name).stat().st_size > 0
    assert report["certificate"]["samples"] == 1000
    return report


def test_quick_start(capsys):
    assert quick_start.main(["--steps", "6", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    monitor, via_rollout = _rho(out, "STLMonitor:"), _rho(out, r"rollout\(\):")
    assert np.isfinite(monitor) and monitor == via_rollout
    assert ("satisfied" if monitor > 0 else "violated") in out


def test_custom_problem_is_a_valid_problem():
    assert custom_problem.ID in list_problems()
    problem = make_problem(custom_problem.ID)
    check_problem(problem)
    assert problem.spec.names[-2:] == ("t_st", "p_st")  # the report's front axes
    # The expert meets Phi(p_bar) from the corners of X0, and the single env (its episodes)
    # and the vector env (the network's rollouts) simulate the same plant.
    corners = np.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]])
    expert = problem.make_expert()
    single = rollout(expert, problem, corners, RolloutOptions(robustness=True, batched=False))
    batched = rollout(expert, problem, corners, RolloutOptions(robustness=True))
    rho = np.array([t.robustness for t in single])
    assert (rho > 0).all()
    np.testing.assert_allclose([t.robustness for t in batched], rho, atol=1e-9)
    np.testing.assert_allclose(batched[3].states, single[3].states, atol=1e-9)


def test_custom_problem_trains(tmp_path):
    code = custom_problem.main([*TINY_CUSTOM, "--output-dir", str(tmp_path)])
    (directory,) = tmp_path.iterdir()
    report = check_run(directory, code, custom_problem.ID)
    config = report["config"]
    assert config["problem"] == custom_problem.ID
    assert (config["state_eps"], config["fine_eps"], config["workers"]["n_jobs"]) == (0.05, 0.05, 1)
    assert report["iterations"][0]["expert_solves"] == 4 * custom_problem.STEPS  # 2x2 net
    action, _ = load_policy(directory / "policy.pt").predict(np.zeros(3, np.float32))
    assert action.shape == (1,)


def test_the_loop_repairs_a_weak_first_network(tmp_path):
    """The trainer's point, judged on 2,000 held-out uniform starts: the first network (10
    epochs on 16 expert traces) violates from a large share of X0; three more iterations of
    counter-examples and expert fixes (resumed, as a user would) leave few violations."""
    flags = ["--problem", "examples.custom_problem:make_problem", *custom_problem.TRAINER_FLAGS,
             "--epochs", "10", "--budget", "24", "--validation", "256", "--final-search", "256",
             "--certificate", "256",
             "--judging", "8", "--no-progress"]  # fmt: skip
    assert cegil_dagger.main([*flags, "--k-max", "1", "--output-dir", str(tmp_path)]) == 4
    (run_dir,) = tmp_path.iterdir()
    problem = custom_problem.make_problem()
    starts = uniform_starts(problem.x0, 2000, np.random.default_rng(7))
    first = judge(load_policy(run_dir / "policy.pt"), problem, starts).violations
    cegil_dagger.main(["--resume", str(run_dir), "--k-max", "4"])
    iterations = json.loads((run_dir / "report.json").read_text())["iterations"]
    assert len(iterations) >= 2 and iterations[1]["counter_examples"] > 0
    last = judge(load_policy(run_dir / "policy.pt"), problem, starts).violations
    assert first > 400 and last < first / 10, (first, last)  # measured: 873 -> 13


def test_sb3_finetune(tmp_path, capsys):
    flags = ["--timesteps", "152", "--n-envs", "2", "--n-steps", "38", "--starts", "16"]
    assert sb3_finetune.main([*flags, *TINY_RUN, "--output-dir", str(tmp_path)]) == 0
    (directory,) = tmp_path.iterdir()
    assert check_run(directory, None, "FlyingRobot-v0")["config"]["policy"] == "ppo"
    out = capsys.readouterr().out
    assert "after 152 PPO timesteps" in out
    imitated = load_policy(directory / "policy.pt")
    tuned = PPO.load(directory / "ppo_finetuned.zip").policy
    before, after = imitated.state_dict(), tuned.state_dict()
    assert before.keys() == after.keys()
    weights = [k for k in before if k != "log_std"]  # log_std is set, not learnt, at the start
    assert any(not torch.equal(before[k], after[k]) for k in weights)  # PPO did update

    # Before learning, the PPO model acts exactly as the imitated policy: same weights.
    model = sb3_finetune.ppo_from(imitated, n_envs=1, log_std=-2.0, n_steps=38, batch_size=38)
    obs = np.random.default_rng(0).uniform(-1, 1, (64, 8)).astype(np.float32)
    np.testing.assert_array_equal(
        model.policy.predict(obs, deterministic=True)[0],
        imitated.predict(obs, deterministic=True)[0],
    )
    problem = make_problem("FlyingRobot-v0")
    centre = (problem.x0.low + problem.x0.high)[None] / 2
    rho = sb3_finetune.robustness(model.policy, problem, centre)
    assert np.isfinite(rho).all()
    np.testing.assert_array_equal(rho, sb3_finetune.robustness(imitated, problem, centre))


def test_examples_run_as_scripts(tmp_path):
    """``python examples/NAME.py`` and the trainer's ``--problem package.module:factory``."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }

    def run(*args: str) -> subprocess.CompletedProcess:
        command = [sys.executable, *args]
        return subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)

    done = run("examples/quick_start.py", "--steps", "3")
    assert done.returncode == 0, done.stderr
    assert np.isfinite(_rho(done.stdout, "STLMonitor:"))

    factory = "examples.custom_problem:make_problem"
    flags = [*custom_problem.TRAINER_FLAGS, *TINY_CUSTOM, "--output-dir", str(tmp_path)]
    done = run("-m", "trainers.cegil_dagger", "--problem", factory, *flags)
    assert done.returncode in EXIT_CODES.values(), done.stderr
    (directory,) = tmp_path.iterdir()
    assert check_run(directory, done.returncode, custom_problem.ID)["config"]["problem"] == factory
    # The import path lets a fresh process find the problem again.
    done = run("-m", "trainers.evaluate", str(directory), "--samples", "200")
    assert done.returncode in (0, 1), done.stderr
    assert "uniform starts: min robustness" in done.stdout


@pytest.mark.parametrize("module", [quick_start, custom_problem, sb3_finetune])
def test_examples_say_how_to_run(module):
    assert f"python examples/{Path(module.__file__).name}" in module.__doc__
