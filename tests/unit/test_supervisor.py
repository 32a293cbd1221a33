"""The supervisor without sockets: confirmation, dropped and refused commands, stall, timeouts."""

from __future__ import annotations

from dataclasses import dataclass, replace

import pytest

from daemon.io.daemon_config import FaultConfig
from daemon.supervisor import Fault, Pending, Ready, Supervisor

NS = 1_000_000_000


@dataclass(frozen=True)
class State:
    stamp_ns: int = 10 * NS
    cmd_seq: int = -1
    output_v: tuple[float, float] = (0.0, 0.0)
    counts: tuple[int, int] = (0, 0)
    fault: str = ""
    at_min: tuple[bool, bool] = (False, False)
    at_max: tuple[bool, bool] = (False, False)


@dataclass(frozen=True)
class Drop:
    kind: str
    message: str


def _none(_seq):
    return None


def _check(sup, state=State(), now=10.0, alive=True, frame_age=None, dropped=_none):
    return sup.check(now, int(now * NS), state, alive, frame_age, dropped)


def test_no_state_or_no_token_is_stage_gone() -> None:
    sup = Supervisor(FaultConfig())
    assert "not responding" in _check(sup, state=None).reason
    assert _check(sup, alive=False) == Fault("stage gone (no liveliness token)")
    assert "no state for 0.60 s" in _check(sup, state=State(stamp_ns=int(9.4 * NS))).reason


def test_a_pulse_counts_once_a_state_confirms_it() -> None:
    sup = Supervisor(FaultConfig())
    sup.sent(5, 10.0, (0, 0), moves=True)
    assert _check(sup, State(cmd_seq=4)) == Pending()
    assert _check(sup, State(cmd_seq=5, output_v=(0.4, 0.0))) == Pending()  # still driving
    assert _check(sup, State(cmd_seq=5, counts=(12, 0), stamp_ns=10 * NS + 5), now=10.02) == Ready(confirmed=True)
    assert sup.confirmed_stamp_ns == 10 * NS + 5 and sup.confirmed_at_s == 10.02
    assert _check(sup, State(cmd_seq=5, counts=(12, 0))) == Ready(confirmed=False)


def test_motion_without_a_command_of_ours_is_foreign() -> None:
    sup = Supervisor(FaultConfig(foreign_motion_counts=2))
    assert _check(sup, State(counts=(100, 0))) == Ready()  # the first state at rest arms the watch
    assert _check(sup, State(counts=(102, -1))) == Ready()  # within the scale's own noise
    f = _check(sup, State(counts=(140, 0)))
    assert isinstance(f, Fault) and "moved (+40, +0) counts without a command from this daemon" in f.reason
    sup.clear(now_s=10.0)  # a stop: the pulse in flight may still finish
    assert sup.foreign_motion(10.05, State(counts=(160, 0))) is None
    assert sup.foreign_motion(10.2, State(counts=(160, 0))) is None  # re-armed at rest
    assert "moved (+9, +0)" in sup.foreign_motion(10.3, State(counts=(169, 0)))


def test_an_unconfirmed_command_faults_after_the_timeout_and_says_what_the_stage_reported() -> None:
    sup = Supervisor(FaultConfig(command_timeout_s=0.5))
    sup.sent(7, 10.0)
    assert _check(sup, State(cmd_seq=6), now=10.4) == Pending()
    f = _check(sup, State(cmd_seq=6, stamp_ns=int(10.5 * NS)), now=10.51)
    assert isinstance(f, Fault) and "did not confirm command 7" in f.reason and "cmd_seq 6" in f.reason


def test_an_expired_pulse_is_a_pulse_that_did_not_move_and_a_refusal_is_a_fault() -> None:
    sup = Supervisor(FaultConfig())
    sup.sent(3, 10.0, (0, 0), moves=True)
    out = _check(sup, State(cmd_seq=2), dropped=lambda s: Drop("expired", "ttl") if s == 3 else None)
    assert out == Ready(confirmed=True) and "not executed" in sup.warnings[0]
    sup.sent(4, 10.0, (0, 0), moves=True)
    out = _check(sup, State(cmd_seq=2), dropped=lambda s: Drop("stale", "seq 4 <= 10**15"))
    assert isinstance(out, Fault) and out.reason.startswith("stage refused command 4 (stale")


def test_a_refusal_is_a_fault_even_when_the_state_seems_to_confirm() -> None:
    """A state's cmd_seq above ours (someone else's seq) must not pass for our confirmation when
    the stage said it refused our command."""
    sup = Supervisor(FaultConfig())
    sup.sent(5, 10.0, (0, 0), moves=True)
    out = _check(sup, State(cmd_seq=10**15), dropped=lambda s: Drop("stale", "seq 5 <= 10**15") if s == 5 else None)
    assert isinstance(out, Fault) and out.reason.startswith("stage refused command 5 (stale")


def test_a_limit_the_procedure_started_at_may_be_left_not_pushed_further() -> None:
    sup = Supervisor(FaultConfig(foreign_motion_counts=2))
    at = State(counts=(-1500, 0), at_min=(True, False))

    def pulse_to(seq: int, counts, **flags):
        sup.sent(seq, 10.0, sup.rest_counts, moves=True)
        return _check(sup, replace(at, cmd_seq=seq, counts=counts, **flags))

    sup.restart(0, at)
    assert _check(sup, at) == Ready()  # at the limit it started at
    assert pulse_to(1, (-1490, 0)) == Ready(confirmed=True)  # moving off it
    f = pulse_to(2, (-1495, 0))  # and back into it
    assert isinstance(f, Fault) and "travel limit reached" in f.reason and "send reset" in f.reason
    sup.restart(0, at)
    assert pulse_to(3, (-1400, 0), at_min=(False, False)) == Ready(confirmed=True)  # off it: forgotten
    assert "travel limit" in pulse_to(4, (-1300, 0), at_min=(False, False), at_max=(False, True)).reason  # a new one


