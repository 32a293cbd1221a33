"""The simulated stage as an in-process stage link, on a clock the caller steps.

``LockstepLink`` offers what the daemon uses of ``daemon.io.stage_client.StageClient`` (the
newest ``state`` and ``frame``, ``alive``, ``events``, ``pulse``/``send``/``stop``/``dropped``)
but runs a ``SimulatedStage`` in this process: ``advance(dt_s)`` moves simulated time, executes
the commands sent since the last call at their on-time, and renders the camera frames whose
exposure falls in that interval. The daemon's own loop code then runs deterministically — the
same seed gives the same ticks bit for bit — and thousands of ticks take seconds. Faults are
injected by hand: ``frames_enabled = False`` (camera lost), ``alive = False`` (stage gone).

The protocol's rules that matter to the daemon hold here too: commands execute in order, a
state confirms each one (``cmd_seq``, output back at 0 V), ``stop`` drops what is queued.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

from daemon.io import messages as msg
from daemon.io.stage_client import StageCommands
from daemon.sim.stage import SimConfig, SimulatedStage


@dataclass
class SimClock:
    """Simulated time: ``now()`` in s (monotonic) and ``wall_ns()`` for message stamps."""

    t_s: float = 0.0
    epoch_ns: int = 1_800_000_000_000_000_000

    def now(self) -> float:
        return self.t_s

    def wall_ns(self) -> int:
        return self.epoch_ns + int(round(self.t_s * 1e9))


class LockstepLink(StageCommands):
    def __init__(self, config: SimConfig, seed: int | None = None, clock: SimClock | None = None):
        self.stage = SimulatedStage(config, seed=seed)
        self.clock = clock or SimClock()
        self.alive = True
        self.frames_enabled = True
        self.events: collections.deque[msg.StageEvent] = collections.deque(maxlen=1000)
        self.frame: msg.Frame | None = None
        self.state: msg.StageState | None = None
        self._queue: list[msg.StageCommand] = []
        self._seq = 0
        self._state_seq = 0
        self._event_seq = 0
        self._frame_seq = 0
        self._cmd_seq = -1
        self._pulses = 0
        self._frame_period_s = 1.0 / config.camera.frame_rate_hz
        self._next_frame_s = self._frame_period_s
        self._publish_state(self.clock.t_s)

    # -- what the daemon calls ------------------------------------------------------------
    def send(self, op: str, vx: float = 0.0, vy: float = 0.0, on_s: float = 0.010, ttl_s: float = 0.1) -> int:
        self._seq += 1
        cmd = msg.StageCommand(seq=self._seq, op=op, vx=vx, vy=vy, on_s=on_s, ttl_s=ttl_s,
                               stamp_ns=self.clock.wall_ns(), src="lockstep")
        if op == "stop":
            self._queue.clear()
            self._cmd_seq = cmd.seq
            self._event("stopped", "stop command: 0 V, queue cleared", cmd.seq)
        else:
            self._queue.append(cmd)
        return cmd.seq

    def close(self) -> None:
        pass

    # -- what the test or benchmark calls -------------------------------------------------
    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` of simulated time pass: execute queued commands, render due frames."""
        t0 = self.clock.t_s
        end = t0 + dt_s
        on_s = self.stage.config.stage.pulse_on_s
        t = t0
        for cmd in self._queue:
            t += on_s  # executed one after another, each on the next output quantum
            if cmd.op == "home":
                self.stage.home()
                self._event("homed", "at the reference mark", cmd.seq)
            elif cmd.op == "pulse":
                quanta = max(1, round(cmd.on_s / on_s))
                self.stage.drive(cmd.vx, cmd.vy, quanta=quanta, duration_s=quanta * on_s)
                self._pulses += quanta
                t += (quanta - 1) * on_s
            self._cmd_seq = cmd.seq
            self._render_frames_until(t)
            self._publish_state(min(t + on_s, end))  # output back at 0 V one quantum later
        self._queue.clear()
        self._render_frames_until(end)
        self.clock.t_s = end
        if self.alive:
            self._publish_state(end)

    # -- internals ------------------------------------------------------------------------
    def _render_frames_until(self, t_s: float) -> None:
        while self._next_frame_s <= t_s + 1e-12:
            if self.frames_enabled:
                image, _ = self.stage.frame()
                self._frame_seq += 1
                stamp = self.clock.epoch_ns + int(round(self._next_frame_s * 1e9))
                self.frame = msg.Frame(seq=self._frame_seq, stamp_ns=stamp, image=image)
            self._next_frame_s += self._frame_period_s

    def _publish_state(self, t_s: float) -> None:
        if not self.alive:
            return
        r = self.stage.read()
        self._state_seq += 1
        self.state = msg.StageState(
            seq=self._state_seq, stamp_ns=self.clock.epoch_ns + int(round(t_s * 1e9)), t_s=max(t_s, 0.0),
            counts=r.counts, um_per_count=self.stage.um_per_count, at_min=r.at_min, at_max=r.at_max,
            homed=r.homed, output_v=(0.0, 0.0), cmd_seq=self._cmd_seq, pulses=self._pulses)

    def _event(self, kind: str, message: str, cmd_seq: int = -1) -> None:
        self._event_seq += 1
        self.events.append(msg.StageEvent(seq=self._event_seq, stamp_ns=self.clock.wall_ns(), kind=kind,
                                          message=message, cmd_seq=cmd_seq))


def run_lockstep(daemon, link: LockstepLink, ticks: int, until=None) -> int:
    """Step ``daemon`` and ``link`` together for at most ``ticks`` ticks (one period each);
    stop early when ``until(daemon)`` is true. Returns the ticks run."""
    period = daemon.config.period_s
    for i in range(ticks):
        link.advance(period)
        daemon.tick(0.0)
        if until is not None and until(daemon):
            return i + 1
    return ticks


__all__ = ["LockstepLink", "SimClock", "run_lockstep"]
