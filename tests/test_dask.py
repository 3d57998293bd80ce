"""The expert on a Dask cluster: the serial run's dataset bit for bit, a killed worker loses
nothing, and start-up errors (no scheduler, no Dask) and Ctrl-C behave."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import shutil
import signal
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cegil_gym import executors
from cegil_gym.errors import ClusterError
from cegil_gym.executors import DaskExecutor, Executor, connect, local, local_workers
from cegil_gym.flying_robot.expert import FlyingRobotMPC
from cegil_gym.flying_robot.problem import flying_robot
from cegil_gym.problems import Problem, make_problem
from cegil_gym.rollout import RolloutOptions, rollout
from tests.conftest import TINY_RUN, assert_map_draws_lazily
from trainers.cegil import epsilon_net_data
from trainers.cegil_dagger import EXIT_CLUSTER, EXIT_INTERRUPTED
from trainers.cegil_dagger import main as trainer_main
from trainers.config import Config
from trainers.dagger import label_with_expert
from trainers.dataset import Dataset
from trainers.helpers import Helpers
from trainers.iteration import IterationWork
from trainers.judging import EXPERT_TRACES
from trainers.report import main as report_main
from trainers.state import LoopState

pytest.importorskip("distributed")
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module", autouse=True)
def _workers_import_this_checkout() -> Iterator[None]:
    """Worker processes inherit the environment: make them import this checkout's code."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
        yield


@pytest.fixture(scope="module")
def cluster(_workers_import_this_checkout: None) -> Iterator[DaskExecutor]:
    """A LocalCluster of two worker processes for the module."""
    with connect("local:2") as executor:
        yield executor


def _same_dataset(got: Dataset, want: Dataset) -> None:
    for name in ("obs", "actions", "traj_id", "time"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)


def test_scheduler_settings() -> None:
    assert (local_workers("local"), local_workers("local:3")) == (2, 3)
    assert local_workers("tcp://10.0.0.1:8786") is None
    assert local_workers("localhost:8786") is None  # an address, not local:N
    for bad in ("local:0", "local:two", "local:"):
        with pytest.raises(ValueError, match="needs N >= 1 worker processes"):
            Config.from_settings(dict(scheduler=bad))
    assert (
        Config.from_settings({"scheduler": "none"}).workers.scheduler is None
    )  # --resume without the saved cluster


def test_a_cluster_run_gives_the_serial_dataset(tiny_run, tmp_path: Path) -> None:
    """The tiny run (--n-jobs 1) again with --scheduler local:2: the same dataset, bit for bit."""
    serial, code = tiny_run
    assert (
        trainer_main([*TINY_RUN, "--scheduler", "local:2", "--output-dir", str(tmp_path)]) == code
    )
    (on_cluster,) = tmp_path.iterdir()
    _same_dataset(Dataset.load(on_cluster / "dataset.npz"), Dataset.load(serial / "dataset.npz"))
    # the expert's reference traces of sigma, simulated on the cluster too
    with np.load(on_cluster / EXPERT_TRACES) as got, np.load(serial / EXPERT_TRACES) as want:
        np.testing.assert_array_equal(got["states"], want["states"])


def _solvers_of(expert: FlyingRobotMPC) -> tuple[int, int]:
    return os.getpid(), id(expert._solvers)


def test_each_worker_builds_the_expert_once(cluster: DaskExecutor) -> None:
    tasks = [(FlyingRobotMPC(),)] * 8
    seen = list(cluster.map(_solvers_of, tasks)) + list(cluster.map(_solvers_of, tasks))
    solvers: dict[int, set[int]] = {}
    for pid, solver in seen:
        solvers.setdefault(pid, set()).add(solver)
    assert os.getpid() not in solvers  # every task ran in a worker process
    assert all(len(ids) == 1 for ids in solvers.values()), solvers  # one build per process


def test_a_map_on_the_cluster_draws_its_tasks_as_workers_free_up(cluster: DaskExecutor) -> None:
    """So that validation's early stop on a cluster starts no batch past its prefix."""
    assert_map_draws_lazily(cluster)


def _helpers(config: Config, directory: Path, executor: Executor | None = None) -> Helpers:
    """The run's helpers on ``executor``, by default its ``n_jobs`` processes."""
    executor = local(config.workers.n_jobs) if executor is None else executor
    return Helpers(make_problem(config.problem), config, directory, executor)


