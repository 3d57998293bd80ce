"""Validation after an unsuccessful falsification, the final check at k_max, the certificate,
and the faults of the expert's worker processes."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import beta

from cegil_gym.executors import IN_PROCESS, JoblibExecutor
from cegil_gym.experts import Attempt, ExpertFailure
from cegil_gym.flying_robot.expert import FlyingRobotMPC
from cegil_gym.problems import make_problem
from cegil_gym.rollout import RolloutOptions, rollout
from cegil_gym.specs import PSTLParameter, PSTLSpec, state_norm_signals
from cegil_gym.stl import parse
from tests.conftest import assert_map_draws_lazily
from trainers.cegil import CEGIL, epsilon_net_data, get_new_data
from trainers.certificate import (
    HELD_OUT_SEED,
    Certificate,
    judge,
    uniform_starts,
    upper_bound,
)
from trainers.config import Config
from trainers.dataset import Dataset
from trainers.evaluate import main as evaluate_main
from trainers.helpers import Helpers
from trainers.iteration import FINAL_SEARCH, VALIDATION, IterationReport, IterationWork
from trainers.policies import judging_form, make_policy
from trainers.run import NEW_DATA, NO_COUNTER_EXAMPLE, Run, StepResult


@pytest.mark.parametrize(("k", "n"), [(0, 10_000), (0, 37), (3, 1000), (12, 100_000)])
@pytest.mark.parametrize("confidence", [0.9, 0.95, 0.99])
def test_upper_bound_is_clopper_pearson(k: int, n: int, confidence: float) -> None:
    # The exact bound is the (1 - delta) quantile of Beta(k + 1, n - k); for k = 0 it has the
    # closed form 1 - delta^(1/n).
    expected = beta.ppf(confidence, k + 1, n - k)
    assert upper_bound(k, n, confidence) == pytest.approx(expected, rel=1e-9)
    if k == 0:
        assert upper_bound(k, n, confidence) == pytest.approx(1 - (1 - confidence) ** (1 / n))


def test_upper_bound_of_the_issue_and_bad_input() -> None:
    assert upper_bound(0, 10_000, 0.95) == pytest.approx(3.0e-4, rel=0.01)
    with pytest.raises(ValueError, match="at least one sample"):
        upper_bound(0, 0, 0.95)
    with pytest.raises(ValueError, match="confidence must lie in"):
        upper_bound(0, 10, 1.0)


def test_certificate_from_robustness() -> None:
    rho = np.linspace(-1.0, 9.0, 1001)  # 100 values below 0
    cert = Certificate.from_robustness(rho, 0.95, seed=3)
    assert (cert.samples, cert.violations, cert.seed) == (1001, 100, 3)
    assert cert.rho_min == -1.0 and cert.rho_median == pytest.approx(4.0)
    assert cert.rho_q01 == pytest.approx(np.quantile(rho, 0.01))
    assert cert.upper_bound == pytest.approx(beta.ppf(0.95, 101, 901))
    assert "not a guarantee for every start" in cert.summary()


def _norm_spec(threshold: float) -> PSTLSpec:
    """rho = threshold - ||x(0)||: the violating starts of X0 are known, whatever the policy."""
    return PSTLSpec(
        formula=parse("y <= s_ov"),
        parameters=(PSTLParameter("s_ov", threshold, 0.0, 40.0, 1),),
        signals=state_norm_signals,
    )


def _trained_run(tmp_path: Path, threshold: float, **settings: object) -> Run:
    """A run after iteration 1 (the epsilon-net traces, one network), judged by ``_norm_spec``."""
    tiny = dict(eps=1.2, n_jobs=1, progress=False, epochs=5, budget=1, method="random",
                neigh_budget=4, validation=512, final_search=256, certificate=256)  # fmt: skip
    config = Config.from_settings({**tiny, **settings, "output_dir": str(tmp_path)})
    problem = dataclasses.replace(make_problem(config.problem), spec=_norm_spec(threshold))
    run = Run(config, tmp_path, problem)
    work = IterationWork(1)
    data = epsilon_net_data(run.paper, work)
    run.state.iteration, run.state.dataset = 1, data
    run.state.policy = run.paper.train(None, data, work)
    return run


def _second_iteration(run: Run) -> tuple[Dataset, str, IterationWork]:
    """Iteration 2's getNewData: D_2, its status and the work that found them."""
    work = IterationWork(2)
    return *get_new_data(run.state, run.paper, work), work


