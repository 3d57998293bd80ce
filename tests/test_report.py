"""The run report: judging against the cached expert, pictures and the page of a tiny run."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cegil_gym.executors import IN_PROCESS
from cegil_gym.problems import make_problem
from cegil_gym.stl.mining import ParetoFront, similarity, similarity_from_fronts
from trainers import load_policy
from trainers.certificate import HELD_OUT_SEED, uniform_starts
from trainers.config import Config
from trainers.iteration import IterationReport, IterationWork
from trainers.judging import (
    EXPERT_TRACES,
    expert_reference,
    judge_run,
    judging_starts,
    learner_front,
)
from trainers.policies import make_policy
from trainers.report import PICTURES, main, plot_robustness
from trainers.run import Run
from trainers.storage import CHECKPOINT

from .conftest import monitored_episode

REPORT = ["--max-starts", "8", "--samples", "48", "--n-jobs", "1"]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run_dir(tiny_run: tuple[Path, int], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the shared tiny run: these tests add files and per-iteration fronts to it."""
    return Path(shutil.copytree(tiny_run[0], tmp_path_factory.mktemp("report") / "run"))


def test_report_writes_every_picture_and_the_page(run_dir: Path) -> None:
    assert main([str(run_dir), *REPORT]) == 0
    for file in PICTURES.values():
        data = (run_dir / file).read_bytes()
        assert data.startswith(PNG_SIGNATURE) and len(data) > 1000
    page = (run_dir / "report.md").read_text()
    assert all(f"]({file})" in page for file in PICTURES.values())
    assert "sigma(C, N)" in page
    assert (run_dir / EXPERT_TRACES).exists()


def test_per_iteration_fronts_from_the_cached_expert(run_dir: Path) -> None:
    """The trainer's wiring: judge against the cache, store fronts, the report draws them."""
    report_path = run_dir / "report.json"
    run = json.loads(report_path.read_text())
    config = Config.from_settings(run["config"])
    problem = make_problem(config.problem, **config.problem_kwargs)
    (run_dir / EXPERT_TRACES).unlink(missing_ok=True)  # an earlier test's report cached it
    simulated = expert_reference(run_dir, problem, max_starts=8, executor=IN_PROCESS)  # fills it
    assert (run_dir / EXPERT_TRACES).exists()
    no_expert = dataclasses.replace(problem, expert=_no_expert)
    reference = expert_reference(run_dir, no_expert, max_starts=8)  # from the cache
    np.testing.assert_array_equal(simulated.starts, judging_starts(problem.x0, 8))
    np.testing.assert_array_equal(reference.starts, simulated.starts)
    for cached, fresh in zip(reference.traces, simulated.traces, strict=True):
        np.testing.assert_array_equal(cached, fresh)
    np.testing.assert_array_equal(reference.front.points, simulated.front.points)
    policy = load_policy(run_dir / "policy.pt")
    front = learner_front(policy, reference.starts, problem)
    sigma = similarity_from_fronts(reference.front, front)
    # The same sigma from traces that STLMonitor records, one episode at a time in gym.make
    learner_traces = [monitored_episode(policy, problem, s).trace for s in reference.starts]
    expected = similarity(simulated.traces, learner_traces, problem.spec, problem.dt)
    assert sigma == pytest.approx(expected, rel=1e-9)
    for row in run["iterations"]:
        row["front"], row["sigma"] = front.to_dict(), sigma
    report_path.write_text(json.dumps(run))
    _recommit(run_dir, "report.json")  # the report reads a run as the trainer committed it
    assert ParetoFront.from_dict(run["iterations"][0]["front"]).points.shape == front.points.shape
    assert main([str(run_dir), *REPORT]) == 0
    assert (run_dir / PICTURES["fronts"]).stat().st_size > 1000


def _recommit(run_dir: Path, name: str) -> None:
    """Record the edited file ``name`` in the run's checkpoint, as a commit would."""
    path = run_dir / CHECKPOINT
    record = json.loads(path.read_text())
    record["files"][name] = hashlib.sha256((run_dir / name).read_bytes()).hexdigest()
    path.write_text(json.dumps(record))


def _no_expert(**env_kwargs: object) -> None:
    raise AssertionError("the expert's traces should have come from the cache")


