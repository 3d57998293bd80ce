"""Where the expert's closed loops run: joblib's worker processes here, or a Dask cluster.

An :class:`Executor` runs a function over tasks on worker processes and yields the results in
task order: :data:`IN_PROCESS` here, :class:`JoblibExecutor` on this machine's processes,
:class:`DaskExecutor` on a cluster; :func:`connect` picks one from a command's ``--scheduler``
and ``--n-jobs``. :func:`cegil_gym.rollout.rollout` hands it chunks of starts (``executor=``),
DAgger's labelling hands it traces. The worker kinds run again the tasks of a worker process
that dies, and since each expert trace depends only on its start and previous action (its
first solve is cold), a re-run task, or a task run on another machine, gives the same traces
bit for bit::

    with connect("tcp://host:8786") as executor:  # or "local:4": 4 processes on this machine
        traces = rollout(expert, problem, starts, RolloutOptions(batched=False), executor=executor)

A task carries the pickled expert; an NMPC expert pickles as its configuration and a process
builds its solvers once (:meth:`cegil_gym.experts.nmpc.NMPC.__setstate__`), so a worker builds
each expert once, not once per task, and no warm start travels with it.

Dask's nanny sets ``MALLOC_TRIM_THRESHOLD_=65536`` in its workers, which slows the expert
(docs/design.md, "Why the defaults are what they are"); a LocalCluster started here unsets it,
workers started by hand need a Dask config file with
``distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_: null``.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import CancelledError
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, TypeVar

from cegil_gym.errors import ClusterError, ConfigurationError, MissingExtraError

if TYPE_CHECKING:
    from distributed import Client

T = TypeVar("T")
WORKER_RETRIES = 2
"""How often the tasks of a dead joblib worker process are run again before the map fails
(Dask's own limit is the scheduler's ``distributed.scheduler.allowed-failures``, 3)."""
CONNECT_TIMEOUT = 5.0
"""Seconds to wait for a Dask scheduler at start-up before giving up."""
DASK_AHEAD = 4
"""Tasks per worker submitted ahead of the results read (as ``rollout`` splits its work)."""
LOCAL_WORKERS = 2
"""Worker processes of ``--scheduler local``."""
_PRE_SPAWN_ENVIRON = "distributed.nanny.pre-spawn-environ"
_LOCAL = re.compile(r"local(?::(.*))?")


class Executor(Protocol):
    """Worker processes that run tasks and give back their results in order."""

    @property
    def workers(self) -> int:
        """How many tasks run at once."""

    @property
    def task_size(self) -> int:
        """Fewest traces a task should hold, so that scheduling stays a small share of it."""

    def map(self, fn: Callable[..., T], tasks: Iterable[tuple[Any, ...]]) -> Iterator[T]:
        """``fn(*task)`` of each task on the workers, yielded in task order.

        ``tasks`` is drawn from as workers free up, a few tasks per worker ahead of the
        results read, so an iterable that ends early ends the map without running the rest.
        """


@dataclass(frozen=True)
class InProcess:
    """Every task in this process, one after another: no worker to start, nothing pickled
    (``--n-jobs 1``; a stateful policy keeps its state from task to task)."""

    workers: ClassVar[int] = 1
    task_size: ClassVar[int] = 1

    def map(self, fn: Callable[..., T], tasks: Iterable[tuple[Any, ...]]) -> Iterator[T]:
        return (fn(*task) for task in tasks)


IN_PROCESS = InProcess()
"""The executor that runs everything here, every function's default."""


@dataclass(frozen=True)
class JoblibExecutor:
    """``n_jobs`` loky worker processes on this machine (joblib)."""

    n_jobs: int
    task_size: ClassVar[int] = 1

    @property
    def workers(self) -> int:
        return max(self.n_jobs, 1)  # joblib's -1 (every core) counts as one, as it always did

    def map(self, fn: Callable[..., T], tasks: Iterable[tuple[Any, ...]]) -> Iterator[T]:
        """A worker process that dies (killed, out of memory) breaks joblib's pool; the tasks
        drawn but not yet returned run again on a fresh pool, then the rest, up to
        ``WORKER_RETRIES`` times. joblib draws tasks lazily (its ``pre_dispatch``)."""
        from joblib import Parallel, delayed
        from joblib._parallel_backends import LokyBackend
        from joblib.externals.loky.process_executor import BrokenProcessPool

        source = iter(tasks)
        unfinished: deque[tuple[Any, ...]] = deque()  # drawn, not yet returned, in order

        def jobs() -> Iterator[Any]:
            for task in list(unfinished):  # a dead pool's tasks first (none on attempt 0)
                yield delayed(fn)(*task)
            for task in source:  # drawn from joblib's dispatch thread: deque is thread-safe
                unfinished.append(task)
                yield delayed(fn)(*task)

        for attempt in range(WORKER_RETRIES + 1):
            try:
                backend = LokyBackend(initializer=exit_with_parent, initargs=(os.getpid(),))
                parallel = Parallel(n_jobs=self.n_jobs, return_as="generator", backend=backend)
                for result in parallel(jobs()):
                    unfinished.popleft()
                    yield result
                return
            except BrokenProcessPool as e:
                if attempt == WORKER_RETRIES:
                    raise
                print(
                    f"a worker process died ({type(e).__name__}); running the "
                    f"{len(unfinished)} tasks it left unfinished again, then the rest",
                    file=sys.stderr,
                    flush=True,
                )