def _recorded(run: Run, work: IterationWork, status: str, data: Dataset) -> IterationReport:
    """The report row of ``work`` as the loop writes it (report.json, progress.csv)."""
    run._end_iteration(work, StepResult(status, data))
    return run.state.history[-1]


def _violating_share(run: Run, threshold: float) -> float:
    starts = uniform_starts(run.problem.x0, 20_000, np.random.default_rng(0))
    return float((np.linalg.norm(starts, axis=1) > threshold).mean())


def test_judging_on_workers_equals_judging_here() -> None:
    """The batches judged in two worker processes give the rho and counter-examples of one
    process, and rho is the planted spec's, threshold - ||x(0)||, from every start."""
    threshold = 6.1
    problem = dataclasses.replace(make_problem("FlyingRobot-v0"), spec=_norm_spec(threshold))
    policy = make_policy("imitation", *problem.spaces)
    starts = uniform_starts(problem.x0, 700, np.random.default_rng(3))
    here = judge(policy, problem, starts, keep_counter_examples=True, batch_size=128)
    there = judge(
        policy,
        problem,
        starts,
        keep_counter_examples=True,
        batch_size=128,
        executor=JoblibExecutor(2),
    )
    np.testing.assert_allclose(here.robustness, threshold - np.linalg.norm(starts, axis=1))
    np.testing.assert_array_equal(there.robustness, here.robustness)
    assert 0 < there.violations == here.violations < len(starts)
    assert [t.initial_state.tolist() for t in there.counter_examples] == [
        t.initial_state.tolist() for t in here.counter_examples
    ]


class _ClaimsWorkers:
    """An executor that claims ``workers`` and runs its tasks here, in order."""

    task_size = 1

    def __init__(self, workers: int) -> None:
        self.workers = workers

    def map(self, fn, tasks):
        return (fn(*task) for task in tasks)


@pytest.mark.parametrize(
    "executor", [IN_PROCESS, JoblibExecutor(2), _ClaimsWorkers(4), _ClaimsWorkers(8)]
)
def test_judging_stops_at_the_round_that_holds_the_first_violation(executor) -> None:
    """Rounds of four batches, whatever the workers: batches 0-3 and 4-7 are judged, the
    violation in batch 5 stops it there, the same starts and counter-examples on one process,
    two workers or eight. A clean set is judged whole."""
    judged = 8 * 16
    threshold = 6.1
    problem = dataclasses.replace(make_problem("FlyingRobot-v0"), spec=_norm_spec(threshold))
    policy = make_policy("imitation", *problem.spaces)
    pool = uniform_starts(problem.x0, 2000, np.random.default_rng(5))
    norms = np.linalg.norm(pool, axis=1)
    clean, violating = pool[norms < threshold][:160], pool[norms > threshold][:2]
    starts = clean.copy()
    starts[5 * 16 + 3], starts[9 * 16] = violating  # batches 5 and 9 of 16 starts
    stopped = judge(policy, problem, starts, keep_counter_examples=True, batch_size=16,
                    executor=executor, stop_at_violation=True)  # fmt: skip
    whole = judge(policy, problem, starts, batch_size=16, executor=executor)
    np.testing.assert_array_equal(stopped.starts, starts[:judged])
    np.testing.assert_array_equal(stopped.robustness, whole.robustness[:judged])
    assert stopped.violations == 1 and whole.violations == 2
    np.testing.assert_array_equal(stopped.counter_examples[0].initial_state, violating[0])
    everything = judge(policy, problem, clean, batch_size=16, executor=executor,
                       stop_at_violation=True)  # fmt: skip
    assert len(everything.robustness) == len(clean) and everything.violations == 0


