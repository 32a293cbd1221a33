"""Absolute-deadline scheduling with an injected clock."""

import pytest

from daemon.io.clock import Deadlines


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0
        self.delays: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


def test_deadlines_do_not_drift_and_overruns_are_counted_and_skipped() -> None:
    clk = FakeClock()
    d = Deadlines(0.030, clock=clk, sleep=clk.sleep)
    d.start()
    wakes = []
    for i in range(5):
        d.wait()
        wakes.append(round(clk.t - 100.0, 9))
        clk.t += 0.005  # work of the tick
    assert wakes == [0.03, 0.06, 0.09, 0.12, 0.15]
    assert d.overruns == 0
    clk.t += 0.100  # a stall: wakes at 0.255 for the 0.18 deadline
    late = d.wait()
    assert late == pytest.approx(0.075) and d.overruns == 2  # 0.21 and 0.24 were skipped
    d.wait()
    assert round(clk.t - 100.0, 9) == 0.27  # back on the original grid, not bursting
