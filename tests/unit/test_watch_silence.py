"""`nanoalign watch`'s silence rule on an injected clock: a lost daemon is said once per
silence, and its return is said with how long it was gone."""

from __future__ import annotations

import pytest

from daemon.io.ctl import SilenceWatch


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_a_silence_is_said_once_and_the_return_with_its_length() -> None:
    clock = Clock()
    w = SilenceWatch(5.0, clock=clock)
    clock.t += 60
    assert not w.check()  # never heard: the start-up rule (exit 2) covers that, not this one
    assert w.heard() is None
    clock.t += 4.9
    assert not w.check()
    clock.t += 0.2
    assert w.check() and w.silent
    for _ in range(3):  # minutes more of silence: said once only
        clock.t += 60
        assert not w.check()
    assert w.heard() == pytest.approx(185.1)  # back: silent since it was last heard, at t = 160
    assert not w.silent and w.heard() is None  # and only once


def test_each_silence_is_its_own() -> None:
    clock = Clock()
    w = SilenceWatch(2.0, clock=clock)
    w.heard()
    said = []
    for step in range(40):  # heard for 10 s, silent for 10 s, heard again, silent again
        clock.t += 0.5
        heard = step < 20 or 30 <= step < 32
        back = w.heard() if heard else None
        if back is not None:
            said.append(("back", round(back, 1)))
        if w.check():
            said.append(("lost", step))
    assert said == [("lost", 23), ("back", 5.5), ("lost", 35)]
