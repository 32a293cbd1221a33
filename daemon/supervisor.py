"""The daemon's watchdog over the stage, pure: is the stage there, did it do what it was told?

Each tick the loop asks ``Supervisor.check(...)`` before a procedure may decide. The answer is

- ``Fault(reason)``: put the stage at 0 V and latch the fault; the reason names the real cause
  (stage gone, camera frames lost, a command refused or not executed, a stall, a travel limit);
- ``Pending()``: the last command is not confirmed yet, decide nothing this tick;
- ``Ready(confirmed)``: decide; ``confirmed`` is True on the tick a command was confirmed.

A pulse counts only once a stage state confirms it (``cmd_seq`` >= its seq and the output back
at 0 V); a pulse the stage dropped (expired, queue full) is, to the procedure, a pulse that did
not move, like a stall. Consecutive non-zero pulses that move no axis are a stall fault. The
supervisor reads no clock and holds no socket: times and states are handed in.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol


class Faults(Protocol):
    """The thresholds (``daemon.io.daemon_config.FaultConfig``)."""

    stage_timeout_s: float
    frame_timeout_s: float
    command_timeout_s: float
    stall_pulses: int
    foreign_motion_counts: int


@dataclass(frozen=True)
class Fault:
    reason: str


@dataclass(frozen=True)
class Pending:
    pass


@dataclass(frozen=True)
class Ready:
    confirmed: bool = False  # a command was confirmed this tick


Verdict = Fault | Pending | Ready

#: stage drop kinds that mean "not executed, no harm": the procedure treats the pulse as a stall
_BENIGN_DROPS = ("expired",)


@dataclass
class _Sent:
    seq: int
    sent_at_s: float
    counts: tuple[int, int] | None
    moves: bool  # a non-zero pulse (a zero pulse is a hold and cannot stall)


@dataclass
class Supervisor:
    faults: Faults
    pending: _Sent | None = None
    confirmed_stamp_ns: int = 0  # since when the state that confirmed the last command shows the stage at rest
    confirmed_at_s: float = float("-inf")  # when the loop saw that confirmation (its clock)
    stalled_pulses: int = 0
    used_frame_seq: int = -1  # the newest frame a decision was taken on
    rest_counts: tuple[int, int] | None = None  # where the stage came to rest after our last command
    settle_until_s: float = float("-inf")  # after a stop, a pulse in flight may still finish
    warnings: list[str] = field(default_factory=list)  # said this tick (dropped pulses)
    #: travel limits already set when the procedure started: (side, axis) -> the least deep count
    #: seen there (moving off such a limit is allowed; moving further into it is a fault)
    start_limits: dict[tuple[str, int], int] = field(default_factory=dict)
    stage_t_s: float = float("-inf")  # the stage's own clock in its newest state
    restarted: str = ""  # set when the stage's clock went back (a new stage process); read and cleared by the daemon
    #: when the stage's liveliness token last appeared (the loop's wall clock, ns; 0: never said) and
    #: the stamp of the state then in hand: that state, and any older, is the previous stage
    #: process's (its last words), not evidence about the one now up (``stage_up``)
    up_since_ns: int = 0
    held_stamp_ns: int = -1

    def sent(self, seq: int, now_s: float, counts: tuple[int, int] | None = None, moves: bool = False) -> None:
        """A command went out: wait for its confirmation before the next decision."""
        self.pending = _Sent(seq, now_s, counts, moves)

    def clear(self, now_s: float | None = None, settle_s: float = 0.1) -> None:
        """Stop or fault: nothing is pending any more; a new procedure starts its stall count afresh.
        With ``now_s`` (a stop was sent): motion within ``settle_s`` is a pulse in flight finishing."""
        self.pending = None
        self.stalled_pulses = 0
        if now_s is not None:
            self.rest_counts, self.settle_until_s = None, now_s + settle_s

    def restart(self, newest_frame_seq: int, state: Any = None) -> None:
        """A procedure starts: nothing pending, a fresh stall count, only frames after this one;
        a travel limit the stage is already at may be left, not pushed further."""
        self.clear()
        self.used_frame_seq = newest_frame_seq
        self.start_limits = {k: state.counts[k[1]] for k in _limits(state)} if state is not None else {}

    def _limit_fault(self, state: Any) -> Fault | None:
        """A limit switch that is new since the procedure started, or one it started at that the
        stage has been driven further into, is a fault; moving off a limit is what recovers."""
        now = _limits(state)
        self.start_limits = {k: v for k, v in self.start_limits.items() if k in now}  # left: forgotten
        tol = self.faults.foreign_motion_counts
        for side, axis in sorted(now):
            least = self.start_limits.get((side, axis))
            c = state.counts[axis]
            deeper = least is None or (c < least - tol if side == "min" else c > least + tol)
            if deeper:
                return Fault(f"travel limit reached (at_min={_json(state.at_min)}, at_max={_json(state.at_max)}; "
                             f"send reset, then home or align away from it)")
            self.start_limits[(side, axis)] = max(least, c) if side == "min" else min(least, c)
        return None

    def foreign_motion(self, now_s: float, state: Any) -> str | None:
        """Why the stage moved without a command of ours (None: it did not). Call on ticks with no
        command pending: the encoder counts must stay where our last command left them."""
        if state is None:
            return None
        t_s = getattr(state, "t_s", None)
        if t_s is not None:
            if t_s < self.stage_t_s:  # the stage's own clock went back: a new stage process
                self.restarted = (f"the stage restarted (its clock went back {self.stage_t_s - t_s:.1f} s): its "
                                  f"counts start again at {_json(state.counts)} and it is "
                                  f"{'homed' if getattr(state, 'homed', False) else 'not homed'}")
                self.rest_counts = None
            self.stage_t_s = t_s
        if self.pending is not None or now_s < self.settle_until_s:
            return None
        counts = tuple(state.counts)
        if self.rest_counts is None or tuple(state.output_v) != (0.0, 0.0):
            if tuple(state.output_v) == (0.0, 0.0):
                self.rest_counts = counts  # type: ignore[assignment]
            return None
        dx, dy = counts[0] - self.rest_counts[0], counts[1] - self.rest_counts[1]
        if max(abs(dx), abs(dy)) <= self.faults.foreign_motion_counts:
            return None
        self.rest_counts = counts  # type: ignore[assignment]
        return (f"the stage moved ({dx:+d}, {dy:+d}) counts without a command from this daemon "
                f"(another controller on the stage, or someone moving it)")

    def evidence(self, frame: Any, vision: Any) -> Any:
        """``vision`` if it may be decided on: a new frame's result, exposed after the state that
        confirmed the last command, not used before; else None."""
        if (vision is None or frame.seq <= self.used_frame_seq
                or frame.stamp_ns <= self.confirmed_stamp_ns):
            return None
        self.used_frame_seq = frame.seq
        return vision

    def frame_due(self, now_s: float, wait_s: float) -> bool:
        """Still worth waiting for a frame of the completed pulse (visual servoing: decide on the
        camera's view of it, not on the encoder alone; one frame period is enough at 30 Hz)."""
        return now_s - self.confirmed_at_s < wait_s

    def stage_verdict(self, now_wall_ns: int, state: Any, alive: bool) -> Fault | None:
        """Is the stage there at all (its token, and a state not older than ``stage_timeout_s``)?"""
        if not alive:
            return Fault("stage gone (no liveliness token)")
        if not self._own(state):  # none yet from the stage process whose token is up: judged from its token
            if not self.up_since_ns:
                return Fault("stage not responding (no state received)")
            age_s = (now_wall_ns - self.up_since_ns) * 1e-9
            if age_s > self.faults.stage_timeout_s:
                return Fault(f"stage not responding (no state in the {age_s:.2f} s since its liveliness token "
                             f"appeared: the stage process is hung or overloaded)")
            return None
        age_s = (now_wall_ns - state.stamp_ns) * 1e-9
        if age_s > self.faults.stage_timeout_s:
            return Fault(f"stage not responding (no state for {age_s:.2f} s while its liveliness token is "
                         f"still there: the stage process is hung or overloaded)")
        return None

    def stage_up(self, now_wall_ns: int, held: Any) -> None:
        """The stage's token appeared (a new stage process, or the same one back): ``held``, the
        state in hand, may be the last one of a dead process; only newer states say it is there."""
        self.up_since_ns, self.held_stamp_ns = now_wall_ns, held.stamp_ns if held is not None else -1

    def _own(self, state: Any) -> bool:
        """``state`` comes from the stage process now up (newer than the one held when its token appeared)."""
        return state is not None and state.stamp_ns > self.held_stamp_ns

    def check(self, now_s: float, now_wall_ns: int, state: Any, alive: bool, frame_age_s: float | None,
              dropped: Callable[[int], Any]) -> Verdict:
        """The verdict for a tick of a running procedure.

        ``frame_age_s``: time since the newest frame (None when the procedure needs no camera);
        ``dropped(seq)``: the stage's event that dropped command ``seq``, or None.
        """
        self.warnings = []
        gone = self.stage_verdict(now_wall_ns, state, alive)
        if gone is not None:
            return gone
        if not self._own(state):  # a stage just (re)gained: wait for its first state, decide nothing on the last one's
            return Pending()
        if frame_age_s is not None and frame_age_s > self.faults.frame_timeout_s:
            age_s = (now_wall_ns - state.stamp_ns) * 1e-9
            if age_s > self.faults.stage_timeout_s / 2:  # states stopped too: the whole process is stuck
                return Fault(f"stage not responding (no state for {age_s:.2f} s and no frame for {frame_age_s:.2f} s "
                             f"while its liveliness token is still there: the stage process is hung or overloaded)")
            return Fault(f"camera frames lost (none for {frame_age_s:.2f} s; the stage's states still arrive)")
        confirmed = False
        if self.pending is not None:
            p = self.pending
            drop = dropped(p.seq)
            # a refusal of our command is what it is, whatever cmd_seq the state shows
            if (drop is None or drop.kind in _BENIGN_DROPS) and state.cmd_seq >= p.seq \
                    and tuple(state.output_v) == (0.0, 0.0):
                self.pending = None
                self.confirmed_stamp_ns, self.confirmed_at_s = rest_stamp_ns(state), now_s
                self.rest_counts = tuple(state.counts)  # type: ignore[assignment]
                confirmed = True
                stall = self._account_motion(p, tuple(state.counts))
                if stall is not None:
                    return stall
            elif drop is not None:
                if drop.kind not in _BENIGN_DROPS:
                    # refused for a reason the daemon cannot fix by pulsing again (not the owner,
                    # stale sequence, queue full, malformed, stopped by someone else): say so
                    why = getattr(drop, "reason", "") or drop.kind
                    return Fault(f"stage refused command {p.seq} ({why}: {drop.message})")
                self.pending = None
                self.confirmed_stamp_ns, self.confirmed_at_s = rest_stamp_ns(state), now_s
                self.rest_counts = tuple(state.counts)  # type: ignore[assignment]
                confirmed = True
                self.warnings.append(f"pulse {p.seq} not executed by the stage ({drop.kind}: {drop.message})")
            elif now_s - p.sent_at_s > self.faults.command_timeout_s:
                return Fault(f"stage did not confirm command {p.seq} within {self.faults.command_timeout_s} s "
                             f"(its state says cmd_seq {state.cmd_seq}, output {_json(state.output_v)} V)")
            else:
                return Pending()
        else:
            moved = self.foreign_motion(now_s, state)
            if moved is not None:
                return Fault(moved)
        if state.fault:
            return Fault(f"stage fault: {state.fault}")
        limit = self._limit_fault(state)
        if limit is not None:
            return limit
        return Ready(confirmed)

    def _account_motion(self, sent: _Sent, counts: tuple[int, int]) -> Fault | None:
        """Count non-zero pulses that moved nothing; a run of them is a stall fault."""
        if sent.counts is None or not sent.moves:
            return None
        if counts == tuple(sent.counts):
            self.stalled_pulses += 1
            if self.stalled_pulses >= self.faults.stall_pulses:
                return Fault(f"stall: {self.stalled_pulses} pulses without motion at counts {_json(counts)}")
        else:
            self.stalled_pulses = 0
        return None


def rest_stamp_ns(state: Any) -> int:
    """Since when a confirming ``state`` shows the stage at rest: the moment its output came back
    to 0 V (``settled_ns``) when the stage says so, else the state's own stamp (later: stricter)."""
    settled = getattr(state, "settled_ns", 0)
    return settled if 0 < settled <= state.stamp_ns else state.stamp_ns


__all__ = ["Fault", "Faults", "Pending", "Ready", "Supervisor", "Verdict"]


def _limits(state: Any) -> set[tuple[str, int]]:
    """The limit switches a state reports set: (side, axis)."""
    return ({("min", a) for a, f in enumerate(state.at_min) if f}
            | {("max", a) for a, f in enumerate(state.at_max) if f})


def _json(values: Any) -> str:
    """A state's tuple as an operator reads it everywhere else: JSON (``[true, false]``)."""
    return json.dumps(list(values))
