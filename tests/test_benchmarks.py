"""Smoke tests of the benchmarks' ``--quick`` modes, so that their code cannot rot."""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from types import ModuleType

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch import nn

import cegil_gym  # noqa: F401  (registers the env)
from benchmarks import (
    bench_acc,
    bench_contention,
    bench_controller,
    bench_env,
    bench_expert,
    bench_falsify,
    bench_growth,
    bench_imitation,
    bench_inference,
    bench_landscape,
    bench_learning,
    bench_main_job,
    bench_network_size,
    bench_quadrotor,
    bench_seeds,
    bench_stl,
    bench_verify,
    common,
    work,
)
from benchmarks.common import BENCHMARKS_MD, QUICK_TRAINER_FLAGS, layers_label, learner_layers
from cegil_gym.problems import make_problem
from cegil_gym.quadrotor.peers import quadrotor_peer
from cegil_gym.rollout import Policy, RolloutOptions, rollout
from trainers.cegil_dagger import _parser as trainer_parser
from trainers.cegil_dagger import config_from_flags
from trainers.certificate import uniform_starts
from trainers.config import Config
from trainers.falsify import corners, from_unit
from trainers.policies import fit_policy, load_policy, make_policy, save_policy


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained one-layer imitation network, saved."""
    env = gym.make("FlyingRobot-v0")
    with torch.random.fork_rng():
        torch.manual_seed(0)
        policy = make_policy("imitation", env.observation_space, env.action_space, net_arch=[16])
    path = tmp_path_factory.mktemp("policy") / "tiny.pt"
    save_policy(policy, path)
    return path


def test_a_section_names_the_commit_that_measured_it(tmp_path: Path, monkeypatch) -> None:
    """So that a section's figures can be rebuilt at that commit; BENCHMARKS.md's own edits
    (the benchmarks write it) do not count as changes, any other file's do."""

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(tmp_path), *args], check=True,
                              capture_output=True, text=True).stdout.strip()  # fmt: skip

    git("init", "-q")
    (tmp_path / "BENCHMARKS.md").write_text("# Benchmarks\n")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "first")
    monkeypatch.setattr(common, "BENCHMARKS_MD", tmp_path / "BENCHMARKS.md")
    head = git("rev-parse", "--short", "HEAD")
    common.write_section("A", "body", "python -m benchmarks.a")
    assert f"at commit {head} on " in (tmp_path / "BENCHMARKS.md").read_text()
    assert common.commit() == head
    (tmp_path / "code.py").write_text("x = 2\n")
    assert common.commit() == f"{head} + changes"


