"""Interruptions that keep the work: SIGTERM (a scheduler's stop) and SIGINT (Ctrl-C) as requests.

Two behaviours, one per kind of job:

* ``stop_requests`` (``pcflow train``): a signal only *asks* to stop. The training loop finishes
  its step, writes a checkpoint and returns; a second signal stops at once (the signal's default
  action), which damages nothing, since every checkpoint is written under a temporary name and
  renamed whole.
* ``raise_on_signals`` (every other job): a signal raises ``Interrupted`` in the main
  thread, so the job unwinds through its ``finally`` blocks (temporary files removed, worker pools
  stopped) and the command line prints one line instead of a traceback. What such a job finished is
  kept on disk (whole episodes, whole reports), and rerunning the same command resumes.

Either way the process exits with the shell's convention for a signal: ``128 + signum`` (130 for
SIGINT, 143 for SIGTERM). Handlers can only be installed from the main thread; elsewhere both
context managers change nothing.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator
from dataclasses import dataclass

__all__ = ["STOP_SIGNALS", "Interrupted", "StopRequest", "exit_code", "raise_if_interrupted", "raise_on_signals",
           "received_signal", "signal_name", "stop_requests"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name


def exit_code(signum: int) -> int:
    """The shell's exit status of a process stopped by ``signum``."""
    return 128 + int(signum)


class Interrupted(BaseException):  # noqa: N818 (a BaseException like KeyboardInterrupt, which it stands beside)
    """A job stopped by ``signum``; a ``BaseException`` so that ``except Exception`` does not swallow it."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"interrupted by {signal_name(signum)}")
        self.signum = signum


@dataclass
class StopRequest:
    """Set by the first stop signal: ``signum`` (None until one arrives)."""

    signum: int | None = None

    def __bool__(self) -> bool:
        return self.signum is not None


@contextlib.contextmanager
def _handlers(handler) -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {signum: signal.signal(signum, handler) for signum in STOP_SIGNALS}
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


@contextlib.contextmanager
def stop_requests() -> Iterator[StopRequest]:
    """SIGINT and SIGTERM set the yielded ``StopRequest``; a second one stops the process at once."""
    request = StopRequest()

    def ask(signum, frame) -> None:
        if request:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
        request.signum = signum

    with _handlers(ask):
        yield request


#: the signals ``raise_on_signals`` received: an exception raised from a handler can be swallowed (raised
#: inside a ``__del__``, or turned into another error by a C extension's import), so it is also kept here
_received: list[int] = []


def received_signal() -> int | None:
    """The stop signal received inside the current ``raise_on_signals`` block, if any."""
    return _received[-1] if _received else None


def raise_if_interrupted() -> None:
    """Raise ``Interrupted`` if a stop signal arrived (call it between a job's items, where stopping is safe):
    the handler's own exception may have been swallowed where it landed."""
    if _received:
        raise Interrupted(_received[-1])


@contextlib.contextmanager
def raise_on_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise ``Interrupted`` in the main thread for the ``with`` block (and are
    remembered: ``received_signal``, ``raise_if_interrupted``)."""

    def interrupt(signum, frame) -> None:
        signal.signal(signum, signal.SIG_DFL)  # a second signal while unwinding stops at once
        _received.append(signum)
        raise Interrupted(signum)

    _received.clear()
    with _handlers(interrupt):
        yield