def test_worker_tasks_load_neither_torch_nor_scipy_stats() -> None:
    """A worker process unpickles its task's function: validation's batches, the expert's
    traces and DAgger's labels. Their modules loading torch, SB3 or scipy.stats (~370 MB) made
    loky's leak check restart the workers, with a warning in every run's log."""
    tasks = (
        "from trainers.certificate import _judge_batch; "
        "from cegil_gym.rollout import _episodes_single, label; "
        "import cegil_gym.experts"
    )
    heavy = "{'torch', 'stable_baselines3', 'scipy.stats'}"
    check = f"import sys; print(sorted({heavy} & set(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", f"{tasks}; {check}"], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"


def test_validation_turns_a_missed_violation_into_new_data(tmp_path: Path) -> None:
    threshold = 6.1
    run = _trained_run(tmp_path, threshold)
    assert 0.01 < _violating_share(run, threshold) < 0.1  # the planted region: a few %
    data, status, work = _second_iteration(run)
    # the falsifier's one simulation missed the region, the 512 uniform starts did not
    assert work.falsified.counter_examples == []
    violations = work.validated.violations
    assert violations > 0
    assert all(np.linalg.norm(t.initial_state) > threshold for t in work.validated.counter_examples)
    assert status == NEW_DATA and len(data) > len(run.state.dataset)  # fixAndMerge used them
    row = _recorded(run, work, status, data)
    assert (row.validation_samples, row.validation_violations) == (512, violations)
    assert f"validation {violations} of 512 violate" in row.summary()
    assert row.source == VALIDATION and row.final_search_counter_examples is None


def test_the_final_search_finds_what_the_validation_missed(tmp_path: Path) -> None:
    """A region of ~5e-5 of X0 (the far corners, ||x0|| > 6.33): 512 uniform starts miss it
    with probability 97%; the final search (cross-entropy) finds it in 1,024."""
    threshold = 6.33
    run = _trained_run(tmp_path, threshold, method="cross-entropy", final_search=1024, seed=1)
    assert _violating_share(run, threshold) < 1e-4
    data, status, work = _second_iteration(run)
    assert work.falsified.counter_examples == [] and work.validated.violations == 0
    found = work.final_searched.counter_examples
    assert found and all(np.linalg.norm(t.initial_state) > threshold for t in found)
    assert work.source == FINAL_SEARCH
    assert status == NEW_DATA and len(data) > len(run.state.dataset)  # fixAndMerge used them
    row = _recorded(run, work, status, data)
    assert (row.final_search_simulations, row.final_search_counter_examples) == (1024, len(found))
    assert row.source == FINAL_SEARCH and row.final_search_min_robustness < 0
    assert f"final search {len(found)} cex in 1,024 | cex from final search" in row.summary()
    with open(tmp_path / "progress.csv", newline="") as fh:
        (logged,) = csv.DictReader(fh)
    assert logged["cegil/source"] == FINAL_SEARCH
    assert float(logged["cegil/final_search_counter_examples"]) == len(found)


def test_validation_zero_is_the_papers_loop(tmp_path: Path) -> None:
    run = _trained_run(tmp_path, 6.1, validation=0)
    data, status, work = _second_iteration(run)
    assert status == NO_COUNTER_EXAMPLE and data is run.state.dataset and work.validated is None
    assert work.final_searched is None  # the paper's loop has no final search either