@pytest.mark.parametrize(
    ("bench", "row"),
    [
        # The untrained network violates from every start: the first corner falsifies.
        (bench_falsify, f"| {bench_falsify.CORNER_ROW} | 1 | 1.00 | 1/1 | 1.0 | 1.0 |"),
        (bench_controller, "| learner, NumPy"),
    ],
)
def test_quick_mode_runs_without_writing(
    bench: ModuleType, row: str, tiny_policy: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = BENCHMARKS_MD.read_text() if BENCHMARKS_MD.exists() else None
    bench.main(["--quick", "--policy", str(tiny_policy)])
    assert row in capsys.readouterr().out
    assert (BENCHMARKS_MD.read_text() if BENCHMARKS_MD.exists() else None) == before


def test_env_quick_mode_tables_both_envs(capsys: pytest.CaptureFixture[str]) -> None:
    """The single env and the vector twin at N = 1,024 and 8,192 (~3 s)."""
    before = BENCHMARKS_MD.read_text()
    bench_env.main(["--quick"])
    lines = capsys.readouterr().out.splitlines()
    rows = [[c.strip() for c in line.split("|")[1:-1]] for line in lines[2:]]
    assert [(name, n, target) for name, n, _, target, _ in rows] == [
        ("single env, gymnasium.make", "1", "10,000"),
        ("vector env", "1024", "500,000"),
        ("vector env", "8192", "500,000"),
    ]
    rates = [float(rate.replace(",", "")) for _, _, rate, _, _ in rows]
    # Rates only > 0: which is faster is the benchmark's to say (a niced CI run beside other
    # jobs once timed the vector env below the single one).
    assert rows[0][4] == "1.0x" and min(rates) > 0
    assert BENCHMARKS_MD.read_text() == before


@pytest.mark.parametrize("hidden", [None, "stlrom", "rtamt"])
def test_stl_quick_mode_skips_a_missing_peer_with_its_install_hint(
    hidden: str | None, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A peer that does not import (made so by a None in sys.modules) loses its columns and
    is named with its install command; an installed one agrees with ours exactly on Phi."""
    installed = {p for p in bench_stl.PEERS if importlib.util.find_spec(p) and p != hidden}
    if hidden is not None:
        monkeypatch.setitem(sys.modules, hidden, None)
    before = BENCHMARKS_MD.read_text()
    bench_stl.main(["--quick"])
    out, err = capsys.readouterr()
    (row,) = [line for line in out.splitlines() if line.startswith("| (a) Phi(p_bar), 20 x")]
    cells = [c.strip() for c in row.split("|")[3:7]]  # rtamt, stlrom, rtamt / ours, stlrom / ours
    columns = {"rtamt": (cells[0], cells[2]), "stlrom": (cells[1], cells[3])}
    for peer, hint in bench_stl.PEERS.items():
        seconds, ratio = columns[peer]
        skipped = f"{peer} is not installed, its columns are skipped: install it with {hint}"
        if peer in installed:
            assert seconds.endswith(" us") and ratio.endswith("x") and skipped not in err
            assert f"(a) {peer} 0.0e+00" in out  # ours and the peer agree on Phi
        else:
            assert seconds == ratio == "-" and skipped in err
            assert f"{peer} (install it with `{hint}`)" in out
    assert BENCHMARKS_MD.read_text() == before


def test_falsify_text_says_psy_taliro_was_skipped_when_it_is(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Without psy-taliro the section must not describe how psy-taliro was driven."""
    if bench_falsify.psy_taliro_installed():
        assert "psy-taliro 3.x optimizers drive our simulator" in bench_falsify.peers_text()
        assert "psy-taliro DualAnnealing" in bench_falsify.tools()
    monkeypatch.setitem(sys.modules, "staliro", None)
    assert not bench_falsify.psy_taliro_installed()
    assert bench_falsify.peers_text().startswith(bench_falsify.PSY_TALIRO_MISSING)
    assert not [name for name in bench_falsify.tools() if "psy-taliro" in name]


class Coast:
    """No thrust: from every start of X0 the robot drifts off and violates Phi(p_bar)."""

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.zeros((*obs.shape[:-1], 2), np.float32), state


class Recording:
    """A policy that keeps every observation it is asked about, around a real one."""

    def __init__(self, policy: Policy) -> None:
        self.policy, self.observations = policy, []

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        self.observations.append(np.array(obs))
        return self.policy.predict(obs, state, episode_start, deterministic)


def test_psy_taliro_adapter_drives_our_closed_loop() -> None:
    """psy-taliro's optimizers as bench_falsify runs them (the bench extra; ~3 s): their
    samples are starts in X0, their costs our rho from them, and a counter-example ends the
    search."""
    pytest.importorskip("staliro", reason="psy-taliro is in the bench extra")
    problem = make_problem("FlyingRobot-v0")
    expert = Recording(problem.make_expert())
    search = bench_falsify.psy_taliro("UniformRandom")(expert, problem, 3, 0, True)
    costs = search.robustness
    states, previous = problem.split(np.concatenate(expert.observations))
    starts = states[(previous == 0).all(axis=1)]  # the NMPC's u_{-1} is 0 only at a start
    assert len(costs) == len(starts) == len({tuple(s) for s in starts}) == 3
    assert problem.x0.contains(starts).all()
    np.testing.assert_array_equal(search.starts, starts)
    fresh = problem.make_expert()
    expected = [
        rollout(fresh, problem, s[None], RolloutOptions(robustness=True))[0].robustness
        for s in starts
    ]
    np.testing.assert_allclose(costs, expected, rtol=0, atol=1e-9)
    assert (costs > 0).all()  # the expert satisfies Phi: the whole budget is spent

    assert len(bench_falsify.psy_taliro("UniformRandom")(Coast(), problem, 5, 0, True).starts) == 1
    for name in ("UniformRandom", "DualAnnealing"):
        trials = bench_falsify.run_trials(bench_falsify.psy_taliro(name), Coast(), problem, 5, 2)
        np.testing.assert_array_equal(trials.first, [1, 1])  # the first simulation falsifies


class HeadingPD:
    """Turn the thrusters along a PD law's acceleration towards the origin (or against it,
    whichever heading is nearer) and thrust its share along the heading: a cheap controller
    that satisfies Phi(p_bar) from the first three corners of X0 and not from the fourth."""

    KP, KD, K_HEADING, K_RATE = 0.2, 1.0, 1.0, 0.5

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        position, theta, velocity, rate = obs[:, :2], obs[:, 2], obs[:, 3:5], obs[:, 5]
        wanted = -self.KP * position - self.KD * velocity
        heading = np.arctan2(wanted[:, 1], wanted[:, 0])
        error = (heading - theta + np.pi / 2) % np.pi - np.pi / 2  # to the nearer of +-wanted
        total = wanted[:, 0] * np.cos(theta) + wanted[:, 1] * np.sin(theta)
        turn = (self.K_HEADING * error - self.K_RATE * rate) / 0.2  # thetaddot = 0.2 (u1 - u2)
        thrust = np.stack([total + turn, total - turn], axis=-1) / 2
        return np.clip(thrust / 3, -1, 1).astype(np.float32), state  # the action is thrust / 3


def test_corner_row_is_the_first_violating_corner() -> None:
    """The corner row's sims: the position of the first violating corner of X0 in
    trainers.falsify's corner order, from rollouts of our own."""
    problem = make_problem("FlyingRobot-v0")
    starts = from_unit(problem.x0, corners(int((~problem.x0.fixed).sum())))
    traces = rollout(HeadingPD(), problem, starts, RolloutOptions(robustness=True))
    violating = np.flatnonzero([t.robustness < 0 for t in traces])
    assert violating.size and violating[0] > 0  # not the first corner: the order counts
    trials = bench_falsify.corner_phase(HeadingPD(), problem)
    np.testing.assert_array_equal(trials.first, [violating[0] + 1])


def test_a_corner_row_without_a_violating_corner_counts_no_simulations() -> None:
    """No corner violates: the row says "-", not its cap (the 16 corners) as sims to a first
    counter-example that it never found."""
    problem = make_problem("FlyingRobot-v0")
    uniform = bench_falsify.Trials(np.array([5, 0]), 2000, np.zeros(2))
    corner = bench_falsify.Trials(np.array([0]), 16, np.zeros(1))
    results = {bench_falsify.BASELINE: uniform, bench_falsify.CORNER_ROW: corner}
    lines = bench_falsify.table(results, problem, 2000).splitlines()
    assert lines[3].startswith(
        f"| {bench_falsify.CORNER_ROW} | 1 | 0.00 | 0/1 | - | - | - | - | - |"
    )
    assert lines[2].startswith(
        f"| {bench_falsify.BASELINE} | 2 | 0.50 | - | 1002.5 | 1002.5 | 1.00x |"
    )


def test_from_corners_counts_first_counter_examples_within_the_corners() -> None:
    problem = make_problem("FlyingRobot-v0")
    n = bench_falsify.corner_count(problem)
    assert n == 16  # theta, x1dot, x2dot, thetadot are free
    first = np.array([0, 1, n, n + 1])
    trials = bench_falsify.Trials(first, 100, np.zeros(4))
    assert bench_falsify.from_corners(trials, problem) == 2
    np.testing.assert_array_equal(trials.sims, [100, 1, n, n + 1])
    assert trials.fr_at(n) == 0.5 and trials.fr_at(100) == 0.75


def test_default_loops_are_seeded_trainer_commands_named_in_the_docstring() -> None:
    """Each default closed loop is built by valid trainer flags that give its seed, and the
    module docstring names that command."""
    assert set(bench_falsify.LOOPS) == {
        "early_learner",
        "iteration_3",
        "iteration_5",
        "iteration_6",
        "acc_iteration_1",
    }
    for name, flags in bench_falsify.LOOPS.items():
        settings = vars(trainer_parser().parse_args(flags))  # flags not given stay unset
        command = bench_falsify.trainer_command(flags)
        assert f" --seed {settings['seed']}" in command, name
        assert f"``{command}``" in bench_falsify.__doc__, name


def test_a_failed_loop_build_keeps_no_network(tmp_path: Path) -> None:
    """The trainer refuses ``--epochs 0`` (exit 2): an error, and nothing in the directory."""
    with pytest.raises(RuntimeError, match="exited 2"):
        bench_falsify.build_loop("bad", ["--epochs", "0"], tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_falsify_quick_mode_builds_the_quick_run_in_a_temporary_directory(
    tiny_run: tuple[Path, int],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Without --policy the quick mode trains only the quick run (~15 s), in a temporary
    directory that is gone afterwards, not in benchmarks/.cache; the network it falsifies is
    the shared tiny run's, byte for byte (same flags, same seed), and its text names the
    command."""
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    loaded = []

    def recording_load(path: Path) -> Policy:
        loaded.append(Path(path).read_bytes())
        return load_policy(path)

    monkeypatch.setattr(bench_falsify, "load_policy", recording_load)
    cache = bench_falsify.CACHE
    cached = sorted(cache.iterdir()) if cache.exists() else None
    before = BENCHMARKS_MD.read_text()
    bench_falsify.main(["--quick"])
    out = capsys.readouterr().out
    command = bench_falsify.trainer_command(bench_falsify.QUICK_LOOPS["quick_run"])
    assert f"Closed loop `quick_run` (FlyingRobot-v0), the last network of `{command}`: " in out
    assert f"| {bench_falsify.CORNER_ROW} | 1 | " in out
    assert loaded == [(tiny_run[0] / "policy.pt").read_bytes()]
    assert list(scratch.iterdir()) == []
    assert (sorted(cache.iterdir()) if cache.exists() else None) == cached
    assert BENCHMARKS_MD.read_text() == before


def test_main_job_quick_mode_keeps_and_judges_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The trainer as a user runs it, tiny flags (~15 s), then trainers.evaluate on its policy."""
    before = BENCHMARKS_MD.read_text()
    bench_main_job.main(["--quick", "--output-dir", str(tmp_path)])
    out = capsys.readouterr().out
    assert "| this machine, quick flags | 2 |" in out
    assert "of 64 uniform starts of X0 violate" in out and "corners of X0: " in out
    assert "paper / ours" not in out  # a tiny run's wall time beside the paper's says nothing
    (run_dir,) = tmp_path.iterdir()
    # The phase split adds up to the wall time, and the redirected log has no progress bars.
    rows = [line.split(" | ") for line in out.splitlines() if line.startswith("| ")]
    phases = {r[0][2:]: float(r[1]) for r in rows if len(r) == 3 and r[1] not in ("s", "---:")}
    assert {"expert", "training", "falsification", "start-up and the end"} <= set(phases)
    report = json.loads((run_dir / "report.json").read_text())["iterations"]
    iterations = sum(r["wall_time"] for r in report)
    assert sum(phases.values()) - phases["start-up and the end"] == pytest.approx(
        iterations, abs=len(phases)
    )
    quick = next(r for r in rows if "quick flags" in r[0])
    assert 0 < float(quick[6].removesuffix(" kB")) < 5
    assert quick[7] == "0 |"  # stdout and stderr: no warning in the log
    joblib_and_gymnasium = "p.py:7: UserWarning: A worker\n  warnings.warn(\nWARN: obs"
    assert bench_main_job.warning_lines(joblib_and_gymnasium) == 2
    assert (run_dir / "policy.pt").exists() and (run_dir / "report.json").exists()
    assert BENCHMARKS_MD.read_text() == before


@pytest.mark.slow  # ~85 s on a fresh machine, the most of any test; the ladder's own tests
# (tests/test_expert.py) stay in the default suite
def test_expert_quick_mode_tables_the_failure_rate(capsys: pytest.CaptureFixture[str]) -> None:
    """Solve times, then cold solves at two tiny learners' states and in a box, without and
    with the ladder, by IPOPT too, and each candidate rung (~50 s; a machine without the JIT
    libraries cached first compiles them, ~20-40 s each)."""
    before = BENCHMARKS_MD.read_text()
    bench_expert.main(["--quick"])
    out = capsys.readouterr().out
    assert "| states | solves | expert | failures | retried, rescued by " in out
    lines = out.splitlines()
    for states in ("early learner", "final learner", "box around the origin and X0", "all"):
        for expert in ("fatrop, no ladder", "fatrop, ladder", "ipopt, ladder"):
            assert any(line.startswith(f"| {states} | ") and f" | {expert} | " in line
                       for line in lines), (states, expert)  # fmt: skip
    assert "| states | solves | same action as IPOPT's (max abs difference <= 1e-4) " in out
    assert any(
        line.startswith("| accept after 4 (in the default ladder) | cold |") for line in lines
    )
    assert BENCHMARKS_MD.read_text() == before


def test_expert_margin_quick_mode_solves_the_inflated_corners_and_faces(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``--margin-only --quick``: 40 cold solves on the training margin (~10 s), one table row,
    nothing written; its states start with all 16 corners of X0 inflated by the problem's
    margin, and every one lies on a face of that box, at a reset's zero previous action."""
    problem = make_problem("FlyingRobot-v0")
    margin = bench_seeds.default_margin(problem)
    inflated = problem.with_margin(margin).x0
    free = ~inflated.fixed
    states, previous = problem.split(bench_expert.margin_states(40, margin))
    assert states.shape == (40, 6) and (previous == 0).all()
    assert inflated.contains(states).all() and not problem.x0.contains(states).any()
    assert (states[:, ~free] == inflated.low[~free]).all()  # x1 = x2 = 3.8
    at_end = (states[:, free] == inflated.low[free]) | (states[:, free] == inflated.high[free])
    assert (at_end.sum(axis=1) >= 1).all()  # on a face
    assert at_end[:16].all() and len({tuple(s) for s in states[:16]}) == 16  # the 16 corners
    assert (at_end[16:].sum(axis=1) == 1).all()  # the rest inside their face
    with pytest.raises(ValueError, match="16 corners"):
        bench_expert.margin_states(15, margin)

    before = BENCHMARKS_MD.read_text()
    bench_expert.main(["--margin-only", "--quick"])
    out = capsys.readouterr().out
    lines = out.splitlines()
    header = lines.index(bench_expert.SOLVES_HEADER[0])  # the body's table, after the progress
    assert lines[header + 1] == bench_expert.SOLVES_HEADER[1]
    row = lines[header + 2]
    assert row.startswith("| faces and corners of the inflated X0 | ") and row in lines[:header]
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells[1] == "40" and cells[2].endswith(", ladder") and len(cells) == 8
    failures = int(cells[3].split()[0])
    assert f"({failures} of 40 failed)" in out and "all 16 corners" in out
    assert f"inflated by {margin:g} of each free side" in out and "Load average" in out
    assert BENCHMARKS_MD.read_text() == before


def test_expert_margin_quick_mode_on_the_quadrotor(capsys: pytest.CaptureFixture[str]) -> None:
    """``--margin-only --quick --problem QuadRotor-v0``: X0's 64 corners and 16 face states
    solved cold, then the warm solves of two closed loops (~15 s), nothing written; the
    command that the section would name keeps the problem."""
    before = BENCHMARKS_MD.read_text()
    bench_expert.main(["--margin-only", "--quick", "--problem", "QuadRotor-v0", "--margin", "0"])
    out = capsys.readouterr().out
    assert "all 64 corners of its 6 free coordinates (x1, x2, x3, x4, x5, x6)" in out
    assert "of 80 failed)" in out and 'QuadRotorMPC(on_failure="flag")' in out
    assert "Warm solves of the trainer's expert (ipopt, " in out and " ms per step " in out
    assert BENCHMARKS_MD.read_text() == before
    args = argparse.Namespace(margin_only=True, problem="QuadRotor-v0", margin=0.0, states=None)
    assert bench_expert.margin_command(args, 0.05) == (
        "python -m benchmarks.bench_expert --margin-only --problem QuadRotor-v0 --margin 0"
    )


def test_seeds_quick_mode_judges_each_run_afresh(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = BENCHMARKS_MD.read_text()
    bench_seeds.main(["--quick", "--seeds", "0", "--output-dir", str(tmp_path)])
    out = capsys.readouterr().out
    (run,) = tmp_path.iterdir()
    assert (run / f"fresh_{bench_seeds.FRESH_SEED}_64.json").exists()  # kept: judged once
    assert (run / f"shell_{bench_seeds.SHELL_SEED}_0.05_64.json").exists()
    assert "64 fresh starts (min rho)" in out and "seeds ended" in out
    assert "violations, 64 starts of the shell (min rho)" in out
    assert "| seed | iterations | expert solves | sample-epochs |" in out
    bench_seeds.main(["--quick", "--seeds", "0", "--output-dir", str(tmp_path)])
    assert len(list(tmp_path.iterdir())) == 1  # a finished run is judged, not run again
    again = capsys.readouterr().out
    # Seed 0's lines: as it is judged, in the table, in the work table.
    assert sum(line.startswith("| 0 | ") for line in again.splitlines()) == 3
    # One wall-time definition: a finished run's row, wall included, is the row it had when run.
    rows = [line for line in out.splitlines() if line.startswith("| 0 | ")]
    assert len(rows) == 3 and rows == [
        line for line in again.splitlines() if line.startswith("| 0 | ")
    ]
    # A lever's runs, in the same folder: the defaults' run is not taken for one of them.
    lever = ["--trainer-flags", "--neigh-budget 8", "--baseline", str(tmp_path)]
    bench_seeds.main(["--quick", "--seeds", "0", "--output-dir", str(tmp_path), *lever])
    assert len(list(tmp_path.iterdir())) == 2
    compared = capsys.readouterr().out
    assert "| seed | iterations, baseline / these |" in compared
    assert "violations of the 64 fresh starts, baseline / these" in compared
    assert "violations of the 64 starts of the shell, baseline / these" in compared
    assert "Goal (issue 45): 0 violations in these runs' 64 fresh starts of X0" in compared
    assert any(line.startswith("| all | - | ") for line in compared.splitlines())
    # A baseline seed missing there is run with the baseline's flags, then compared.
    bench_seeds.main(["--quick", "--seeds", "1", "--output-dir", str(tmp_path), *lever])
    assert len(list(tmp_path.glob("*__cegil__1__*"))) == 2
    assert bench_seeds.finished_run(tmp_path, 1, QUICK_TRAINER_FLAGS) is not None
    assert BENCHMARKS_MD.read_text() == before


def test_shell_starts_lie_between_x0_and_its_margin() -> None:
    problem = make_problem("FlyingRobot-v0")
    starts = common.shell_starts(problem, 0.05, 5000, seed=3)
    assert starts.shape == (5000, 6)
    assert problem.with_margin(0.05).x0.contains(starts).all()
    assert not problem.x0.contains(starts).any()
    again = common.shell_starts(problem, 0.05, 5000, seed=3)
    np.testing.assert_array_equal(starts, again)  # the same starts for every arm


def _finished_run(tmp_path: Path, config: dict[str, object]) -> Path:
    """A run directory of seed 0 with a certificate, its report.json holding ``config``."""
    run = tmp_path / "FlyingRobot-v0__cegil__0__1"
    run.mkdir()
    (run / "report.json").write_text(
        json.dumps({"config": config, "certificate": {"samples": 1000}})
    )
    return run


def _config_without(name: str) -> dict[str, object]:
    """The default config of seed 0, as a run made before setting ``name`` existed wrote it
    (flat: runs before the config's sections)."""
    config = config_from_flags(["--seed", "0"]).flat()
    del config[name]
    return config


def test_a_run_is_found_by_its_sections_and_by_its_old_flat_config(tmp_path: Path) -> None:
    config = config_from_flags(["--seed", "0"])
    run = _finished_run(tmp_path, dataclasses.asdict(config))
    assert bench_seeds.finished_run(tmp_path, 0) == run
    assert bench_seeds.finished_run(tmp_path, 0, ["--warm-lr", "1e-4"]) is None
    (run / "report.json").write_text(
        json.dumps({"config": config.flat(), "certificate": {"samples": 1000}})
    )
    assert bench_seeds.finished_run(tmp_path, 0) == run


def test_a_run_of_other_or_older_settings_is_not_taken_for_a_seed(tmp_path: Path) -> None:
    # a run made before the problem API
    _finished_run(tmp_path, {"env_id": "FlyingRobot-v0", "seed": 0})
    assert bench_seeds.finished_run(tmp_path, 0) is None


def test_a_run_made_before_a_setting_existed_ran_at_its_default(tmp_path: Path) -> None:
    run = _finished_run(tmp_path, _config_without("warm_schedule"))
    assert bench_seeds.finished_run(tmp_path, 0) == run
    assert bench_seeds.finished_run(tmp_path, 0, ["--warm-schedule", "cosine"]) is None


def test_a_run_made_before_the_final_search_had_none(tmp_path: Path) -> None:
    """A setting whose default changed what the code does (the final search) is read at the
    value that did what the code did before it existed: none."""
    run = _finished_run(tmp_path, _config_without("final_search"))
    assert bench_seeds.finished_run(tmp_path, 0) is None
    assert bench_seeds.finished_run(tmp_path, 0, ["--final-search", "0"]) == run


def test_seeds_count_the_iterations_the_falsifier_missed() -> None:
    rows = [
        {"validation_violations": None},  # the falsifier found them: no validation
        {"validation_violations": 5, "final_search_counter_examples": None},
        {"validation_violations": 0, "final_search_counter_examples": 3},
        {"validation_violations": 0, "final_search_counter_examples": 0,
         "final_search_simulations": 20_000, "final_search_min_robustness": 0.25},
    ]  # fmt: skip
    assert bench_seeds.missed_by_the_falsifier(rows) == {"validation": 1, "final search": 1}
    assert bench_seeds.final_search(rows) == "0 of 20,000 (+0.250)"
    assert bench_seeds.final_search(rows[:1]) == "-"


def _iteration(epochs: int | None, **phases: float) -> dict[str, object]:
    """A report.json iteration of 100 samples, 10 solves, 20 simulations, 30 validation starts."""
    return {"epochs": epochs, "dataset_size": 100, "expert_solves": 10, "simulations": 20,
            "validation_samples": 30, "phases": phases}  # fmt: skip


def test_work_counts_the_sample_epochs_that_fit_policy_trains() -> None:
    env = gym.make("FlyingRobot-v0")
    policy = make_policy("imitation", env.observation_space, env.action_space, net_arch=[8])
    obs = np.zeros((100, env.observation_space.shape[0]), dtype=np.float32)
    fit = fit_policy(policy, (obs, np.zeros((100, 2))), epochs=3, patience=10)
    assert fit.epochs_run == 3
    row = {**_iteration(3), "train_samples": len(fit.train_index)}
    assert work.iteration_work(row)["training"] == 3 * len(fit.train_index)
    # A report made before it held train_samples: its split held out exactly 10 of 100.
    assert work.iteration_work(_iteration(3))["training"] == 3 * 90
    assert work.iteration_work(_iteration(None)) == {
        "expert": 10, "training": 0, "validation": 30, "falsification": 20,
        "final search": 0, "judging": 0,
    }  # fmt: skip
    searched = {**_iteration(None), "final_search_simulations": 40}
    assert work.iteration_work(searched)["final search"] == 40


def test_unit_costs_price_the_runs_at_their_own_seconds() -> None:
    one = [_iteration(2, expert=1.0, training=0.9, judging=0.5), _iteration(None, validation=3.0)]
    two = [_iteration(4, expert=3.0, training=2.7, falsification=4.0, judging=1.5)]
    costs = work.unit_costs([one, two])
    assert costs["expert"] == pytest.approx(4.0 / 30) and costs["judging"] == pytest.approx(1.0)
    assert costs["training"] == pytest.approx(3.6 / (6 * 90))
    # Priced together, the runs cost what their phases took.
    modelled = sum(work.modelled_seconds(work.run_work(run), costs) for run in (one, two))
    assert modelled == pytest.approx(1.0 + 0.9 + 0.5 + 3.0 + 3.0 + 2.7 + 4.0 + 1.5)
    nothing = work.unit_costs([[_iteration(1, expert=2.0)]])
    assert nothing["validation"] == 0.0 and "validation" not in work.describe_costs(nothing)
    assert "133.33 ms per expert solve, 6.67 ms per sample-epoch" in work.describe_costs(costs)


def test_learning_quick_mode_judges_at_equal_cost_and_leaves_no_runs(
    tiny_run: tuple[Path, int],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Behaviour cloning and DAgger trained at the shared tiny CEGIL run's expert cost (~25 s),
    in a temporary folder that is gone afterwards: no runs/bench_learning/tmp* in the working
    directory, nothing left in the temporary directory."""
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    monkeypatch.chdir(tmp_path)
    before = BENCHMARKS_MD.read_text()
    bench_learning.main(["--quick", "--cegil-run", str(tiny_run[0])])
    rows = {line.split(" | ")[0][2:]: line.split(" | ") for line in
            capsys.readouterr().out.splitlines() if line.startswith("| ")}  # fmt: skip
    report = json.loads((tiny_run[0] / "report.json").read_text())
    budget = sum(r["expert_solves"] for r in report["iterations"])
    solves = {name: int(rows[name][2].replace(",", "")) for name in
              ("CEGIL", "behaviour cloning", "DAgger")}  # fmt: skip
    assert solves["CEGIL"] == budget
    assert solves["behaviour cloning"] >= budget and solves["DAgger"] >= budget
    for name in solves:  # the ratio column: its solves over CEGIL's
        assert rows[name][3] == f"{solves[name] / budget:.2f}x"
    assert rows["behaviour cloning"][4] == "1"  # one iteration
    assert all(rows[name][6].endswith(" / 200") for name in solves)
    assert list(tmp_path.iterdir()) == [scratch] and list(scratch.iterdir()) == []
    assert BENCHMARKS_MD.read_text() == before


@pytest.mark.slow
def test_learning_benchmark_quick_mode(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Three tiny training runs (~2 min): CEGIL, behaviour cloning and DAgger rows."""
    from benchmarks import bench_learning

    bench_learning.main(["--quick", "--output", str(tmp_path)])
    out = capsys.readouterr().out
    for learner in ("| CEGIL |", "| behaviour cloning |", "| DAgger |"):
        assert learner in out


def test_imitation_export_is_loaded_and_judged(tmp_path: Path) -> None:
    """The judging half of bench_imitation on a policy exported in-process (no imitation)."""
    env = gym.make("FlyingRobot-v0")
    with torch.random.fork_rng():
        torch.manual_seed(0)
        policy = make_policy("ppo", env.observation_space, env.action_space,
                             net_arch={"pi": [16], "vf": []}, activation_fn=nn.ReLU)  # fmt: skip
    with torch.no_grad():
        policy.action_net.bias.copy_(torch.tensor([1.5, 0.0]))  # a1's mean leaves the box
    bench_imitation.export(policy, tmp_path / "export", {"rounds": 2, "expert_solves": 152,
                                                         "wall_time": 1.5})  # fmt: skip
    loaded, info = bench_imitation.load(tmp_path / "export")
    obs = np.random.default_rng(0).uniform(-3, 3, (64, 8))
    expected, _ = policy.predict(obs, deterministic=True)
    actions, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(actions, expected)
    assert (actions[:, 0] == 1.0).all() and (np.abs(actions[:, 1]) < 1.0).all()
    assert info["net_arch"] == {"pi": [16], "vf": []} and info["rounds"] == 2

    row = bench_imitation.judge_export(
        loaded, info, 20, tmp_path, Config.from_settings(dict(eps=1.2, n_jobs=1))
    )
    # full thrust on one side spins the robot away from the origin from every start
    assert row["starts"] == 20 and row["violations"] == 20
    assert np.isfinite(row["min_rho"]) and np.isfinite(row["sigma"])
    assert (tmp_path / "expert_traces.npz").exists()  # sigma's reference, cached for reuse
    text = bench_learning.table([("imitation DAgger", row)])
    assert "| imitation DAgger | imitation's defaults | 152 | 1.00x | 2 | - |" in text


IMITATION_PYTHON = os.environ.get("IMITATION_PYTHON")
"""The interpreter of a venv with imitation and cegil-gym (see benchmarks/bench_imitation.py)."""


@pytest.mark.slow
@pytest.mark.skipif(
    IMITATION_PYTHON is None or not Path(IMITATION_PYTHON).exists(),
    reason="set IMITATION_PYTHON to the interpreter of an imitation venv",
)
def test_imitation_benchmark_quick_mode(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Both halves (~30 s): imitation's DAgger trains in its venv, the export is judged here."""
    before = BENCHMARKS_MD.read_text()
    bench_imitation.main(
        ["--quick", "--imitation-python", str(IMITATION_PYTHON), "--output", str(tmp_path)]
    )
    assert " DAgger | imitation's defaults | 152 | 1.00x | 2 | - |" in capsys.readouterr().out
    assert BENCHMARKS_MD.read_text() == before


@pytest.mark.slow
def test_contention_quick_mode_times_both_jobs_alone_and_busy(tiny_run, capsys) -> None:
    """Four subprocess jobs, ~1 min: opt-in."""
    before = BENCHMARKS_MD.read_text()
    bench_contention.main(["--quick", "--run", str(tiny_run[0])])
    out = capsys.readouterr().out
    assert out.count("x: met |") + out.count("x: missed |") == 2
    assert "| validation | `python -m trainers.evaluate" in out and "| first iteration |" in out
    assert "--n-jobs 1` |" in out and out.count(" | - |") == 1  # the reference path, no goal
    assert BENCHMARKS_MD.read_text() == before


def test_contention_names_a_job_that_crashed() -> None:
    with pytest.raises(RuntimeError, match="exit code 2"):
        bench_contention.timed([sys.executable, "-c", "raise SystemExit(2)"], busy=True)


def test_inference_quick_mode_times_every_path_against_float64(tiny_run, capsys) -> None:
    """Each path's loop on the same starts, compared with torch float64's rho."""
    before = BENCHMARKS_MD.read_text()
    bench_inference.main(["--quick", "--problems", "FlyingRobot-v0", "--runs", str(tiny_run[0])])
    out = capsys.readouterr().out
    for path in ("NumPy float32", "torch float32", "ONNX Runtime float32"):
        assert f"| {path}" in out
    assert "| torch float64 |" in out and "| 0.0e+00 | 0 |" in out  # the reference itself
    assert "the run's validations judged" in out
    assert BENCHMARKS_MD.read_text() == before


@pytest.mark.slow
def test_acc_benchmark_quick_mode(capsys: pytest.CaptureFixture[str]) -> None:
    """Trains a tiny ACC learner (~2 min) and judges it beside the NMPC and the peers."""
    before = BENCHMARKS_MD.read_text()
    bench_acc.main(["--quick"])
    out = capsys.readouterr().out
    for name in ("NMPC (the expert)", "ARCH-COMP ReLU network", "CEGIL learner (ours)"):
        assert out.count(f"| {name}") == 2  # the published and the training X0
    assert "| NMPC (the expert) | 0 of 16 |" in out and " | 1.000 |" in out
    assert BENCHMARKS_MD.read_text() == before


def test_a_chunked_judge_mines_the_first_starts_and_keeps_every_rho() -> None:
    """Chunks change neither rho nor the counts, and ``mined`` fronts the first starts only:
    the published quadrotor network from 6 starts in chunks of 4, the front of the first 3,
    which start 0.4 m higher than the rest and so settle sooner (a smaller False domain)."""
    problem = make_problem("QuadRotor-v0")
    starts = uniform_starts(problem.x0, 6, np.random.default_rng(0))
    starts[:, 2] = [0.4, 0.4, 0.4, -0.4, -0.4, -0.4]
    peer = quadrotor_peer()
    whole = bench_acc.judge(peer, problem, starts, False)
    chunked = bench_acc.judge(peer, problem, starts, False, mined=3, chunk=4)
    first = bench_acc.judge(peer, problem, starts[:3], False)
    np.testing.assert_array_equal(chunked["rho"], whole["rho"])
    assert (chunked["terminated"], chunked["failures"]) == (whole["terminated"], 0)
    np.testing.assert_array_equal(chunked["front"].points, first["front"].points)
    assert first["front"].false_volume < whole["front"].false_volume


@pytest.mark.slow  # ~30 s; the quadrotor's tiny training runs in the default suite already
def test_quadrotor_benchmark_quick_mode(capsys: pytest.CaptureFixture[str]) -> None:
    """Trains a tiny quadrotor learner and judges it beside the NMPC and the published
    network, in chunks, then times each at batch 1 (~25 s)."""
    before = BENCHMARKS_MD.read_text()
    bench_quadrotor.main(["--quick"])
    out = capsys.readouterr().out
    assert "| controller | violations | min rho | median rho | sigma | terminated episodes |" in out
    assert "| NMPC (the expert) | 0 of 8 | +0.06 | +0.06 | 1.000 | 0 |" in out
    # The published network violates from none (nor from 10,000 held-out starts: min rho +0.047).
    assert "| ARCH-COMP sigmoid network (3 x 64) | 0 of 64 | " in out
    assert "| CEGIL learner (ours) | " in out and " of 64 | " in out
    speed = {line.split(" | ")[0][2:]: line for line in out.splitlines() if "ONNX" in line}
    assert set(speed) == {"ARCH-COMP sigmoid network (3 x 64)", "CEGIL learner (ours)"}
    assert "| NMPC (the expert) | IPOPT warm solve" in out and " | 1x |" in out
    assert "The learner's step is " in out
    assert BENCHMARKS_MD.read_text() == before


def test_falsification_goal_applies_where_uniform_needs_100_and_asks_for_both() -> None:
    """The goal applies where uniform random needs >= 100 simulations on average (a failed
    trial counted as the budget), and asks for <= 0.3x its mean and an FR at least its."""

    def trials(first: list[int]) -> bench_falsify.Trials:
        return bench_falsify.Trials(np.array(first), 2000, np.ones(len(first)))

    easy = {bench_falsify.BASELINE: trials([5] * 10), bench_falsify.GOAL_TOOL: trials([1] * 10)}
    assert not bench_falsify.goal(easy, 2000).applies
    never = {bench_falsify.BASELINE: trials([0] * 10), bench_falsify.GOAL_TOOL: trials([20] * 10)}
    verdict = bench_falsify.goal(never, 2000)
    assert verdict.applies and verdict.met and "met, 0.01x, FR 1.00 against 0.00" in verdict.text
    # Fast where it finds, but it finds less often than uniform: not met.
    worse = {
        bench_falsify.BASELINE: trials([1000] * 10),
        bench_falsify.GOAL_TOOL: trials([10] * 8 + [0, 0]),
    }
    verdict = bench_falsify.goal(worse, 2000)
    assert verdict.applies and not verdict.met and "FR 0.80 against 1.00" in verdict.text


@pytest.fixture
def small_needles(monkeypatch: pytest.MonkeyPatch) -> None:
    """bench_landscape's needles at a tenth of their cost: 3 starts a set, 32 around each."""
    monkeypatch.setattr(bench_landscape, "DESCRIBED", 3)
    monkeypatch.setattr(bench_landscape, "AROUND", 32)


def _copied_run(tiny_run: tuple[Path, int], output: Path) -> Path:
    """A copy of the tiny run in ``output``: the verdicts kept in a run directory go there."""
    return Path(shutil.copytree(tiny_run[0], output / tiny_run[0].name))


def test_landscape_locates_violations_inside_x0_and_in_the_shell(
    tiny_run, tmp_path: Path, small_needles: None
) -> None:
    """bench_landscape on the tiny run's network: bench_seeds' verdicts (fresh and shell) are
    kept in the run and read; every violating start they hold is located, inside X0 by its
    distance to X0's face, in the shell past it and inside the inflated X0; the needles of a
    shell start stay in the inflated X0; and a verdict made before verdicts kept their
    violating starts is judged again to the same starts."""
    u = bench_landscape.face_starts(4, 4000, np.random.default_rng(0))
    on_face = (u == 0) | (u == 1)
    assert (on_face.sum(axis=1) == 1).all()  # one coordinate on a face, the rest inside
    assert np.allclose(np.bincount(on_face.argmax(axis=1)) / 4000, 0.25, atol=0.03)
    run = _copied_run(tiny_run, tmp_path)
    land = bench_landscape.measure(run, 0, samples=256, shell_samples=128, faces=64)
    problem = bench_seeds.run_problem(json.loads((run / "report.json").read_text())["config"])
    margin = bench_seeds.default_margin(problem)
    fresh = bench_seeds.fresh_verdict(run, problem, 256)  # read back: kept by measure
    shell = bench_seeds.shell_verdict(run, problem, 128)
    assert (run / f"fresh_{bench_seeds.FRESH_SEED}_256.json").exists()
    assert (run / f"shell_{bench_seeds.SHELL_SEED}_{margin:g}_128.json").exists()
    assert (land.violations, land.shell_violations) == (fresh.violations, shell.violations)
    assert land.samples == 256 and land.shell_samples == 128 and land.margin == margin
    assert land.faces == 64 and 0 <= land.face_violations <= 64
    # The tiny network violates in both sets, so both are located and described.
    assert land.violations > 0 and land.shell_violations > 0
    assert int((~land.in_shell).sum()) == fresh.violations
    assert int(land.in_shell.sum()) == shell.violations
    assert len(land.located) == len(land.rho) and (land.rho < 0).all()
    inside, outside = land.located[~land.in_shell], land.located[land.in_shell]
    assert ((inside >= 0) & (inside <= 1)).all() and (land.face_distance[~land.in_shell] >= 0).all()
    assert ((outside < 0) | (outside > 1)).any(axis=1).all()
    assert (land.face_distance[land.in_shell] < 0).all()  # past X0's face ...
    assert (-land.face_distance[land.in_shell] <= margin + 1e-9).all()  # ... within the margin
    assert (land.outer_distance >= -1e-12).all()
    assert np.allclose(land.outer, [[-margin] * 4, [1 + margin] * 4])
    assert np.array_equal(land.near_face, np.abs(land.face_distance) <= bench_landscape.NEAR_FACE)
    # The described: the 3 lowest-rho of each set, X0's first.
    sets = land.in_shell[land.described]
    assert sets.tolist() == [False] * min(3, len(inside)) + [True] * min(3, len(outside))
    assert land.rho[land.described[0]] == land.rho[~land.in_shell].min()
    assert land.needles.shape == (len(land.described), len(bench_landscape.NEEDLE_SCALES))
    assert ((land.needles >= 0) & (land.needles <= 1)).all()
    # A shell start's Gaussian starts are clipped to the inflated X0, an inside one's to X0.
    outer = problem.with_margin(margin).x0
    wide = outside[0] + 0.2 * np.random.default_rng(1).standard_normal((500, 4))
    states = bench_landscape.states_in(outer, problem.x0, wide)
    assert outer.contains(states).all() and not problem.x0.contains(states).all()
    assert problem.x0.contains(bench_landscape.states_in(problem.x0, problem.x0, wide)).all()
    assert np.allclose(
        bench_landscape.states_in(outer, problem.x0, outside), _unclipped_states(problem, outside)
    )
    # Tables: a row per described start, one per network and the pooled one.
    rows = bench_landscape.table([land]).splitlines()
    assert len(rows) == 2 + len(land.described) and rows[0].count("|") == rows[1].count("|")
    assert any(row.startswith("| 0 | shell | ") for row in rows)
    rates = bench_landscape.rates([land]).splitlines()
    assert rates[-1].startswith(
        f"| all | {land.violations} / 256 | {land.shell_violations} / 128 | "
        f"{land.face_violations} / 64 | "
    )
    assert rates[-1].endswith(f" | {int(land.near_face.sum())} / {len(land.rho)} |")
    where = bench_landscape.where([land]).splitlines()
    assert where[-1].startswith(f"| all | {len(inside)} | ")
    assert where[0].count("|") == where[1].count("|") == where[-1].count("|")
    # Verdicts made before they kept their violating starts: their starts are judged again.
    for path in [*run.glob("fresh_*.json"), *run.glob("shell_*.json")]:
        kept = json.loads(path.read_text())
        path.write_text(json.dumps({**kept, "violating_starts": []}))
    again = bench_landscape.measure(run, 0, samples=256, shell_samples=128, faces=64)
    assert np.array_equal(again.located, land.located) and np.array_equal(
        again.in_shell, land.in_shell
    )
    assert np.allclose(again.rho, land.rho)


def _unclipped_states(problem, unit: np.ndarray) -> np.ndarray:
    """Points of X0's [0, 1]^d as states, unclipped: the inverse of ``to_unit`` over X0."""
    free = ~problem.x0.fixed
    states = np.tile(problem.x0.low, (len(unit), 1))
    states[:, free] += unit * (problem.x0.high - problem.x0.low)[free]
    return states


def test_landscape_quick_mode_measures_both_arms(
    tiny_run, tmp_path: Path, small_needles: None, capsys: pytest.CaptureFixture[str]
) -> None:
    """bench_landscape --baseline: the defaults' run found in --output-dir, the baseline's
    (--margin 0.05) missing and so run; each arm's rates, where its violations lie and its
    summary, and no BENCHMARKS.md."""
    defaults, baseline = tmp_path / "defaults", tmp_path / "margin5"
    _copied_run(tiny_run, defaults)
    before = BENCHMARKS_MD.read_text()
    bench_landscape.main([
        "--quick", "--seeds", "0", "--output-dir", str(defaults), "--baseline", str(baseline),
        "--baseline-flags", "--margin 0.05", "--samples", "128", "--faces", "32",
    ])  # fmt: skip
    out = capsys.readouterr().out
    assert len(list(defaults.iterdir())) == 1  # found finished, not run again
    assert bench_seeds.finished_run(baseline, 0, [*QUICK_TRAINER_FLAGS, "--margin", "0.05"])
    assert bench_seeds.finished_run(baseline, 0, QUICK_TRAINER_FLAGS) is None
    arms = (f"The defaults (runs in {defaults})", f'The runs of "--margin 0.05" (in {baseline})')
    for name in arms:
        assert f"{name}: " in out and f"{name}, violations inside X0, in the shell" in out
    assert "violations of the 128 fresh starts lie inside X0" in out
    assert "of the 128 starts of the shell violate" in out
    lines = out.splitlines()
    pooled = [line for line in lines if line.startswith("| all | ")]
    assert len(pooled) == 4  # each arm's rates and where tables
    assert pooled[0].split("|")[2].strip().endswith("/ 128")
    header = "| seed | inside X0: violating / fresh starts"
    assert sum(line.startswith(header) for line in lines) == 2
    assert BENCHMARKS_MD.read_text() == before


def test_network_size_rows_say_which_sizes_hold(tiny_run) -> None:
    """bench_network_size on the tiny run: its row has the phases, sigma and a batch-1 ONNX
    time; a size holds only when every seed ended clean, and the smallest such size wins."""
    row = bench_network_size.run_row(tiny_run[0], tiny_run[1], samples=64)
    assert set(row["phases"]) >= {"expert", "training"} and row["onnx_ms"] > 0
    paper = bench_network_size.default_layers("FlyingRobot-v0")
    assert bench_network_size.size_label("paper", paper) == "6 x 256 (default)"
    assert bench_network_size.size_label("64,32", paper) == "64 - 32"
    acc = bench_network_size.default_layers("AdaptiveCruise-v0")
    assert bench_network_size.size_label("32,32", acc) == "2 x 32 (default)"
    clean = {**row, "code": 0, "certificate": {"violations": 0, "samples": 10}}
    clean["fresh"] = dataclasses.replace(row["fresh"], violations=0)
    dirty = {**clean, "fresh": dataclasses.replace(row["fresh"], violations=1)}
    rows = [
        {**clean, "size_flag": "paper", "size": "6 x 256"},
        {**clean, "size_flag": "32,32", "size": "2 x 32"},
        {**dirty, "size_flag": "32,32", "size": "2 x 32"},
        {**clean, "size_flag": "64,64", "size": "2 x 64"},
    ]
    sizes = ["paper", "64,64", "32,32"]
    assert bench_network_size.smallest_that_holds(rows, sizes) == "64,64"
    assert bench_network_size.smallest_that_holds(rows[2:3], ["32,32"]) is None
    table = bench_network_size.sizes_table(rows, sizes).splitlines()
    assert table[4].startswith("| 2 x 32 | 1 of 2 |")  # in the order of `sizes`
    body = bench_network_size.problem_body("FlyingRobot-v0", rows, sizes)
    assert "**2 x 64**" in body


def test_a_run_s_learner_is_named_by_the_layers_it_got(tiny_run) -> None:
    """``hidden`` absent or ``paper`` on the paper's policy is the paper's network; another
    policy without ``hidden`` keeps its own; bench_verify's lines name a run by its size."""
    assert learner_layers({"hidden": None}) == learner_layers({"hidden": "paper"}) == [256] * 6
    assert learner_layers({"hidden": None, "policy": "ppo"}) is None
    assert layers_label([32, 32]) == "2 x 32" and layers_label([64, 32]) == "64 - 32"
    line = bench_verify.learner_line("CEGIL", tiny_run[0], (tiny_run[1], 90.0))
    assert "(6 x 256)" in line and "1.5 min wall" in line
    result = {"proven_share": 0.5, "falsified_share": 0.25, "min_proven_margin": 1.25,
              "counts": {"proven": 2, "falsified": 1, "unknown": 1}, "wall_time": 3.0,
              "first_call": 2.0, "process": 4.0}  # fmt: skip
    lines = bench_verify.table("**X0**", {"a": result}).splitlines()
    assert lines[-1] == (
        "| a | 0.5000 | 0.2500 | 2 / 1 / 1 | +1.25 | 3.0 s (2.0 s first call) | 4.0 s |"
    )


def test_growth_row_gives_the_figures_its_report_holds(tiny_run: tuple[Path, int]) -> None:
    run_dir, _ = tiny_run
    report = json.loads((run_dir / "report.json").read_text())
    rows = report["iterations"]
    row = bench_growth.growth_row(run_dir)
    assert row["iterations"] == rows[-1]["iteration"] == len(rows) == 2
    assert row["solves"] == sum(r["expert_solves"] for r in rows) > 0
    assert row["dataset"] == rows[-1]["dataset_size"]
    assert row["visited"] == rows[-1]["visited_cells"]
    every_phase = sum(sum(r["phases"].values()) for r in rows)
    assert sum(row["phases"].values()) == pytest.approx(every_phase)
    assert row["wall"] == pytest.approx(sum(r["wall_time"] for r in rows))
    assert row["certificate"] == report["certificate"]
    # The flying robot: 6 states, 4 free in X0; eps 1.2 splits its sides 5, 3.2, 3.2, 1.6
    # into 3, 2, 2 and 1 cells: the 12 starts of the first iteration's expert traces.
    assert (row["state_dim"], row["free"], row["initial_starts"]) == (6, 4, 12)
    table = bench_growth.growth_table({"FlyingRobot-v0": [row, row]})
    (line,) = [line for line in table.splitlines() if line.startswith("| FlyingRobot-v0 |")]
    cells = [cell.strip() for cell in line.strip("|").split("|")]
    ended = 2 * (rows[-1]["status"] == "No counter-example found.")
    assert cells[:10] == [
        "FlyingRobot-v0", "2", f"{ended} of 2", "6", "4", "12", "2", f"{row['solves']:,}",
        f"{row['dataset']:,}", f"{row['visited']:,}",
    ]  # fmt: skip
    assert cells[-2] == f"{row['wall']:,.0f}"


def test_growth_quick_mode_runs_nothing_and_takes_no_run_of_other_settings(
    tiny_run: tuple[Path, int], capsys: pytest.CaptureFixture[str]
) -> None:
    before = BENCHMARKS_MD.read_text()
    output = tiny_run[0].parent  # holds the quick run only, not a default one
    bench_growth.main(["--quick", "--seeds", "0", "--dir", f"FlyingRobot-v0={output}"])
    out = capsys.readouterr().out
    assert f"FlyingRobot-v0 seed 0: no finished default run in {output}, skipped" in out
    assert "No finished run of FlyingRobot-v0: nothing to measure the others against." in out
    assert list(output.iterdir()) == [tiny_run[0]]
    assert BENCHMARKS_MD.read_text() == before