def exit_with_parent(parent: int) -> None:
    """A worker process's initializer: end the worker once ``parent``, the trainer, is gone.

    loky keeps idle workers for minutes (its idle timeout), and a trainer killed by SIGKILL
    (an OOM killer, a batch system) cannot end them; the worker is then re-parented, which a
    daemon thread sees within :data:`WATCH_POLL` seconds.
    """

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(WATCH_POLL)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


WATCH_POLL = 1.0
"""Seconds between two looks of the watching threads: a worker's at the trainer that started
it (:func:`exit_with_parent`), a Dask map's at the cluster's workers (:class:`_NoWorkersWatch`)."""


class DaskExecutor:
    """The worker processes of a Dask cluster, through a connected ``distributed.Client``.

    When a worker dies, the scheduler gives its tasks to the others (up to its
    ``allowed-failures``); a KeyboardInterrupt while waiting cancels the tasks not yet done.
    """

    task_size: ClassVar[int] = 4
    """Traces a task: enough that a task's overhead on the cluster stays a few percent of its
    solves, few enough that 4 tasks per worker balance the load (docs/design.md, "Why the
    defaults are what they are")."""

    def __init__(self, client: Client) -> None:
        self.client = client
        self.address = client.scheduler.address  # for messages once the scheduler is gone

    @property
    def workers(self) -> int:
        return max(1, len(self.client.nthreads()))

    def map(self, fn: Callable[..., T], tasks: Iterable[tuple[Any, ...]]) -> Iterator[T]:
        """Up to :data:`DASK_AHEAD` tasks per worker submitted at a time, one more as each
        finishes; the results in task order. On exit the tasks not yet done are cancelled.

        :raises ClusterError: the scheduler went away, a task's workers were killed more
            often than the scheduler allows (``KilledWorker``), or the cluster has had no
            worker for :data:`NO_WORKERS_TIMEOUT` seconds (the tasks would wait forever).
        """
        from distributed import KilledWorker, as_completed

        source = iter(tasks)
        pending: deque[Any] = deque()  # submitted futures, in task order
        finished = as_completed()

        def submit(count: int) -> None:
            for task in itertools.islice(source, count):
                key = f"{fn.__name__}-{uuid.uuid4().hex}"
                pending.append(self.client.submit(_one_at_a_time, fn, *task, key=key))
                finished.add(pending[-1])

        watchdog = _NoWorkersWatch(self.client, pending)
        try:
            submit(DASK_AHEAD * self.workers)
            watchdog.start()
            for _ in finished:
                submit(1)
                while pending and pending[0].done():
                    yield pending.popleft().result()
        except KilledWorker as e:
            raise ClusterError(
                f"a task killed every Dask worker that ran it ({e}): the workers may run out "
                "of memory or crash in the expert"
            ) from e
        except (CancelledError, OSError) as e:
            if watchdog.gave_up:
                raise ClusterError(
                    f"the Dask cluster at {self.address} has had no worker "
                    f"for {NO_WORKERS_TIMEOUT:g} s"
                ) from e
            raise ClusterError(
                f"the Dask scheduler at {self.address} went away ({type(e).__name__}: {e})"
            ) from e
        finally:
            watchdog.stop()
            with contextlib.suppress(Exception):  # a scheduler that is gone cancels nothing
                self.client.cancel(list(pending))


NO_WORKERS_TIMEOUT = 120.0
"""Seconds a Dask map waits while the cluster has no worker (all died, none started yet)
before it gives up: long enough for a batch system to start or replace workers."""


