"""The loop's state between iterations, and its checkpoint in the run directory."""

from __future__ import annotations

import dataclasses
import functools
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BasePolicy

from cegil_gym.errors import CheckpointError, ConfigurationError
from cegil_gym.problems import Problem
from trainers.certificate import Certificate
from trainers.config import Config
from trainers.dataset import Dataset
from trainers.iteration import IterationReport
from trainers.policies import load_policy, save_policy
from trainers.storage import CHECKPOINT, atomic_write, commit, load_checkpoint, stage, write_json


@dataclass
class LoopState:
    """What iteration k hands to iteration k + 1: D_k, N_k and what the run has seen.

    :param iteration: k, the last finished iteration (0 before the first).
    :param starts: every initial state simulated (epsilon-net, falsifier), for X0's coverage.
    :param visited: the state-grid cells the expert's traces and the rollouts passed through.
    :param history: one report per finished iteration.
    :param certificate: the current network's, once certified (its last look).
    :param looks: every certificate of the run, in order (:meth:`trainers.run.Run.certify`).
    :param sessions: one record per process that ran the loop (the first, then each
        ``--resume``): the iteration it went on from, the settings it changed and its host
        and libraries (:func:`trainers.environment.environment`).
    """

    dataset: Dataset
    starts: np.ndarray
    policy: BasePolicy | None = None
    iteration: int = 0
    visited: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    history: list[IterationReport] = field(default_factory=list)
    certificate: Certificate | None = None
    looks: list[Certificate] = field(default_factory=list)
    sessions: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def empty(cls, problem: Problem) -> LoopState:
        """The state before the first iteration: no data, no network."""
        obs, act = (space.shape[0] for space in problem.spaces)
        return cls(Dataset.empty(obs, act), np.zeros((0, problem.state_dim)))

    @property
    def status(self) -> str | None:
        """The last iteration's status, None before the first."""
        return self.history[-1].status if self.history else None

    def save(self, directory: Path, record: dict[str, Any]) -> None:
        """Checkpoint all or nothing: :meth:`stage` then :meth:`commit`."""
        self.commit(directory, self.stage(directory), record)

    def stage(self, directory: Path) -> dict[str, str]:
        """Write the dataset, the policy and the arrays beside their final names; their
        SHA-256 by name (:func:`trainers.storage.stage`)."""
        digests = {
            "dataset.npz": stage(directory, "dataset.npz", self.dataset.save),
            "state.npz": stage(directory, "state.npz", self._save_arrays),
        }
        if self.policy is not None:
            write = functools.partial(save_policy, self.policy)
            digests["policy.pt"] = stage(directory, "policy.pt", write)
        return digests

    def commit(self, directory: Path, digests: dict[str, str], record: dict[str, Any]) -> None:
        """Stage the report (with ``record``: the run's ``config`` and what else does not
        change between iterations), then commit it with the staged files in one step
        (:func:`trainers.storage.commit`): ``checkpoint.json`` records their SHA-256."""
        report = functools.partial(self._save_report, record=record)
        digests = {**digests, "report.json": stage(directory, "report.json", report)}
        commit(directory, digests, {"iteration": self.iteration, "status": self.status})

    def _save_arrays(self, path: Path) -> None:
        with atomic_write(path) as fh:
            np.savez(fh, starts=self.starts, visited=self.visited)

    def _save_report(self, path: Path, record: dict[str, Any]) -> None:
        write_json(
            path,
            {
                **record,
                "iterations": [dataclasses.asdict(r) for r in self.history],
                "certificate": self.certificate.to_dict() if self.certificate else None,
                "certificate_looks": [look.to_dict() for look in self.looks],
                "sessions": self.sessions,
            },
        )

    @classmethod
    def load(cls, directory: Path) -> tuple[LoopState, dict[str, Any]]:
        """The state of the run's last checkpoint, and the settings its report holds.

        Its files are those ``checkpoint.json`` records, checked by SHA-256
        (:func:`trainers.storage.load_checkpoint`).

        :raises CheckpointError: no checkpoint, a file that is not the checkpoint's, or a
            report that cannot be read.
        """
        checkpoint, report = read_report(directory)
        try:
            history = [IterationReport(**r) for r in report["iterations"]]
        except (KeyError, TypeError) as e:
            raise CheckpointError(f"{directory}/report.json is not a run's report: {e}") from e
        with np.load(directory / "state.npz") as arrays:
            starts, visited = arrays["starts"], arrays["visited"]
        policy = directory / "policy.pt"
        state = cls(
            dataset=Dataset.load(directory / "dataset.npz"),
            starts=starts,
            policy=load_policy(policy) if policy.exists() else None,
            iteration=checkpoint["iteration"],
            visited=visited,
            history=history,
            certificate=Certificate(**report["certificate"]) if report.get("certificate") else None,
            looks=[Certificate(**look) for look in report.get("certificate_looks", [])],
            sessions=report.get("sessions", []),  # none recorded before sessions were
        )
        return state, report["config"]


def read_report(directory: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """The last checkpoint's record and the run's ``report.json``, as the trainer committed
    them: every file of the checkpoint is checked by SHA-256 first
    (:func:`trainers.storage.load_checkpoint`), so that the ``policy.pt`` or ``dataset.npz``
    a command reads beside the report is of the same iteration, even after a kill mid-commit.

    :raises CheckpointError: no finished run there, a file not the checkpoint's, or a report
        that is not JSON with the run's ``config``.
    """
    checkpoint = load_checkpoint(directory)
    try:
        report = json.loads((directory / "report.json").read_text())
        report["config"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise CheckpointError(f"{directory}/report.json is not a run's report: {e}") from e
    return checkpoint, report


def run_config(directory: Path, report: dict[str, Any]) -> Config:
    """The settings the run in ``directory`` was made with, from its ``report.json``
    (sections, or the flat settings of runs made before there were sections).

    :raises CheckpointError: a config this version cannot read.
    """
    try:
        return Config.from_settings(report["config"])
    except (ConfigurationError, TypeError) as e:
        raise CheckpointError(f"{directory}/report.json's config cannot be read: {e}") from e


def saved_iteration(directory: Path) -> int | None:
    """The iteration of the last checkpoint committed in ``directory``, None before the first."""
    path = directory / CHECKPOINT
    return json.loads(path.read_text())["iteration"] if path.exists() else None