def test_dagger_labels_on_the_cluster(cluster: DaskExecutor, tmp_path: Path) -> None:
    config = Config.from_settings(dict(n_jobs=1, progress=False, output_dir=str(tmp_path)))
    serial, on_cluster = _helpers(config, tmp_path), _helpers(config, tmp_path, cluster)
    x0 = serial.problem.x0
    starts = np.random.default_rng(0).uniform(x0.low, x0.high, (3, 6))
    traces = rollout(serial.expert, serial.problem, starts, RolloutOptions(batched=False, steps=6))
    empty = LoopState.empty(serial.problem).dataset
    want = label_with_expert(serial, traces, empty, IterationWork(2))
    _same_dataset(label_with_expert(on_cluster, traces, empty, IterationWork(2)), want)


def test_report_runs_the_expert_at_a_scheduler_address(
    tiny_run, cluster: DaskExecutor, tmp_path: Path
) -> None:
    """``python -m trainers.report RUN --scheduler tcp://...`` re-simulates the expert's
    reference traces (their cache removed) on a running cluster: the same traces."""
    run_dir = Path(shutil.copytree(tiny_run[0], tmp_path / "run"))
    (run_dir / EXPERT_TRACES).unlink()
    address = cluster.client.scheduler.address
    assert report_main([str(run_dir), "--scheduler", address]) == 0  # the run's judging starts
    with np.load(run_dir / EXPERT_TRACES) as got, np.load(tiny_run[0] / EXPERT_TRACES) as want:
        np.testing.assert_array_equal(got["states"], want["states"])


def test_local_workers_keep_mallocs_default(cluster: DaskExecutor) -> None:
    """The nanny's MALLOC_TRIM_THRESHOLD_ slowed the expert by 15-25%: unset."""
    trim = cluster.client.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_")
    assert set(trim.values()) == {None}


class _DiesOnce:
    """The NMPC, except that its first solve in a worker process kills that process (kill -9),
    once per ``marker``: the first worker to create the marker file dies."""

    def __init__(self, marker: Path) -> None:
        self.expert, self.marker, self.parent = FlyingRobotMPC(), marker, os.getpid()

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        if os.getpid() != self.parent:
            try:
                os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL))
                os.kill(os.getpid(), signal.SIGKILL)
            except FileExistsError:
                pass
        return self.expert.predict(obs, state, episode_start, deterministic)


def _first_iteration(paper: Helpers) -> tuple[Dataset, IterationWork]:
    """simNominal from the epsilon-net, gridFilter: iteration 1's data and work."""
    work = IterationWork(1)
    return epsilon_net_data(paper, work), work


def test_a_killed_worker_loses_nothing(cluster: DaskExecutor, tmp_path: Path) -> None:
    eps = [1.0, 1.0, 1.2, 1.2, 1.6, 1.0]  # 3 x 2 x 1 x 1 = 6 starts over X0's free sides
    config = Config.from_settings(dict(eps=eps, n_jobs=1, progress=False, output_dir=str(tmp_path)))
    want, serial = _first_iteration(_helpers(config, tmp_path))
    paper = _helpers(config, tmp_path, cluster)
    paper.expert = _DiesOnce(tmp_path / "killed")
    got, work = _first_iteration(paper)
    assert (tmp_path / "killed").exists()  # a worker died mid-iteration
    _same_dataset(got, want)
    assert work.expert_solves == serial.expert_solves  # nothing lost, nothing counted twice


def test_an_unreachable_scheduler_fails_at_start_up(tmp_path: Path, capsys) -> None:
    with socket.socket() as s:  # a port that nothing listens on
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    with pytest.raises(SystemExit) as exit_:
        trainer_main([*TINY_RUN, "--scheduler", address, "--output-dir", str(tmp_path)])
    assert exit_.value.code == 2
    assert f"no Dask scheduler answers at {address}" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # no run directory, no work


def test_no_dask_names_the_extra(monkeypatch, tmp_path: Path, capsys) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
    with pytest.raises(ImportError, match=r"pip install 'cegil-gym\[dask\]'"), connect("local"):
        pass
    with pytest.raises(SystemExit) as exit_:
        trainer_main([*TINY_RUN, "--scheduler", "local", "--output-dir", str(tmp_path)])
    assert exit_.value.code == 2 and "cegil-gym[dask]" in capsys.readouterr().err


