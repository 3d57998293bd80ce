"""The DAgger baseline: it survives the expert's failures, counts them, and counts every solve."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cegil_gym.executors import IN_PROCESS
from cegil_gym.experts import Attempt, ExpertFailure
from cegil_gym.flying_robot.expert import FlyingRobotMPC
from cegil_gym.rollout import RolloutOptions, rollout
from trainers.cegil_dagger import _parser, _settings
from trainers.config import configure
from trainers.dagger import DAGGER, label_with_expert
from trainers.helpers import Helpers
from trainers.iteration import IterationWork
from trainers.judging import judging_starts
from trainers.quick import QUICK_TRAINER_FLAGS
from trainers.run import NEW_DATA, NO_COUNTER_EXAMPLE, Run
from trainers.state import LoopState

THETA_MAX = 1.0
"""The planted expert fails wherever theta > THETA_MAX: at 4 of the 12 starts of the quick
epsilon-net (theta = 5/3), at the judging starts beyond it and wherever a closed loop turns
that far."""


class _FailsAboveTheta:
    """The NMPC, except that it raises ExpertFailure at every observation with theta >
    THETA_MAX; it counts the solves it returned and the failures it raised."""

    def __init__(self, **env_kwargs: Any) -> None:
        self.expert = FlyingRobotMPC(**env_kwargs)
        self.solved, self.raised = 0, 0

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        if np.asarray(obs)[2] > THETA_MAX:
            self.raised += 1
            raise ExpertFailure(np.asarray(obs), [Attempt("cold", "Planted_Failure", 0)])
        self.solved += 1
        return self.expert.predict(obs, state, episode_start, deterministic)


@dataclasses.dataclass(frozen=True)
class _DaggerRun:
    """A finished run, its status, its stderr, and the planted experts' (solved, raised) as
    the run left them: the run's expert first, then the expert reference's."""

    run: Run
    status: str
    err: str
    experts: list[_FailsAboveTheta]
    counts: list[tuple[int, int]]


@pytest.fixture(scope="module")
def failing_run(tmp_path_factory: pytest.TempPathFactory) -> _DaggerRun:
    """DAgger at the quick trainer settings (4 mixture rollouts) with the planted expert,
    both for the run's labels and for the expert reference of sigma (~10 s)."""
    directory = tmp_path_factory.mktemp("dagger")
    flags = [*QUICK_TRAINER_FLAGS, "--no-progress", "--algorithm", "dagger", "--judging", "32"]
    settings = {**_settings(_parser().parse_args(flags)), "dagger_rollouts": 4}
    config, problem = configure({**settings, "output_dir": str(directory)})
    experts: list[_FailsAboveTheta] = []

    def planted(**env_kwargs: Any) -> _FailsAboveTheta:
        experts.append(_FailsAboveTheta(**env_kwargs))
        return experts[-1]

    run = Run(config, directory, dataclasses.replace(problem, expert=planted))
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        status = run.learn(DAGGER)
    counts = [(e.solved, e.raised) for e in experts]
    return _DaggerRun(run, status, err.getvalue(), experts, counts)


def test_dagger_goes_on_past_failed_labels_and_counts_them(failing_run: _DaggerRun) -> None:
    run = failing_run.run
    assert run.state.iteration == 2 and len(run.state.history) == 2  # the mixture's iteration ran
    assert failing_run.status in (NEW_DATA, NO_COUNTER_EXAMPLE)
    (_, labeller), (_, judge) = failing_run.counts
    # Every failure is counted once: those of the run's expert (nominal traces, mixture
    # rollouts, labels) and those of the expert reference's traces.
    assert labeller > 0 and judge > 0
    assert sum(r.expert_failures for r in run.state.history) == labeller + judge
    # A failed label is left out: no sample of the dataset lies where the expert fails.
    assert len(run.state.dataset) > 0 and (run.state.dataset.obs[:, 2] <= THETA_MAX).all()
    times = run.state.dataset.time / run.problem.control_period
    np.testing.assert_allclose(times, np.round(times), atol=1e-9)
    rows = json.loads((run.dir / "report.json").read_text())["iterations"]
    assert [r["expert_failures"] for r in rows] == [r.expert_failures for r in run.state.history]
    assert (
        f"expert failures {run.state.history[-1].expert_failures} |"
        in run.state.history[-1].summary()
    )


