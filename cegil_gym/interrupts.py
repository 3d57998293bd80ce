"""How Ctrl-C and SIGTERM end a run, everywhere: one module for the signals' handling.

A stop must end the run with the last whole iteration kept (exit 130, or 143 for SIGTERM),
wherever the main thread is when the signal comes. Three places lose it otherwise, and each
has its part here:

* the trainer (:func:`stop_signals`, :func:`check`, :func:`terminated`): Python raises
  KeyboardInterrupt wherever the main thread happens to be when the signal's handler runs, and
  a few places drop it: an exception in a finalizer is printed as "Exception ignored in ..."
  and discarded (measured in CI: a Ctrl-C landing in ``tqdm.__del__``, which the garbage
  collector ran in the middle of training, and the run went on to k_max, exit 4 instead of
  130). So the trainer's handler also remembers each signal, and :func:`check`, called at the
  end of every phase of an iteration (:meth:`trainers.iteration.IterationWork.timed`), raises
  the interrupt again: a swallowed stop still ends the run, before the iteration it landed in
  is saved;
* the expert's solves (:func:`interrupts_kept`): CasADi turns an interrupt into a failed solve
  or a RuntimeError;
* C code and Python's own machinery (:func:`as_keyboard_interrupt`), which turn it into a
  SystemError or a RuntimeError.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""The signals that end a run: Ctrl-C, and SIGTERM where the trainer turns it into Ctrl-C."""


@contextmanager
def interrupts_kept() -> Iterator[None]:
    """Ctrl-C during a solve ends the run, not only the solve.

    CasADi catches the KeyboardInterrupt that Python's SIGINT handler raises inside IPOPT's
    callbacks and returns a failed solve (its log says "KeyboardInterruptException"), which the
    ladder then retried: the interrupt was lost and the run's data changed. A signal that lands
    in one of CasADi's own function calls comes out as a RuntimeError instead, which the
    trainer reported as a crash (exit 1, not 130). Here each of :data:`STOP_SIGNALS` whose
    handler is Python's (SIGINT's default; SIGTERM's in the trainer) also remembers the signal,
    and the end of the solve, failed or not, raises KeyboardInterrupt again. Only the main
    thread can set handlers; a signal ignored or left to the OS (a joblib worker's SIGINT,
    SIGTERM outside the trainer) stays so.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    handled = {s: h for s in STOP_SIGNALS if callable(h := signal.getsignal(s))}

    def remember(signum: int, frame: Any) -> None:
        caught.append(signum)
        handled[signum](signum, frame)

    for s in handled:
        signal.signal(s, remember)
    try:
        yield
    except Exception as error:
        if caught:
            raise KeyboardInterrupt from error
        raise
    finally:
        for s, handler in handled.items():
            signal.signal(s, handler)
    if caught:
        raise KeyboardInterrupt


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


@contextmanager
def as_keyboard_interrupt() -> Iterator[None]:
    """Ctrl-C as a KeyboardInterrupt, also where C code or Python's own machinery turned it
    into a SystemError or a RuntimeError."""
    try:
        yield
    except (SystemError, RuntimeError) as e:
        if not _from_interrupt(e):
            raise
        raise KeyboardInterrupt from e


def _from_interrupt(error: BaseException | None) -> bool:
    """Whether ``error`` comes from Ctrl-C. A KeyboardInterrupt raised while C code (CasADi's
    array conversion, measured in CI) called back into Python surfaces as a SystemError; one
    raised in a class body that an import creates (torch imports ``torch._dynamo`` at the
    first optimizer, in iteration 1) surfaces as a RuntimeError from ``__set_name__``."""
    while error is not None:
        if isinstance(error, KeyboardInterrupt):
            return True
        error = error.__cause__ or error.__context__
    return False
