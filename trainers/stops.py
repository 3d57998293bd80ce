"""Ctrl-C and SIGTERM end a run, also where Python swallows the KeyboardInterrupt they raise.

Python raises KeyboardInterrupt wherever the main thread happens to be when the signal's
handler runs, and a few places drop it: an exception in a finalizer is printed as "Exception
ignored in ..." and discarded (measured in CI: a Ctrl-C landing in ``tqdm.__del__``, which the
garbage collector ran in the middle of training, and the run went on to k_max, exit 4 instead
of 130). So the trainer's handler also remembers each signal, and :func:`check`, called at the
end of every phase of an iteration (:meth:`trainers.iteration.IterationWork.timed`), raises
the interrupt again: a swallowed stop still ends the run, before the iteration it landed in
is saved.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from cegil_gym.experts.nmpc import STOP_SIGNALS

_RECEIVED: list[int] = []
"""The stop signals received in the current :func:`stop_signals`, in order."""


@contextmanager
def stop_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise KeyboardInterrupt and are remembered (see the module docstring).
    SIGTERM then ends the run as Ctrl-C does: the last whole iteration kept, the expert's
    worker pool shut down (Python's default death by SIGTERM left the joblib workers running).
    A signal ignored when the run starts (SIGINT of a ``nohup`` job) stays ignored. Only the
    main thread can set handlers; elsewhere both signals keep theirs. What was received is
    forgotten on exit, so a run used afterwards in the same process is not stopped by it."""
    _RECEIVED.clear()
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    for s, handler in previous.items():
        if handler is not signal.SIG_IGN:
            signal.signal(s, _stop)
    try:
        yield
    finally:
        for s, handler in previous.items():
            if handler is not signal.SIG_IGN:
                signal.signal(s, handler)
        _RECEIVED.clear()


def _stop(signum: int, frame: Any) -> None:
    """The handler of both signals: remember it, and raise KeyboardInterrupt."""
    _RECEIVED.append(signum)
    raise KeyboardInterrupt


def check() -> None:
    """Raise KeyboardInterrupt if a stop signal came, wherever its first one went.

    :raises KeyboardInterrupt: SIGINT or SIGTERM was received in :func:`stop_signals`.
    """
    if _RECEIVED:
        raise KeyboardInterrupt


def terminated() -> bool:
    """Whether a SIGTERM (not only Ctrl-C) stopped the run."""
    return signal.SIGTERM in _RECEIVED
