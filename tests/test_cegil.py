"""The CEGIL trainer end to end on small settings: Algorithms 1-3, checkpoints, CLI."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest
import torch

from cegil_gym.errors import ConfigurationError
from cegil_gym.problems import Box, make_problem
from cegil_gym.rollout import Trajectory
from trainers import load_policy
from trainers.cegil import _departure_order, epsilon_net_data, fix_and_merge, get_new_data
from trainers.cegil_dagger import (
    EXIT_CODES,
    EXIT_INTERRUPTED,
    EXIT_TERMINATED,
    _parser,
    config_from_flags,
    main,
)
from trainers.certificate import HELD_OUT_SEED
from trainers.config import Config, configure
from trainers.dataset import Dataset
from trainers.evaluate import main as evaluate_main
from trainers.grid import StateGrid
from trainers.iteration import IterationWork
from trainers.policies import fit_policy as real_fit_policy
from trainers.policies import network_of
from trainers.quick import QUICK_TRAINER_FLAGS
from trainers.run import NEW_DATA, NO_COUNTER_EXAMPLE, NO_NEW_DATA, Run

from .conftest import TINY_RUN, monitored_episode

STATUSES = {NEW_DATA, NO_COUNTER_EXAMPLE, NO_NEW_DATA}


def run_dir(output: Path) -> Path:
    (directory,) = output.iterdir()
    return directory


def test_end_to_end_run_and_resume(tiny_run, tmp_path):
    directory, code = tiny_run
    assert directory.name.startswith("FlyingRobot-v0__cegil__0__")
    report = json.loads((directory / "report.json").read_text())
    rows = report["iterations"]
    assert code == EXIT_CODES[rows[-1]["status"]]
    assert [r["iteration"] for r in rows] == list(range(1, len(rows) + 1))
    assert rows[0]["status"] == NEW_DATA and rows[0]["simulations"] == 0
    # The epsilon-net of X0 at eps 1.2 (3x2x2x1): 12 traces of 38 steps, or fewer once settled.
    assert 12 * 3 <= rows[0]["expert_solves"] < 12 * 38
    assert {r["status"] for r in rows} <= STATUSES
    for name in ("policy.pt", "dataset.npz", "checkpoint.json", "progress.csv", "state.npz"):
        assert (directory / name).stat().st_size > 0
    policy = load_policy(directory / "policy.pt")
    action, _ = policy.predict(np.zeros(8, np.float32), deterministic=True)
    assert action.shape == (2,)

    # Resume a copy with a larger k_max: a run stopped by k_max goes on, a finished one stays.
    before = Dataset.load(directory / "dataset.npz")
    copy = Path(shutil.copytree(directory, tmp_path / directory.name))
    code = main(["--resume", str(copy), "--k-max", "3", "--no-progress"])
    resumed = json.loads((copy / "report.json").read_text())["iterations"]
    assert resumed[: len(rows)] == rows
    assert code == EXIT_CODES[resumed[-1]["status"]]
    expected = [1, 2, 3] if rows[-1]["status"] == NEW_DATA else [1, 2]
    assert [r["iteration"] for r in resumed] == expected
    after = Dataset.load(copy / "dataset.npz")
    np.testing.assert_array_equal(after.obs[: len(before)], before.obs)
    logged = (copy / "progress.csv").read_text().splitlines()
    assert len(logged) == 1 + len(resumed)  # the header, then every iteration, old ones too


def test_a_run_computes_the_same_in_one_process_as_on_two_workers(tiny_run, tmp_path):
    """``--n-jobs`` changes where a run computes, not what (README "Cores"): the tiny run (one
    process) again with two worker processes, which simulate the expert and judge the network
    there, gives the same record, rho to the last bit, and the same data."""
    assert main([*TINY_RUN, "--n-jobs", "2", "--output-dir", str(tmp_path)]) == tiny_run[1]
    (run,) = tmp_path.iterdir()

    def record(directory: Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
        report = json.loads((directory / "report.json").read_text())
        timings = ("wall_time", "phases")
        rows = [{k: v for k, v in r.items() if k not in timings} for r in report["iterations"]]
        return rows, report["certificate"]

    assert record(run) == record(tiny_run[0])
    np.testing.assert_array_equal(
        Dataset.load(run / "dataset.npz").obs, Dataset.load(tiny_run[0] / "dataset.npz").obs
    )


def test_settings_load_without_torch(tmp_path):
    """Reading and checking settings (a TOML file, --help's fields) is quick: trainers.config
    imports neither torch nor stable-baselines3."""
    check = (
        "import sys; from trainers.config import Config, load_toml; Config(hidden=[8]); "
        "print(sorted({'torch', 'stable_baselines3'} & set(sys.modules)))"
    )
    out = subprocess.run(
        [sys.executable, "-c", check], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"


def test_a_learner_of_another_size_trains_end_to_end(tmp_path):
    """--hidden sizes the learner: the run trains, saves, resumes and judges a 2 x 32 net."""
    code = main([*TINY_RUN, "--k-max", "1", "--hidden", "32,32", "--output-dir", str(tmp_path)])
    directory = run_dir(tmp_path)
    rows = json.loads((directory / "report.json").read_text())["iterations"]
    assert code == EXIT_CODES[rows[-1]["status"]]
    policy = load_policy(directory / "policy.pt")
    assert policy.net_arch == [32, 32]
    assert [w.shape for w in network_of(policy).weights] == [(8, 32), (32, 32), (32, 2)]
    assert Run.resume(directory, {}).config.net_arch == [32, 32]
    assert Config(hidden="paper").net_arch == [256] * 6 and Config().policy_kwargs() == {}


def test_counter_examples_in_covered_cells_add_no_data(tmp_path):
    config = Config.from_settings(dict(eps=1.2, n_jobs=1, progress=False, output_dir=str(tmp_path)))
    run, work = Run(config, tmp_path), IterationWork(1)
    data, status = get_new_data(run.state, run.paper, work)
    assert status == NEW_DATA and len(data) > 0
    # A "counter-example" that only visits states of D: every cell it touches is covered.
    (nominal,) = run.paper.sim_nominal(data.obs[:1, :6], work)
    visited_covered = Trajectory(nominal.times, nominal.states, data.obs[:20], data.actions[:20])
    merged, status = fix_and_merge(run.paper, data, [visited_covered], work)
    assert status == NO_NEW_DATA and merged is data


def test_sim_nominal_ends_a_trace_once_the_plant_has_settled(tmp_path):
    start = np.array([[3.8, 3.8, 1.0, 0.5, -0.5, 0.2]])
    traces = {}
    for settle in (0, 2):
        config = Config.from_settings(
            dict(settle=settle, n_jobs=1, progress=False, output_dir=str(tmp_path))
        )
        paper, work = Run(config, tmp_path).paper, IterationWork(1)
        (traces[settle],) = paper.sim_nominal(start, work)
        assert work.expert_solves == traces[settle].steps
    whole, settled = traces[0], traces[2]
    assert whole.steps == 38 and 3 <= settled.steps < 38 and not settled.terminated
    np.testing.assert_array_equal(settled.actions, whole.actions[: settled.steps])
    last = paper.states(settled.observations[-3:])
    assert (np.ptp(last, axis=0) < paper.grid.cell_side).all()
    # The flying robot's default; the ACC's cars drive on, so its traces stay whole.
    assert configure({})[0].settle == 2
    assert configure({"problem": "AdaptiveCruise-v0"})[0].settle == 0


def test_fix_and_merge_adds_cells_next_to_the_data(tmp_path):
    config = Config.from_settings(
        dict(eps=1.2, n_jobs=1, progress=False, neigh_budget=3, output_dir=str(tmp_path))
    )
    paper, work = Run(config, tmp_path).paper, IterationWork(1)
    data = epsilon_net_data(paper, work)
    start = data.obs[5].copy()
    start[:6] += paper.grid.cell_side * 1.01  # the diagonal neighbour cell of a covered one
    traces = paper.sim_nominal(start[None, :6], work, start[None, 6:])
    merged, status = fix_and_merge(paper, data, traces, work)
    assert status == NEW_DATA and len(merged) > len(data)
    np.testing.assert_array_equal(merged.obs[: len(data)], data.obs)
    assert len(paper.grid.grid_filter(paper.states(merged.obs))) == len(merged)  # one per cell


def test_warm_fits_take_their_own_epochs_lr_and_schedule(tmp_path):
    """The first fit runs ``epochs`` at ``lr`` along ``lr_schedule``; a fit that continues the
    previous network runs ``warm_epochs`` at ``warm_lr`` along ``warm_schedule``."""
    settings = dict(epochs=3, lr=2e-3, lr_schedule="constant", patience=100, warm_epochs=4,
                    warm_lr=5e-4, warm_schedule="cosine", warm_patience=100)  # fmt: skip
    run = Run(
        Config.from_settings(dict(n_jobs=1, progress=False, output_dir=str(tmp_path), **settings)),
        tmp_path,
    )
    rng = np.random.default_rng(0)
    n = 400
    data = Dataset(rng.normal(size=(n, 8)), rng.uniform(-1, 1, (n, 2)), np.arange(n), np.zeros(n))
    first, warm = IterationWork(1), IterationWork(2)
    policy = run.paper.train(None, data, first)
    np.testing.assert_array_equal(first.fit.lr_history, np.full(3, 2e-3))
    run.paper.train(policy, data, warm)
    k = np.arange(1, 5)
    np.testing.assert_allclose(warm.fit.lr_history, 5e-4 * (1 + np.cos(np.pi * k / 4)) / 2,
                               atol=1e-12)  # fmt: skip


class _Drawn(Exception):
    """Raised by a recorder once it has the generator that a helper was about to use."""


def _first_draws(paper, k: int, monkeypatch) -> dict[str, float]:
    """The first number of each random stream that ``paper``'s iteration k seeds."""
    draws: dict[str, float] = {}

    def falsify(*args, seed, **kwargs):
        draws[f"search {len(draws)}"] = np.random.default_rng(seed).random()
        raise _Drawn

    def validate(controller, problem, samples, rng, **kwargs):
        draws["validation"] = rng.random()
        raise _Drawn

    def fit_policy(*args, seed, **kwargs):
        draws["split"] = np.random.default_rng(seed).random()
        raise _Drawn

    monkeypatch.setattr("trainers.helpers.falsify", falsify)
    monkeypatch.setattr("trainers.helpers.validate", validate)
    monkeypatch.setattr("trainers.helpers.fit_policy", fit_policy)
    work = IterationWork(k)
    for helper in (paper._falsify, paper._final_search, paper._validate):
        with pytest.raises(_Drawn):
            helper(None, work)
    with pytest.raises(_Drawn):
        paper.train(None, None, work)
    draws["init"] = torch.rand(1).item()  # torch's generator as the fit left it
    return draws


def test_no_two_runs_iterations_or_streams_share_a_generator(tmp_path, monkeypatch):
    """Each stream is seeded (seed, k, STREAM): seed 0's iteration 3 is not seed 1's iteration
    2 (``seed + k`` made them the same), and no stream is the certificate's starts."""

    def run(seed):
        settings = dict(seed=seed, n_jobs=1, progress=False, output_dir=str(tmp_path))
        return Run(Config.from_settings(settings), tmp_path).paper

    seen = {"certificate": np.random.default_rng(HELD_OUT_SEED).random()}
    for seed, k in ((0, 3), (1, 2), (0, 2)):
        draws = _first_draws(run(seed), k, monkeypatch)
        seen |= {(seed, k, name): value for name, value in draws.items()}
    split = [seen[(seed, k, "split")] for seed, k in ((0, 3), (1, 2), (0, 2))]
    assert split[0] == split[2] != split[1]  # a run's split does not move as D grows
    values = [v for key, v in seen.items() if key[-1] != "split"] + split[:2]
    assert len(set(values)) == len(values) == 1 + 3 * 4 + 2


def test_dagger_baseline_runs(tmp_path):
    code = main(
        [
            *TINY_RUN,
            "--algorithm",
            "dagger",
            "--k-max",
            "2",
            "--dagger-rollouts",
            "3",
            "--output-dir",
            str(tmp_path),
        ]
    )
    rows = json.loads((run_dir(tmp_path) / "report.json").read_text())["iterations"]
    assert code == EXIT_CODES[rows[-1]["status"]]
    assert [r["iteration"] for r in rows] == [1, 2]  # the untrained learner is falsified
    labelled = rows[1]["dataset_size"] - rows[0]["dataset_size"]
    assert labelled > 0  # every visited observation of the 3 rollouts, no grid filter
    # ...plus the solves of the mixture's expert half (beta = 0.5 at k = 2), counted too
    assert rows[1]["expert_solves"] > labelled


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--method", "breach"], "method must be one of"),
        (["--eps", "0"], "eps must be > 0"),
        (["--seed", "-1"], "seed must be >= 0"),
        (["--problem", "CartPole-v1"], "unknown problem 'CartPole-v1'"),
        (["--problem-kwargs", '{"dynamic": "x"}'], "unexpected keyword argument 'dynamic'"),
        (["--problem-kwargs", "[1]"], "needs a JSON object {...}, got '[1]'"),
        (["--problem-kwargs", "{bad"], "not valid JSON: Expecting property name"),
        (["--problem-kwargs", '{"dynamics": "x"}'], "unknown dynamics 'x'"),
        (["--scheduler", "local:0"], "'local:N' needs N >= 1 worker processes"),
        (["--hidden", "64,0"], "hidden needs one or more layer sizes >= 1"),
        (["--hidden", "small"], "needs layer sizes such as 64,64 or a preset (paper)"),
    ],
)
def test_bad_arguments_exit_2_with_a_message(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as stop:
        main([*args, "--output-dir", str(tmp_path)])
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    ("target", "error"),
    [
        ("configure", ValueError),
        ("configure", TypeError),
        ("check_problem", TypeError),
        ("Run.resume", ValueError),
    ],
)
def test_a_bug_while_setting_up_is_no_bad_argument(tmp_path, monkeypatch, target, error):
    """A ValueError or TypeError that is no InputError is a bug: it leaves the trainer with its
    traceback (exit 1), not as a bad argument (exit 2) that would send the user hunting."""
    from trainers import cegil_dagger

    def broken(*args: Any, **kwargs: Any) -> None:
        raise error("boom")

    owner, _, name = target.rpartition(".")
    monkeypatch.setattr(getattr(cegil_dagger, owner) if owner else cegil_dagger, name, broken)
    (tmp_path / "checkpoint.json").write_text("{}")  # for --resume: a checkpoint to go on from
    flags = ["--resume", str(tmp_path)] if owner else ["--output-dir", str(tmp_path / "runs")]
    with pytest.raises(error, match="boom"):
        main(flags)
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ("eps = 0.5\nepsilon = 2\n", "unknown setting 'epsilon'; did you mean 'eps'?"),
        ('budget = "24"\n', "budget = '24' must be int, got str"),
        ("epochs = 5.5\n", "epochs = 5.5 must be int, got float"),
        ('progress = "no"\n', "progress = 'no' must be bool, got str"),
        ("epochs = true\n", "epochs = True must be int, got bool"),
        ('eps = [0.5, "a"]\n', "eps = [0.5, 'a'] must be int or float or list"),
        ("eps = = 1\n", "not valid TOML"),
        ("hidden = [64, 6.5]\n", "hidden = [64, 6.5] must be str or list"),
        ("[fit]\nepoch = 3\n", "unknown setting 'fit.epoch'"),
        ("[workers]\nn-jobs = 1.5\n", "n_jobs = 1.5 must be int, got float"),
    ],
)
def test_toml_values_are_checked_before_any_work(tmp_path, capsys, toml, message):
    bad = tmp_path / "bad.toml"
    bad.write_text(toml)
    with pytest.raises(SystemExit) as stop:
        main(["--config", str(bad), "--output-dir", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and f"{bad}: " in err and message in err
    assert not (tmp_path / "runs").exists()


def test_toml_takes_the_flag_spelling(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text("k-max = 3\nstate_eps = 0.2\neps = [0.5, 0.5, 1, 0.4, 0.4, 0.2]\n"
                    "hidden = [64, 64]\n")  # fmt: skip
    from trainers.config import load_toml

    assert load_toml(good) == {
        "k_max": 3, "state_eps": 0.2, "eps": [0.5, 0.5, 1, 0.4, 0.4, 0.2], "hidden": [64, 64]
    }  # fmt: skip


def test_toml_sections_are_the_config_s_and_a_flag_wins_over_them(tmp_path):
    """``[warm_fit] lr`` is ``--warm-lr``: a section's table and the flat names read the same,
    and a flag overrides either."""
    good = tmp_path / "good.toml"
    good.write_text("k-max = 3\n[warm_fit]\nlr = 1e-4\nepochs = 20\n[workers]\nn-jobs = 1\n")
    from trainers.config import load_toml

    assert load_toml(good) == {"k_max": 3, "warm_lr": 1e-4, "warm_epochs": 20, "n_jobs": 1}
    config = config_from_flags(["--config", str(good), "--warm-lr", "5e-4"])
    assert (config.warm_fit.lr, config.warm_fit.epochs, config.fit.lr) == (5e-4, 20, 1e-3)
    assert (config.workers.n_jobs, config.k_max) == (1, 3)


def test_a_config_reads_back_from_its_sections_and_from_old_flat_reports():
    """report.json holds the sections (``dataclasses.asdict``); runs made before them hold
    flat names: both give the same Config, and its flat view has one name per flag."""
    config = Config.from_settings({"warm_lr": 1e-4, "validation": 5, "certificate": 0})
    assert Config.from_settings(dataclasses.asdict(config)) == config
    assert Config.from_settings(config.flat()) == config
    assert (config.warm_fit.lr, config.validation.starts, config.certificate.samples) == (
        1e-4, 5, 0
    )  # fmt: skip
    flags = {a.dest for a in _parser()._actions} - {"help", "config", "resume"}
    assert set(config.flat()) == flags
    with pytest.raises(ConfigurationError, match="warm_lr must be > 0"):
        Config.from_settings({"warm_fit": {"lr": 0}})


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux affinity")
def test_workers_and_threads_default_to_the_cores_the_process_may_use() -> None:
    """Not the machine's count: a process pinned to one core gets one worker and one thread
    (loky's count, which also reads a cgroup's CPU quota)."""
    code = (
        "import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}); "
        "from trainers.config import Config; w = Config().workers; "
        "print(w.n_jobs, w.torch_threads)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout  # fmt: skip
    assert out.split() == ["1", "1"]


def test_torch_s_openmp_threads_spin_briefly_unless_the_user_says_otherwise() -> None:
    """Set by importing trainers, before torch loads (libgomp reads it then)."""
    code = "import os, trainers, torch; print(os.environ['GOMP_SPINCOUNT'])"
    env = {k: v for k, v in os.environ.items() if k != "GOMP_SPINCOUNT"}
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           check=True, env=e).stdout.strip()
            for e in (env, {**env, "GOMP_SPINCOUNT": "5"})]  # fmt: skip
    assert runs == ["1000", "5"]


def test_help_groups_the_flags_by_section(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "warm_fit (TOML [warm_fit])" in out and "workers (TOML [workers])" in out
    group = out[out.index("warm_fit (TOML") : out.index("falsify (TOML")]
    assert "--warm-lr WARM_LR" in group and "--epochs EPOCHS" not in group


def test_summary_lines_and_evaluation(tiny_run, capsys):
    """evaluate's counts and exit code against episodes simulated apart from it: its 40
    uniform starts (documented: ``default_rng(HELD_OUT_SEED)``) and X0's 16 corners, each run
    under STLMonitor in gym.make."""
    directory, _ = tiny_run
    rows = json.loads((directory / "report.json").read_text())["iterations"]
    code = evaluate_main([str(directory), "--samples", "40", "--seed", str(HELD_OUT_SEED)])
    out = capsys.readouterr().out

    problem, policy = make_problem("FlyingRobot-v0"), load_policy(directory / "policy.pt")
    x0 = problem.x0
    uniform = np.random.default_rng(HELD_OUT_SEED).uniform(x0.low, x0.high, (40, x0.dim))
    corners = np.array(list(itertools.product(*[sorted({lo, hi}) for lo, hi in
                                                zip(x0.low, x0.high, strict=True)])))  # fmt: skip
    assert len(corners) == 16  # x1 and x2 are fixed
    rho = {name: np.array([monitored_episode(policy, problem, s).robustness() for s in starts])
           for name, starts in (("uniform", uniform), ("corners", corners))}  # fmt: skip
    violations = {name: int((r < 0).sum()) for name, r in rho.items()}
    assert f"certificate: {violations['uniform']} of 40 uniform starts of X0 violate" in out
    assert f"corners of X0: {violations['corners']} of 16 violate" in out
    worst = float(re.search(r"uniform starts: min robustness ([-+.\d]+)", out).group(1))
    assert worst == pytest.approx(rho["uniform"].min(), abs=1e-3)
    assert code == (0 if violations == {"uniform": 0, "corners": 0} else 1)
    assert rows[-1]["coverage_x0"] > 0 and rows[-1]["visited_cells"] > 0


def test_evaluate_rejects_a_directory_that_is_no_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        evaluate_main([str(tmp_path)])
    assert stop.value.code == 2 and "is not a finished run directory" in capsys.readouterr().err


def test_counter_example_samples_start_where_each_trace_leaves_the_data():
    grid = StateGrid(Box(np.full(6, -20.0), np.full(6, 20.0)), 0.5)
    covered = grid.cover(np.zeros((1, 6)))

    def trace(x1: list[float]) -> Trajectory:
        obs = np.zeros((len(x1), 8))
        obs[:, 0] = x1
        return Trajectory(np.zeros(1), np.zeros((1, 6)), obs, np.zeros((len(x1), 2)))

    worst, other = trace([0, 0, 5, 6, 7]), trace([0, 3, 0, 9])
    order = _departure_order(grid, make_problem("FlyingRobot-v0"), [worst, other], covered)[:, 0]
    uncovered = order[order != 0]
    # first departures of both traces (worst first), then the second ones, then the third
    np.testing.assert_array_equal(uncovered, [5, 3, 6, 9, 7])


def test_a_run_logged_to_a_file_has_lines_and_no_progress_bars(tmp_path: Path) -> None:
    """As CI, nohup and cluster jobs run it: bars only on a terminal, or with --progress."""
    logs = {}
    for flags in ([], ["--progress"]):
        log = tmp_path / f"log{len(flags)}.txt"
        with log.open("w") as fh:
            command = [sys.executable, "-m", "trainers.cegil_dagger", *QUICK_TRAINER_FLAGS,
                       "--output-dir", str(tmp_path / "runs"), *flags]  # fmt: skip
            code = subprocess.run(command, stdout=fh, stderr=subprocess.STDOUT).returncode
        assert code == EXIT_CODES[NEW_DATA]  # the tiny run stops at k_max = 2
        logs[bool(flags)] = log.read_bytes().decode()  # read_text would turn "\r" into "\n"
    quiet, bars = logs[False], logs[True]
    assert "\r" not in quiet and len(quiet) < 3000
    assert [line.split(" |")[0] for line in quiet.splitlines() if line.startswith("iter ")] == [
        "iter 1",
        "iter 2",
    ]
    assert "certificate: " in quiet and "(expert " in quiet
    assert "\r" in bars and len(bars) > len(quiet)


@pytest.mark.parametrize(
    ("policy", "message"),
    [("sac", "unknown policy 'sac'"), ("mypol:Missing", "policy 'mypol:Missing' cannot be loaded")],
)
def test_a_bad_policy_fails_before_any_expert_time(tmp_path, capsys, policy, message) -> None:
    with pytest.raises(SystemExit) as stop:
        main([*TINY_RUN, "--policy", policy, "--output-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and message in err and "'imitation', 'ppo', 'td3'" in err
    assert not tmp_path.exists() or list(tmp_path.iterdir()) == []  # no run directory left


def _trainer(flags: list[str]) -> subprocess.Popen:
    command = [sys.executable, "-m", "trainers.cegil_dagger", *flags]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_ctrl_c_exits_130_keeps_the_data_and_resume_completes(tmp_path: Path) -> None:
    """SIGINT (Ctrl-C) in iteration 2, in the expert's solves or the training after them: exit
    130, iteration 1 intact, no solve counted as failed, and --resume ends as an uninterrupted
    run does. The solver used to swallow the signal and count a failed solve instead."""
    flags = [*TINY_RUN, "--epochs", "300", "--patience", "300"]
    flags += ["--warm-epochs", "300", "--warm-patience", "300"]
    whole = tmp_path / "whole"
    assert main([*flags, "--output-dir", str(whole)]) == EXIT_CODES[NEW_DATA]
    (expected,) = whole.iterdir()

    process = _trainer([*flags, "--output-dir", str(tmp_path / "cut")])
    for line in process.stdout:
        if line.startswith("iter 1 "):
            break
    time.sleep(0.5)  # into iteration 2: falsification, then 4 expert traces, then training
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    assert process.returncode == EXIT_INTERRUPTED, err
    assert "iteration 1 is the last finished one" in err and "--resume" in err
    (cut,) = (tmp_path / "cut").iterdir()
    rows = json.loads((cut / "report.json").read_text())["iterations"]
    assert [r["iteration"] for r in rows] == [1] and rows[0]["expert_failures"] == 0

    assert main(["--resume", str(cut), "--no-progress"]) == EXIT_CODES[NEW_DATA]
    done = json.loads((cut / "report.json").read_text())["iterations"]
    want = json.loads((expected / "report.json").read_text())["iterations"]
    assert [r["status"] for r in done] == [r["status"] for r in want]
    assert sum(r["expert_failures"] for r in done) == 0
    np.testing.assert_array_equal(
        Dataset.load(cut / "dataset.npz").obs, Dataset.load(expected / "dataset.npz").obs
    )


def test_sigterm_stops_as_ctrl_c_does_and_takes_the_workers_along(tmp_path: Path) -> None:
    """SIGTERM (``kill``, ``timeout``, a batch system's limit) in iteration 2: exit 143,
    iteration 1 kept for --resume, and the expert's joblib workers end too. Python's default
    death by SIGTERM left them running, and the run unsaid."""
    process = _trainer([*TINY_RUN, "--n-jobs", "2", "--output-dir", str(tmp_path)])
    for line in process.stdout:
        if line.startswith("iter 1 "):
            break
    workers = psutil.Process(process.pid).children(recursive=True)
    assert workers, "the run's expert pool should have worker processes by now"
    time.sleep(0.5)  # into iteration 2
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert process.returncode == EXIT_TERMINATED, err
    assert "terminated (SIGTERM); iteration 1 is the last finished one" in err
    _, alive = psutil.wait_procs(workers, timeout=30)
    assert alive == [], f"workers left running: {alive}"
    (run,) = tmp_path.iterdir()
    rows = json.loads((run / "report.json").read_text())["iterations"]
    assert [r["iteration"] for r in rows] == [1]


def test_ctrl_c_before_the_first_iteration_leaves_nothing_to_resume(tmp_path: Path) -> None:
    # A finer epsilon-net than the tiny run's (~200 expert traces, not 12): on a fast host the
    # tiny run's first iteration ended within the second this test waits.
    process = _trainer([*TINY_RUN, "--eps", "0.6", "--output-dir", str(tmp_path)])
    for line in process.stdout:
        if line.startswith("run directory: "):
            break
    time.sleep(1.0)  # in the epsilon-net's expert traces
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=60)
    assert process.returncode == EXIT_INTERRUPTED, err
    assert "nothing was saved" in err and list(tmp_path.iterdir()) == []
    run = tmp_path / "FlyingRobot-v0__cegil__0__0"
    run.mkdir()
    with pytest.raises(SystemExit) as stop:
        main(["--resume", str(run)])
    assert stop.value.code == 2


class _SignalsWhenCollected:
    """An object whose finalizer sends this process SIGINT: Python prints the KeyboardInterrupt
    raised there as "Exception ignored in" and drops it (measured in CI: tqdm's ``__del__``)."""

    def __del__(self) -> None:
        os.kill(os.getpid(), signal.SIGINT)


def test_a_ctrl_c_that_a_finalizer_swallows_still_stops_the_run(tmp_path, capsys, monkeypatch):
    """Ctrl-C landing in a finalizer during iteration 2's training: exit 130 with iteration 1
    kept, not a run that goes on to k_max as if nothing had happened."""
    trainings = itertools.count(1)

    def fit_policy(*args: object, **kwargs: object) -> object:
        if next(trainings) == 2:
            _SignalsWhenCollected()  # collected at once, its interrupt swallowed
        return real_fit_policy(*args, **kwargs)

    monkeypatch.setattr("trainers.helpers.fit_policy", fit_policy)
    swallowed: list[Any] = []
    monkeypatch.setattr(sys, "unraisablehook", swallowed.append)
    assert main([*TINY_RUN, "--output-dir", str(tmp_path)]) == EXIT_INTERRUPTED
    assert [s.exc_type for s in swallowed] == [KeyboardInterrupt]
    assert "iteration 1 is the last finished one" in capsys.readouterr().err
    rows = json.loads((run_dir(tmp_path) / "report.json").read_text())["iterations"]
    assert [r["iteration"] for r in rows] == [1]
    try:
        Run.resume(run_dir(tmp_path), {}).save()
    except KeyboardInterrupt:
        pytest.fail("the stop outlived its run: a later run in this process was stopped too")


def _ended(tiny_run: tuple[Path, int], tmp_path: Path, status: str) -> Path:
    """A copy of the tiny run whose last iteration ended the loop with ``status`` (and, for
    "No counter-example found.", whose certificate found nothing: else the loop goes on)."""
    directory = Path(shutil.copytree(tiny_run[0], tmp_path / "ended"))
    run = Run.resume(directory, {})
    run.state.history[-1].status = status
    if status == NO_COUNTER_EXAMPLE:
        clean = dataclasses.replace(run.state.certificate, violations=0, violating_starts=[])
        run.state.certificate, run.state.looks = clean, [clean]
    run.save()
    return directory


def _not_called(*args: object, **kwargs: object) -> None:
    raise AssertionError("a run with nothing to continue was reported again")


@pytest.mark.parametrize("status", [NO_COUNTER_EXAMPLE, NO_NEW_DATA])
def test_resuming_a_run_that_ended_says_there_is_nothing_to_continue(
    tiny_run, tmp_path, capsys, monkeypatch, status
) -> None:
    directory = _ended(tiny_run, tmp_path, status)
    checkpoint = (directory / "checkpoint.json").read_text()
    monkeypatch.setattr("trainers.cegil_dagger.report", _not_called)
    assert main(["--resume", str(directory), "--k-max", "12", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert f'the run already ended at iteration 2 with "{status}": there is nothing to ' in out
    assert (directory / "checkpoint.json").read_text() == checkpoint


@pytest.mark.parametrize(
    "interrupt",
    [
        KeyboardInterrupt(),
        SystemError("CasADi's callback"),
        RuntimeError("Error calling __set_name__ on 'Field' instance"),
    ],
    ids=["KeyboardInterrupt", "SystemError", "RuntimeError"],
)
def test_ctrl_c_in_the_report_exits_130_and_says_the_run_is_saved(
    tiny_run, tmp_path, capsys, monkeypatch, interrupt
) -> None:
    """The loop and the certificate are done: say so, and how to write the report."""
    directory = Path(shutil.copytree(tiny_run[0], tmp_path / "run"))
    checkpoint = (directory / "checkpoint.json").read_text()

    def report(*args: object, **kwargs: object) -> None:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as e:
            raise interrupt from e

    monkeypatch.setattr("trainers.cegil_dagger.report", report)
    assert main(["--resume", str(directory), "--no-progress"]) == EXIT_INTERRUPTED
    err = capsys.readouterr().err
    assert "interrupted in the report; the run ended at iteration 2 with " in err
    assert f"python -m trainers.report {directory}" in err and "--resume" not in err
    assert (directory / "checkpoint.json").read_text() == checkpoint
    assert Run.resume(directory, {}).state.iteration == 2


def test_ctrl_c_in_the_tear_down_after_the_last_line_is_ignored(tiny_run, tmp_path) -> None:
    """A SIGINT as the interpreter exits (measured: in torch's exit handlers) after the run."""
    directory = _ended(tiny_run, tmp_path, NO_COUNTER_EXAMPLE)
    script = (
        "import atexit, os, runpy, signal, sys, trainers.run\n"
        "atexit.register(os.kill, os.getpid(), signal.SIGINT)  # before torch's exit handlers\n"
        f"sys.argv = ['cegil_dagger', '--resume', {str(directory)!r}]\n"
        "runpy.run_module('trainers.cegil_dagger', run_name='__main__')\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0 and "KeyboardInterrupt" not in done.stderr, done.stderr


def test_the_flying_robot_replays_more_counter_examples_than_the_generic_default():
    # Its falsifier finds hundreds of violating traces an iteration (flying_robot.problem.SETTINGS);
    # a flag still overrides the problem's setting, and other plants keep Config's default.
    assert configure({})[0].neigh_budget == 256
    assert configure({"neigh_budget": 32})[0].neigh_budget == 32
    assert configure({"problem": "AdaptiveCruise-v0"})[0].neigh_budget == Config().neigh_budget
