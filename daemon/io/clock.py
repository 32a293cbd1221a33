"""Absolute-deadline scheduling with the clock injected, so a test can step it.

``Deadlines`` keeps ``next += period``: a late tick does not shift the schedule, and ticks that
fell more than one period behind are counted as overruns and skipped (not run in a burst).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass
class Deadlines:
    period_s: float
    clock: Callable[[], float] = time.monotonic
    sleep: Callable[[float], None] = time.sleep
    next_s: float = field(default=float("nan"))
    ticks: int = 0
    overruns: int = 0
    last_lateness_s: float = 0.0

    def start(self) -> float:
        self.next_s = self.clock() + self.period_s
        return self.next_s

    def wait(self) -> float:
        """Sleep until the next deadline; return the lateness (s) of this wake-up."""
        if self.next_s != self.next_s:  # NaN: not started
            self.start()
        now = self.clock()
        if self.next_s > now:
            self.sleep(self.next_s - now)
            now = self.clock()
        lateness = now - self.next_s
        self.last_lateness_s = lateness
        self.ticks += 1
        self.next_s += self.period_s
        if now - self.next_s > 0:
            missed = int((now - self.next_s) // self.period_s) + 1
            self.overruns += missed
            self.next_s += missed * self.period_s
        return lateness

    def woken(self, now: float, lateness_s: float = 0.0) -> float:
        """A tick run before its deadline, at ``now``, because what it waits for arrived: the
        schedule restarts from it (the next deadline one period later); returns ``lateness_s``
        (how long the wake-up took after the arrival)."""
        self.last_lateness_s = lateness_s
        self.ticks += 1
        self.next_s = now + self.period_s
        return lateness_s