def test_a_run_is_judged_once_for_the_page_with_its_typed_records(run_dir: Path) -> None:
    """judge_run: the final network against the expert on the run's judging starts, the
    run's own certificate, and its iterations as the trainer's typed records."""
    judged = judge_run(run_dir, executor=IN_PROCESS)
    report = json.loads((run_dir / "report.json").read_text())
    assert [dataclasses.asdict(r) for r in judged.iterations] == report["iterations"]
    assert all(isinstance(r, IterationReport) for r in judged.iterations)
    assert len(judged.learner_traces) == len(judged.reference.starts) == judged.config.judging
    assert judged.sigma == similarity_from_fronts(judged.reference.front, judged.front)
    assert judged.certificate.to_dict() == report["certificate"]
    assert len(judged.robustness) == judged.certificate.samples


def test_judging_starts_are_fixed_uniform_starts_of_x0() -> None:
    x0 = make_problem("FlyingRobot-v0").x0
    starts = judging_starts(x0, 8)
    assert starts.shape == (8, x0.dim) and x0.contains(starts).all()
    np.testing.assert_array_equal(starts, judging_starts(x0, 8))
    np.testing.assert_array_equal(judging_starts(x0, 5), starts[:5])  # fewer: the first ones
    certificate = uniform_starts(x0, 8, np.random.default_rng(HELD_OUT_SEED))
    assert not (starts[:, None] == certificate[None]).all(-1).any()  # not the certificate's


class _Hover:
    """A stand-in expert that never thrusts: cheap traces, for what the starts are."""

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.zeros(2), None


def test_runs_with_different_settings_are_judged_on_the_same_starts(tmp_path: Path) -> None:
    """sigma compares across learners: neither eps nor the seed changes the judging starts
    (they used to be the run's own epsilon-net)."""
    problem = dataclasses.replace(make_problem("FlyingRobot-v0"), expert=lambda **kw: _Hover())
    references = []
    for eps, seed in ((0.8, 0), (1.2, 1)):
        config = Config.from_settings(dict(eps=eps, seed=seed, n_jobs=1, progress=False))
        run = Run(config, tmp_path / f"eps{eps}", problem)
        run.state.policy = make_policy(config.policy, *problem.spaces)
        run.paper.judge(run.state.policy, IterationWork(1))
        references.append(run.paper._reference.starts)
    np.testing.assert_array_equal(*references)
    np.testing.assert_array_equal(references[0], judging_starts(problem.x0, 32))


def test_report_rejects_an_unfinished_directory(tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        main([str(tmp_path)])


def test_report_rejects_a_bad_scheduler_and_lets_a_bug_through(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import torch

    from trainers import report

    config = {"torch_threads": torch.get_num_threads()}  # main sets it: leave it as it is
    (tmp_path / "report.json").write_text(json.dumps({"config": config}))
    (tmp_path / "policy.pt").write_bytes(b"")
    (tmp_path / CHECKPOINT).write_text(json.dumps({"iteration": 1, "files": {}}))
    with pytest.raises(SystemExit) as stop:
        main([str(tmp_path), "--scheduler", "local:0"])
    assert stop.value.code == 2 and "'local:N' needs N >= 1" in capsys.readouterr().err

    def broken(scheduler: str | None, n_jobs: int) -> None:
        raise ValueError("boom")

    monkeypatch.setattr(report, "connect", broken)
    with pytest.raises(ValueError, match="boom"):  # a bug, not a bad --scheduler
        main([str(tmp_path), "--scheduler", "local"])


def test_fronts_legend_stays_readable_after_many_iterations(run_dir: Path, tmp_path: Path) -> None:
    from trainers.report import _labelled, plot_fronts

    run = json.loads((run_dir / "report.json").read_text())
    front = ParetoFront.from_dict(next(r["front"] for r in run["iterations"] if r.get("front")))
    history = [(k, front, 1.0 + 0.01 * abs(k - 12)) for k in range(1, 31)]
    assert _labelled(history) == {1, 12, 30}  # the first, the best (lowest sigma), the last
    spec = make_problem("FlyingRobot-v0").spec
    plot_fronts(tmp_path / "fronts.png", spec, front, front, 1.0, history)
    assert (tmp_path / "fronts.png").read_bytes().startswith(PNG_SIGNATURE)


def test_the_robustness_histogram_draws_the_finite_and_counts_the_rest(tmp_path: Path) -> None:
    # NaN: an episode that left the state box; +inf: a window that saw no sample.
    plot_robustness(tmp_path / "rho.png", np.array([np.nan, 1.0, -2.0, np.inf, 0.5]))
    plot_robustness(tmp_path / "none.png", np.array([np.nan, np.nan]))
    assert (tmp_path / "rho.png").stat().st_size > 0 and (tmp_path / "none.png").exists()