def test_a_failed_label_is_left_out_and_the_rest_keep_their_times(
    failing_run: _DaggerRun,
) -> None:
    run = failing_run.run
    starts = np.array([[3.8, 3.8, 2.0, 0.0, 0.0, 0.0], [3.8, 3.8, -1.0, 0.0, 0.0, 0.0]])
    traces = rollout(
        run.state.policy, run.problem, starts, RolloutOptions(steps=3)
    )  # the learner never fails
    obs = np.concatenate([t.observations for t in traces])
    fails = obs[:, 2] > THETA_MAX
    assert fails.any() and not fails.all()
    work = IterationWork(3)
    data = label_with_expert(run.paper, traces, run.state.dataset, work)
    assert work.expert_failures == fails.sum()
    assert work.expert_solves == len(data) == (~fails).sum()
    np.testing.assert_array_equal(data.obs, obs[~fails])
    steps = np.concatenate([np.arange(t.steps) for t in traces])[~fails]
    np.testing.assert_allclose(data.time, steps * run.problem.control_period)


def test_expert_reference_leaves_out_traces_cut_by_a_failure(failing_run: _DaggerRun) -> None:
    reference = failing_run.run.paper._reference
    _, judge = failing_run.counts[1]
    above = (judging_starts(failing_run.run.problem.x0, 32)[:, 2] > THETA_MAX).sum()
    assert reference.failures == judge >= above > 0  # those starts and loops that turn that far
    assert len(reference.starts) == len(reference.traces) == 32 - judge
    assert (reference.starts[:, 2] <= THETA_MAX).all()
    message = f"the expert failed on {judge} of 32 judging starts; those are left out"
    assert message in failing_run.err


def test_mixture_solves_are_counted(failing_run: _DaggerRun) -> None:
    """Iteration 2's expert solves are the mixture's and the labels' (issue 16): every solve
    of the run's expert is in the report."""
    run, (labeller, _) = failing_run.run, failing_run.counts[0]
    assert sum(r.expert_solves for r in run.state.history) == labeller
    labels = run.state.history[1].dataset_size - run.state.history[0].dataset_size
    assert run.state.history[1].expert_solves > labels


def test_cached_reference_keeps_what_was_left_out(failing_run: _DaggerRun) -> None:
    """The cache holds every trace and which failed, so a reload leaves out the same ones."""
    from trainers.judging import expert_reference

    run = failing_run.run
    cached = expert_reference(
        run.dir, run.problem, max_starts=run.config.judging, executor=IN_PROCESS
    )
    assert len(failing_run.experts) == 2  # no new expert: the traces came from the cache
    np.testing.assert_array_equal(cached.starts, run.paper._reference.starts)
    assert cached.failures == run.paper._reference.failures


def test_a_resumed_dagger_run_draws_the_starts_of_an_uninterrupted_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Three iterations in one go, or cut after the second's checkpoint and resumed: the same
    starts and data (the third iteration's starts used to be drawn again as the second's)."""
    monkeypatch.setattr(Helpers, "judge", lambda *args: (1.0, None))  # sigma is not under test
    commit = LoopState.commit

    def commit_then_cut(state: LoopState, directory: Path, *args: Any) -> None:
        commit(state, directory, *args)  # the directory as a kill after iteration 2 leaves it
        if state.iteration == 2:
            shutil.copytree(directory, tmp_path / "cut")

    monkeypatch.setattr(LoopState, "commit", commit_then_cut)
    flags = [*QUICK_TRAINER_FLAGS, "--no-progress", "--algorithm", "dagger", "--k-max", "3",
             "--dagger-rollouts", "1", "--epochs", "3", "--eps", "2.5"]  # fmt: skip
    config, problem = configure(
        {**_settings(_parser().parse_args(flags)), "output_dir": str(tmp_path)}
    )
    whole = Run(config, tmp_path / "whole", problem)
    whole.learn(DAGGER)
    resumed = Run.resume(tmp_path / "cut", {})
    assert resumed.state.iteration == 2
    resumed.learn(DAGGER)
    assert [r.iteration for r in resumed.state.history] == [
        r.iteration for r in whole.state.history
    ]
    assert resumed.state.iteration == 3
    np.testing.assert_array_equal(resumed.state.starts, whole.state.starts)
    np.testing.assert_array_equal(resumed.state.dataset.obs, whole.state.dataset.obs)
    np.testing.assert_array_equal(resumed.state.dataset.actions, whole.state.dataset.actions)