def test_validation_starts_are_a_stream_of_their_own(tmp_path: Path) -> None:
    run = _trained_run(tmp_path, 6.1)
    controller = judging_form(run.state.policy)
    second, third = IterationWork(2), IterationWork(3)
    run.paper._validate(controller, second)
    run.paper._validate(controller, third)
    first = second.validated.starts
    held_out = uniform_starts(run.problem.x0, 512, np.random.default_rng(HELD_OUT_SEED))
    free = ~run.problem.x0.fixed
    assert not np.isin(first[:, free], third.validated.starts[:, free]).any()
    assert not np.isin(first[:, free], held_out[:, free]).any()


def test_k_max_checks_the_last_network(tmp_path: Path) -> None:
    """At k_max the last network is falsified and validated; clean, the run succeeds."""
    clean = _trained_run(tmp_path / "clean", 30.0, k_max=1)  # nothing in X0 violates
    assert clean.learn(CEGIL) == NO_COUNTER_EXAMPLE
    assert [r.iteration for r in clean.state.history] == [2]  # iteration 1 was run by the helper
    assert clean.state.history[-1].validation_violations == 0
    assert clean.state.history[-1].final_search_counter_examples == 0
    assert clean.state.history[-1].final_search_simulations == 256
    assert clean.state.history[-1].source is None

    dirty = _trained_run(tmp_path / "dirty", 6.1, k_max=1)
    assert dirty.learn(CEGIL) == NEW_DATA  # violations found: k_max, nothing recorded
    assert dirty.state.history == [] and dirty.state.iteration == 1


def test_certificate_in_the_report_and_evaluate_prints_the_same(tiny_run, capsys) -> None:
    directory, _ = tiny_run
    report = json.loads((directory / "report.json").read_text())
    cert = report["certificate"]
    config = report["config"]
    assert set(cert) == {
        "samples", "violations", "confidence", "upper_bound", "seed",
        "rho_min", "rho_q01", "rho_median", "look", "looks", "iteration", "violating_starts",
        "drawn_from",
    }  # fmt: skip
    assert (cert["samples"], cert["seed"]) == (config["certificate"]["samples"], HELD_OUT_SEED)
    assert (cert["look"], cert["looks"], cert["iteration"]) == (1, 3, 2)
    assert cert["confidence"] == pytest.approx(1 - 0.05 / 3)  # Bonferroni over 3 looks
    assert cert["upper_bound"] == upper_bound(cert["violations"], cert["samples"], 1 - 0.05 / 3)
    assert report["certificate_looks"] == [cert]
    assert len(cert["violating_starts"]) == cert["violations"]  # fewer than KEPT_VIOLATIONS
    with np.load(directory / "certificate.npz") as saved:
        assert int((saved["robustness"] < 0).sum()) == cert["violations"]
    page = (directory / "report.md").read_text()
    assert f"{cert['upper_bound']:.2e}" in page and "not a guarantee for every start" in page

    code = evaluate_main([str(directory), "--seed", str(HELD_OUT_SEED)])  # the replay
    out = capsys.readouterr().out
    counts = f"certificate: {Certificate(**cert).summary()}".split(": P(violation)")[0]
    assert counts in out  # the same starts and counts; its own bound, at 95%
    assert f"{upper_bound(cert['violations'], cert['samples'], 0.95):.2e} at 95%" in out
    assert "corners of X0:" in out
    assert code == (0 if cert["violations"] == 0 and "corners of X0: 0 of" in out else 1)
    seeds = []
    for _ in range(2):  # by default, fresh starts: a new seed each time, printed
        evaluate_main([str(directory), "--samples", "50"])
        seeds.append(re.search(r"\(seed (\d+)\)", capsys.readouterr().out).group(1))
    assert seeds[0] != seeds[1] and str(HELD_OUT_SEED) not in seeds
    evaluate_main([str(directory), "--samples", "50", "--confidence", "0.99"])
    assert "of 50 uniform starts" in capsys.readouterr().out