class _SlowInWorkers:
    """The NMPC, 0.2 s slower per solve in a worker process, which writes its pid to
    ``marker`` first: the trainer is then surely waiting on the cluster. The pid goes to a
    file of the worker's own and is renamed onto ``marker``, so that a reader (or a worker
    killed mid-write as the cluster closes) never leaves ``marker`` empty."""

    def __init__(self, marker: str, **env_kwargs: object) -> None:
        self.expert, self.marker, self.parent = FlyingRobotMPC(**env_kwargs), marker, os.getpid()

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        if os.getpid() != self.parent:
            own = Path(f"{self.marker}.{os.getpid()}")
            own.write_text(str(os.getpid()))
            os.replace(own, self.marker)
            time.sleep(0.2)
        return self.expert.predict(obs, state, episode_start, deterministic)


def slow_robot(marker: str) -> Problem:
    """``--problem tests.test_dask:slow_robot``: the flying robot with :class:`_SlowInWorkers`."""
    return dataclasses.replace(flying_robot(), expert=functools.partial(_SlowInWorkers, marker))


def test_ctrl_c_during_a_gather_stops_and_closes_the_cluster(tmp_path: Path, capsys) -> None:
    marker = tmp_path / "worker.pid"

    def interrupt_once_a_worker_solves() -> None:
        while not marker.exists():
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=interrupt_once_a_worker_solves, daemon=True).start()
    problem = ["--problem", "tests.test_dask:slow_robot", "--problem-kwargs",
               f'{{"marker": "{marker}"}}']  # fmt: skip
    runs = tmp_path / "runs"
    code = trainer_main([*TINY_RUN, *problem, "--scheduler", "local:2", "--output-dir", str(runs)])
    assert code == EXIT_INTERRUPTED and "interrupted" in capsys.readouterr().err
    worker = int(marker.read_text())
    with pytest.raises(ProcessLookupError):  # the LocalCluster's worker processes are gone
        os.kill(worker, 0)


def _sleep_then(index: int) -> int:
    time.sleep(0.2)
    return index


def _kill_the_worker(index: int) -> int:
    os._exit(1)


@contextlib.contextmanager
def _scheduler(workers: int, **config: object) -> Iterator[tuple[Any, DaskExecutor]]:
    """A LocalCluster of ``workers`` processes (its scheduler in this process) and an
    executor on it, with Dask ``config`` set while it runs."""
    import dask
    from distributed import Client, LocalCluster

    with (
        dask.config.set(config),
        LocalCluster(n_workers=workers, threads_per_worker=1, dashboard_address=":0") as local,
        Client(local, timeout=5) as client,
    ):
        yield local, DaskExecutor(client)


def test_a_scheduler_that_goes_away_ends_the_map_with_its_reason() -> None:
    with _scheduler(1) as (local, executor):
        results = executor.map(_sleep_then, [(i,) for i in range(50)])
        assert next(results) == 0
        local.close()
        with pytest.raises(ClusterError, match=r"the Dask scheduler at .* went away"):
            list(results)


def test_a_task_that_kills_its_workers_ends_the_map_with_its_reason() -> None:
    with (
        _scheduler(1, **{"distributed.scheduler.allowed-failures": 0}) as (_, executor),
        pytest.raises(ClusterError, match="a task killed every Dask worker that ran it"),
    ):
        list(executor.map(_kill_the_worker, [(0,)]))


def test_no_workers_ends_the_trainer_with_the_reason_and_code_5(
    tmp_path: Path, capsys, monkeypatch
) -> None:
    """A cluster that has no worker: the run ends after NO_WORKERS_TIMEOUT, exit 5, and says
    what is kept (nothing, before the first iteration's end), not a traceback."""
    monkeypatch.setattr(executors, "NO_WORKERS_TIMEOUT", 2.0)
    with _scheduler(0) as (local, _):
        address = local.scheduler_address
        code = trainer_main([*TINY_RUN, "--scheduler", address, "--output-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == EXIT_CLUSTER
    assert "has had no worker for 2 s; no iteration had finished; start the run again" in err
