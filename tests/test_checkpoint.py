"""Checkpoints are all or nothing: a kill anywhere in ``Run.save`` leaves one whole iteration."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from trainers import storage
from trainers.cegil_dagger import EXIT_INTERRUPTED, _interrupted
from trainers.cegil_dagger import main as cegil_main
from trainers.evaluate import main as evaluate_main
from trainers.export import main as export_main
from trainers.falsify.__main__ import main as falsify_main
from trainers.policies import save_policy
from trainers.report import main as report_main
from trainers.run import Run
from trainers.storage import CHECKPOINT


def _copy(tiny_run: tuple[Path, int], tmp_path: Path, name: str = "run") -> Path:
    return Path(shutil.copytree(tiny_run[0], tmp_path / name))


def _snapshot(run: Run) -> dict[str, Any]:
    """What a resume reloads, in comparable form."""
    return {
        "iteration": run.state.iteration,
        "history": [r.iteration for r in run.state.history],
        "dataset": run.state.dataset.obs.tolist(),
        "starts": run.state.starts.tolist(),
        "weights": [p.detach().sum().item() for p in run.state.policy.parameters()],
    }


def _next_iteration(run: Run) -> None:
    """Change every part of the checkpoint, as the next iteration would."""
    run.state.iteration += 1
    run.state.history.append(
        dataclasses.replace(run.state.history[-1], iteration=run.state.iteration)
    )
    run.state.dataset = run.state.dataset.subset(np.arange(len(run.state.dataset) // 2))
    run.state.starts = run.state.starts[:1]
    with torch.no_grad():
        for p in run.state.policy.parameters():
            p.add_(1.0)


class _Killed(BaseException):
    """The kill: not an Exception, so no handler of the code under test catches it."""


def test_a_kill_anywhere_in_save_leaves_one_whole_iteration(
    tiny_run: tuple[Path, int], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Killed before each of its file moves in turn, save leaves either the old iteration or
    the new one, each whole, never the new dataset beside the old policy and report."""
    run = Run.resume(_copy(tiny_run, tmp_path), {})
    old = _snapshot(run)
    _next_iteration(run)
    new = _snapshot(run)
    replace, resumed = os.replace, []
    for kill_at in range(100):
        run.dir = _copy(tiny_run, tmp_path, f"kill{kill_at}")
        moves = itertools.count()

        def killed(*args: Any, moves: Iterator[int] = moves, kill_at: int = kill_at) -> None:
            if next(moves) == kill_at:
                raise _Killed
            replace(*args)

        monkeypatch.setattr(os, "replace", killed)
        try:
            run.save()
            finished = True
        except _Killed:
            finished = False
        monkeypatch.setattr(os, "replace", replace)
        resumed.append(_snapshot(Run.resume(run.dir, {})))
        assert resumed[-1] in (old, new), f"killed before move {kill_at}: a mixed checkpoint"
        if finished:
            break
    assert resumed[0] == old and resumed[-1] == new
    assert kill_at >= 5  # dataset, state, policy, report, then the commit and the moves


def test_a_file_of_another_iteration_is_refused_by_name(
    tiny_run: tuple[Path, int], tmp_path: Path
) -> None:
    directory = _copy(tiny_run, tmp_path)
    run = Run.resume(directory, {})
    run.state.dataset.subset(np.arange(3)).save(directory / "dataset.npz")  # not the checkpoint's
    with pytest.raises(ValueError, match=r"dataset\.npz differs from the file .* two iterations"):
        Run.resume(directory, {})


def test_commands_refuse_a_policy_of_another_iteration(
    tiny_run: tuple[Path, int], tmp_path: Path, capsys
) -> None:
    """evaluate, export, report and falsify read a run as the trainer committed it: a
    policy.pt that is not the checkpoint's (a kill mid-commit, an edit) is named, exit 2."""
    directory = _copy(tiny_run, tmp_path)
    run = Run.resume(directory, {})
    policy = run.state.policy
    with torch.no_grad():
        next(policy.parameters()).add_(1.0)
    save_policy(policy, directory / "policy.pt")
    for main in (evaluate_main, export_main, report_main, falsify_main):
        with pytest.raises(SystemExit) as stop:
            main([str(directory)])
        assert stop.value.code == 2, main
        assert "policy.pt differs from the file" in capsys.readouterr().err, main


def test_a_resume_changes_only_what_does_not_change_an_iteration(
    tiny_run: tuple[Path, int], tmp_path: Path, capsys
) -> None:
    """--seed, --state-eps, --problem... mid-run would mix two runs: refused by flag, exit 2.
    The settings a resume may change are recorded with the iteration they apply from."""
    directory = _copy(tiny_run, tmp_path)
    saved = json.loads((directory / "report.json").read_text())
    first = saved["sessions"][0]
    assert first["from_iteration"] == 1 and first["overrides"] == {}
    assert first["environment"]["libraries"]["torch"] and first["environment"]["torch_threads"]
    for flags, named in (
        (["--seed", "7"], "--seed cannot change on --resume"),
        (["--state-eps", "0.3"], "--state-eps cannot change"),
        (["--problem", "AdaptiveCruise-v0"], "--problem"),
        (["--certificate", "50"], "--certificate cannot change"),
    ):
        with pytest.raises(SystemExit) as stop:
            cegil_main(["--resume", str(directory), *flags])
        assert stop.value.code == 2 and named in capsys.readouterr().err, flags
    k = saved["iterations"][-1]["iteration"]
    # a setting given at its saved value changes nothing, and passes
    run = Run.resume(directory, {"k_max": k + 3, "seed": saved["config"]["seed"]})
    run.save()
    sessions = json.loads((directory / "report.json").read_text())["sessions"]
    assert len(sessions) == 2 and sessions[0] == first
    assert sessions[1]["from_iteration"] == k + 1 and sessions[1]["overrides"] == {"k_max": k + 3}


def test_ctrl_c_just_after_the_replace_stays_a_ctrl_c(tmp_path: Path, monkeypatch) -> None:
    """The temporary file is gone once replaced: the interrupt, not a FileNotFoundError."""
    replace = os.replace

    def replace_then_interrupt(src, dst):
        replace(src, dst)
        raise KeyboardInterrupt

    monkeypatch.setattr(storage.os, "replace", replace_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        storage.write_json(tmp_path / "a.json", {"new": 1})
    assert json.loads((tmp_path / "a.json").read_text()) == {"new": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_a_checkpoint_from_before_the_hashes_still_resumes(
    tiny_run: tuple[Path, int], tmp_path: Path
) -> None:
    directory = _copy(tiny_run, tmp_path)
    record = json.loads((directory / CHECKPOINT).read_text())
    old = {"iteration": record["iteration"], "status": record["status"]}
    (directory / CHECKPOINT).write_text(json.dumps(old))
    run = Run.resume(directory, {})
    assert run.state.iteration == record["iteration"] and len(run.state.dataset) > 0
    run.save()  # the next checkpoint has its hashes
    assert "files" in json.loads((directory / CHECKPOINT).read_text())


def test_ctrl_c_before_the_first_commit_says_nothing_was_saved(
    tiny_run: tuple[Path, int], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Iteration 1 recorded but its checkpoint not committed: there is nothing to resume."""
    run = Run.resume(_copy(tiny_run, tmp_path), {})
    run.dir = tmp_path / "new"
    run.dir.mkdir()
    run.state.history = run.state.history[:1]
    assert _interrupted(run, resumed=False) == EXIT_INTERRUPTED
    assert "nothing was saved" in capsys.readouterr().err and not run.dir.exists()