class _DiesOnce:
    """The NMPC, except that its first solve in a worker process kills that process (kill -9)
    unless ``marker`` exists; the marker makes it happen once per test."""

    def __init__(self, marker: Path) -> None:
        self.expert, self.marker, self.parent = FlyingRobotMPC(), marker, os.getpid()

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        if os.getpid() != self.parent and not self.marker.exists():
            self.marker.touch()
            os.kill(os.getpid(), signal.SIGKILL)
        return self.expert.predict(obs, state, episode_start, deterministic)


def test_a_killed_worker_loses_no_trace(tmp_path: Path, capfd) -> None:
    robot = make_problem("FlyingRobot-v0")
    starts = uniform_starts(robot.x0, 6, np.random.default_rng(1))
    killer = _DiesOnce(tmp_path / "killed")
    options = RolloutOptions(batched=False, steps=5)
    traces = rollout(killer, robot, starts, options, executor=JoblibExecutor(2))
    assert (tmp_path / "killed").exists() and "a worker process died" in capfd.readouterr().err
    serial = rollout(FlyingRobotMPC(), robot, starts, options)
    assert len(traces) == len(serial)
    for got, want in zip(traces, serial, strict=True):
        np.testing.assert_array_equal(got.actions, want.actions)
        np.testing.assert_array_equal(got.states, want.states)


class _FailsFrom:
    """The NMPC, except that every solve near ``bad`` (in x) raises ExpertFailure."""

    def __init__(self, bad: np.ndarray) -> None:
        self.expert, self.bad = FlyingRobotMPC(), bad

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        if np.linalg.norm(np.asarray(obs)[:6] - self.bad) < 0.5:
            raise ExpertFailure(
                np.asarray(obs), [Attempt("cold", "Infeasible_Problem_Detected", 0)]
            )
        return self.expert.predict(obs, state, episode_start, deterministic)


def test_an_expert_that_fails_from_a_start_names_it(tmp_path: Path, capsys) -> None:
    config = Config.from_settings(dict(n_jobs=1, progress=False, output_dir=str(tmp_path)))
    paper = Helpers(make_problem(config.problem), config, tmp_path, IN_PROCESS)
    bad = np.array([3.8, 3.8, 2.0, 1.0, -1.0, 0.5])
    good = np.array([3.8, 3.8, -1.0, 0.0, 0.0, 0.0])
    paper.expert = _FailsFrom(bad)
    work = IterationWork(1)
    traces = paper.sim_nominal(np.array([good, bad]), work)
    err = capsys.readouterr().err
    assert traces[1].steps == 0 and traces[0].steps > 0
    assert f"the expert gave no action from x0 = {np.array2string(bad, precision=4)}" in err
    assert "Infeasible_Problem_Detected" in err and work.expert_failures == 1
    assert len(paper.to_dataset(traces)) == traces[0].steps  # the run goes on with the rest


def test_joblib_map_draws_its_tasks_as_workers_free_up(capfd) -> None:
    """So that validation's early stop ends a map cleanly, keeping the workers' experts."""
    assert_map_draws_lazily(JoblibExecutor(2))
    assert "worker" not in capfd.readouterr().err


_ORPHAN_SCRIPT = """
import time
from cegil_gym.executors import JoblibExecutor
from tests.conftest import _worker_pid
pids = {pid for _, pid in JoblibExecutor(2).map(_worker_pid, [(i,) for i in range(8)])}
print(*sorted(pids), flush=True)
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie that nobody reaps, as in some containers, does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc").exists(), reason="reads /proc")
def test_workers_end_when_the_trainer_is_killed() -> None:
    """kill -9 of the process that started the loky workers (an OOM killer, a batch system):
    its workers end within seconds, not after loky's idle timeout of minutes."""
    parent = subprocess.Popen(
        [sys.executable, "-c", _ORPHAN_SCRIPT], stdout=subprocess.PIPE, text=True,
        cwd=Path(__file__).resolve().parent.parent,
    )  # fmt: skip
    workers = [int(pid) for pid in parent.stdout.readline().split()]
    assert len(workers) == 2 and all(_alive(pid) for pid in workers)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 15
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(pid) for pid in workers)
