"""The dataset of the CEGIL loop: the (observation, expert action) pairs the learner imitates."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from trainers.storage import atomic_write


@dataclass(frozen=True, eq=False)
class Dataset:
    """Samples of nominal (expert) traces: what the learner imitates.

    :param obs: observations (x, u_{k-1}), shape (N, obs_dim).
    :param actions: expert actions in the env's normalised units, shape (N, act_dim).
    :param traj_id: id of the trace each sample comes from, shape (N,); ids are global, so
        producers allocate new ones from :attr:`next_traj_id`.
    :param time: time in seconds of each sample on its trace, shape (N,).
    """

    obs: np.ndarray
    actions: np.ndarray
    traj_id: np.ndarray
    time: np.ndarray

    def __post_init__(self) -> None:
        fields = {
            "obs": np.asarray(self.obs, dtype=np.float64),
            "actions": np.asarray(self.actions, dtype=np.float64),
            "traj_id": np.asarray(self.traj_id),
            "time": np.asarray(self.time, dtype=np.float64),
        }
        for name, ndim in (("obs", 2), ("actions", 2), ("traj_id", 1), ("time", 1)):
            if fields[name].ndim != ndim:
                raise ValueError(f"Dataset.{name} must be {ndim}-D, got {fields[name].shape}")
        n = len(fields["obs"])
        lengths = {name: len(value) for name, value in fields.items()}
        if set(lengths.values()) != {n}:
            raise ValueError(f"Dataset fields differ in length: {lengths}")
        if not np.issubdtype(fields["traj_id"].dtype, np.integer) and n:
            raise ValueError(f"Dataset.traj_id must be integers, got {fields['traj_id'].dtype}")
        fields["traj_id"] = fields["traj_id"].astype(np.int64)
        for name in ("obs", "actions", "time"):
            if not np.isfinite(fields[name]).all():
                raise ValueError(f"Dataset.{name} has non-finite values")
        for name, value in fields.items():
            object.__setattr__(self, name, value)

    @classmethod
    def empty(cls, obs_dim: int, act_dim: int) -> Dataset:
        """The empty dataset D_0."""
        return cls(
            obs=np.zeros((0, obs_dim)),
            actions=np.zeros((0, act_dim)),
            traj_id=np.zeros(0, dtype=np.int64),
            time=np.zeros(0),
        )

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def next_traj_id(self) -> int:
        """A trace id not used in the dataset yet."""
        return int(self.traj_id.max()) + 1 if len(self) else 0

    def subset(self, index: np.ndarray) -> Dataset:
        """The samples at ``index`` (integer indices or a boolean mask), in that order."""
        return Dataset(self.obs[index], self.actions[index], self.traj_id[index], self.time[index])

    @staticmethod
    def concat(*datasets: Dataset) -> Dataset:
        """All samples of the datasets, in order (trace ids are kept, not renumbered)."""
        if not datasets:
            raise ValueError("Dataset.concat needs at least one dataset")
        return Dataset(
            obs=np.concatenate([d.obs for d in datasets]),
            actions=np.concatenate([d.actions for d in datasets]),
            traj_id=np.concatenate([d.traj_id for d in datasets]),
            time=np.concatenate([d.time for d in datasets]),
        )

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the dataset to an ``.npz`` file atomically."""
        with atomic_write(path) as fh:
            np.savez(fh, obs=self.obs, actions=self.actions, traj_id=self.traj_id, time=self.time)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Dataset:
        """Read a dataset written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as data:
            return cls(
                obs=data["obs"], actions=data["actions"], traj_id=data["traj_id"], time=data["time"]
            )