class _NoWorkersWatch:
    """A daemon thread that cancels a map's futures once the cluster has had no worker for
    :data:`NO_WORKERS_TIMEOUT` seconds, so that the map ends instead of waiting forever."""

    def __init__(self, client: Client, pending: deque[Any]) -> None:
        self.client, self.pending = client, pending
        self.gave_up = False
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="no-workers", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._done.set()

    def _watch(self) -> None:
        since = None
        while not self._done.wait(WATCH_POLL):
            try:
                workers = len(self.client.nthreads())
            except Exception:  # the scheduler is gone: the map sees that itself
                return
            since = None if workers else since or time.monotonic()
            if since is not None and time.monotonic() - since > NO_WORKERS_TIMEOUT:
                self.gave_up = True
                self.client.cancel(list(self.pending), reason="no workers")
                return


_SOLVER_LOCK = threading.Lock()


def _one_at_a_time(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)``, one call at a time in a worker process: unpickled experts share their
    solvers (IPOPT with MUMPS is not thread-safe), and a Dask worker may run several threads."""
    with _SOLVER_LOCK:
        return fn(*args)


def local(n_jobs: int) -> Executor:
    """Where ``--n-jobs N`` runs work: in this process for 1, else N loky worker processes
    (joblib's -1: one per core)."""
    return IN_PROCESS if n_jobs == 1 else JoblibExecutor(n_jobs)


def local_workers(scheduler: str) -> int | None:
    """N of ``local`` (the default, :data:`LOCAL_WORKERS`) or ``local:N``; None for an address.

    :raises ConfigurationError: ``local:N`` with N not a whole number >= 1.
    """
    match = _LOCAL.fullmatch(scheduler)
    if match is None:
        return None
    count = match.group(1)
    if count is None:
        return LOCAL_WORKERS
    if not (re.fullmatch("[0-9]+", count) and int(count) >= 1):
        raise ConfigurationError(
            f"scheduler 'local:N' needs N >= 1 worker processes, got {scheduler!r}"
        )
    return int(count)


@contextmanager
def connect(
    scheduler: str | None, n_jobs: int = 1, timeout: float = CONNECT_TIMEOUT
) -> Iterator[Executor]:
    """Where a command's parallel work runs, from its ``--scheduler`` and ``--n-jobs``: a
    :class:`DaskExecutor` on the cluster at ``scheduler``, closed on exit; without one,
    :func:`local` ``(n_jobs)``.

    :param scheduler: an address (``tcp://host:8786``), or ``local`` / ``local:N`` for a
        LocalCluster of N single-threaded worker processes on this machine, started here and
        closed on exit; None: this machine's processes, ``n_jobs`` of them.
    :param n_jobs: worker processes without a scheduler (1: this process).
    :param timeout: seconds to wait for the scheduler.
    :raises MissingExtraError: Dask is not installed (naming the extra that installs it).
    :raises ConnectionError: no scheduler answers at ``scheduler`` within ``timeout``.
    """
    if scheduler is None:
        yield local(n_jobs)
        return
    workers = local_workers(scheduler)
    try:
        import dask
        from distributed import Client, LocalCluster
    except ImportError as e:
        raise MissingExtraError(
            f"--scheduler {scheduler} needs Dask: pip install 'cegil-gym[dask]' ({e})"
        ) from e
    with ExitStack() as stack:
        if workers is None:
            address: Any = scheduler
        else:
            # The nanny's MALLOC_TRIM_THRESHOLD_ slows the solves (module docstring); None
            # unsets it. The dashboard on any free port: two runs on one machine must not collide.
            with dask.config.set({f"{_PRE_SPAWN_ENVIRON}.MALLOC_TRIM_THRESHOLD_": None}):
                address = stack.enter_context(
                    LocalCluster(n_workers=workers, threads_per_worker=1, dashboard_address=":0")
                )
        try:
            client = stack.enter_context(Client(address, timeout=timeout))
        except OSError as e:  # distributed's "Timed out trying to connect" (TimeoutError too)
            raise ConnectionError(
                f"no Dask scheduler answers at {scheduler} (waited {timeout:g} s): {e}"
            ) from e
        _describe(client, scheduler)
        yield DaskExecutor(client)


def _describe(client: Client, scheduler: str) -> None:
    """One line on the cluster; a warning when it has no workers yet, or threaded ones."""
    nthreads = client.nthreads()
    print(f"the expert runs on the Dask cluster at {client.scheduler.address}: "
          f"{len(nthreads)} worker processes", flush=True)  # fmt: skip
    if not nthreads:
        print(f"the Dask scheduler at {scheduler} has no workers yet; tasks wait for one",
              file=sys.stderr, flush=True)  # fmt: skip
    threaded = sorted(w for w, n in nthreads.items() if n > 1)
    if threaded:
        print(
            f"Dask workers {', '.join(threaded)} run several threads but solve one task at a "
            "time (the expert's solvers are not thread-safe): start them with "
            "`dask worker ADDRESS --nworkers N --nthreads 1`",
            file=sys.stderr,
            flush=True,
        )