def test_a_restarted_stage_is_said_as_such_not_as_foreign_motion() -> None:
    @dataclass(frozen=True)
    class Timed(State):
        t_s: float = 0.0
        homed: bool = False

    sup = Supervisor(FaultConfig(foreign_motion_counts=2))
    assert sup.foreign_motion(10.0, Timed(counts=(150, 24), t_s=500.0)) is None  # arms the watch
    assert sup.foreign_motion(10.1, Timed(counts=(0, 0), t_s=0.4)) is None and "the stage restarted" in sup.restarted
    sup.restarted = ""
    assert sup.foreign_motion(10.2, Timed(counts=(0, 0), t_s=0.5)) is None
    assert "moved (+9, +0)" in sup.foreign_motion(10.3, Timed(counts=(9, 0), t_s=0.6))


def test_a_run_of_pulses_without_motion_is_a_stall() -> None:
    sup = Supervisor(FaultConfig(stall_pulses=3))
    for seq in range(1, 3):
        sup.sent(seq, 10.0, (5, 5), moves=True)
        assert _check(sup, State(cmd_seq=seq, counts=(5, 5))) == Ready(confirmed=True)
    sup.sent(3, 10.0, (5, 5), moves=True)
    assert _check(sup, State(cmd_seq=3, counts=(5, 5))) == Fault("stall: 3 pulses without motion at counts [5, 5]")
    sup.clear()
    sup.sent(4, 10.0, (5, 5), moves=False)  # a hold cannot stall
    assert _check(sup, State(cmd_seq=4, counts=(5, 5))) == Ready(confirmed=True) and sup.stalled_pulses == 0


@pytest.mark.parametrize(("change", "word"), [({"fault": "amplifier"}, "stage fault: amplifier"),
                                              ({"at_max": (False, True)}, "travel limit")])
def test_stage_faults_and_limits(change, word) -> None:
    assert word in _check(Supervisor(FaultConfig()), replace(State(), **change)).reason


def test_frames_lost_only_counts_when_the_camera_is_needed() -> None:
    sup = Supervisor(FaultConfig(frame_timeout_s=0.5))
    assert _check(sup, frame_age=None) == Ready()
    assert _check(sup, frame_age=0.6).reason.startswith("camera frames lost (none for 0.60 s")
    frozen = _check(sup, State(stamp_ns=int(9.7 * NS)), frame_age=0.6)  # states stopped as well
    assert frozen.reason.startswith("stage not responding (no state for 0.30 s and no frame for 0.60 s")


def test_a_frame_is_evidence_once_and_only_after_the_confirming_state() -> None:
    @dataclass
    class F:
        seq: int
        stamp_ns: int

    sup = Supervisor(FaultConfig())
    sup.confirmed_stamp_ns = 100
    assert sup.evidence(F(1, 90), "v") is None  # exposed before the pulse completed
    assert sup.evidence(F(2, 110), "v") == "v"
    assert sup.evidence(F(2, 110), "v") is None  # used once
    assert sup.evidence(F(3, 120), None) is None


def test_evidence_counts_from_when_the_stage_came_to_rest_when_it_says_so() -> None:
    """A state's ``settled_ns`` (its output back at 0 V) is the pulse's end: a frame exposed after
    it and before the confirming state (read a tick later) is evidence; without it, the
    confirming state's own stamp is (stricter)."""
    @dataclass(frozen=True)
    class Settled(State):
        settled_ns: int = 0

    @dataclass
    class F:
        seq: int
        stamp_ns: int

    for settled, first_ok in ((10 * NS - 20_000_000, True), (0, False)):
        sup = Supervisor(FaultConfig())
        sup.sent(5, 9.9, (0, 0), moves=True)
        assert _check(sup, Settled(cmd_seq=5, counts=(3, 0), settled_ns=settled)) == Ready(confirmed=True)
        assert (sup.evidence(F(1, 10 * NS - 10_000_000), "v") == "v") is first_ok
        assert sup.evidence(F(2, 10 * NS + 1), "v") == "v"  # after the confirming state: always
    sup = Supervisor(FaultConfig())
    sup.sent(6, 9.9, (0, 0), moves=True)
    _check(sup, Settled(cmd_seq=6, settled_ns=11 * NS))  # a settled stamp after the state's own: not believed
    assert sup.confirmed_stamp_ns == 10 * NS


def test_a_stage_just_regained_is_judged_from_its_token_not_the_last_process_state() -> None:
    sup = Supervisor(FaultConfig(stage_timeout_s=0.5))
    old = State(stamp_ns=int(9.0 * NS))
    sup.stage_up(int(10.0 * NS), old)  # the new process's token appeared; the state in hand is the old one's
    assert _check(sup, old, now=10.1) == Pending()  # no decision on the dead process's state
    assert _check(sup, None, now=10.1) == Pending()
    assert _check(sup, State(stamp_ns=int(10.05 * NS)), now=10.1) == Ready()  # its own state: decide
    assert "since its liveliness token appeared" in _check(sup, old, now=10.6).reason
