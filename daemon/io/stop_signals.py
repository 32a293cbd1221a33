"""SIGTERM and SIGINT as an event the main thread waits on, in short slices.

The kernel hands a process-directed signal to any thread that does not block it: usually the
main thread, sometimes one of Zenoh's. CPython's C handler then only flags the signal, and the
Python handler runs when the main thread next returns to the interpreter. A main thread blocked
in ``Event.wait()`` without a deadline never returns, and the process ignores that SIGTERM (a
stage process did, about one start in a hundred). Waiting in slices bounds the delay to one slice.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable

SLICE_S = 0.1  # how late a signal that landed on another thread is acted on, at most


def on_stop_signals(action: Callable[[], None] | None = None) -> threading.Event:
    """Install SIGTERM/SIGINT handlers (main thread only) that set the returned event and run
    ``action``."""
    done = threading.Event()

    def handler(_signum: int, _frame: object) -> None:
        done.set()
        if action is not None:
            action()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return done


def wait_stop(done: threading.Event, timeout_s: float | None = None) -> bool:
    """``done.wait(timeout_s)`` from the main thread, returning to the interpreter every
    ``SLICE_S`` so a signal flagged by another thread runs its handler."""
    end = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        left = SLICE_S if end is None else min(SLICE_S, end - time.monotonic())
        if left <= 0:
            return done.is_set()
        if done.wait(left):
            return True


__all__ = ["SLICE_S", "on_stop_signals", "wait_stop"]
