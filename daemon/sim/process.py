"""The simulated stage as a process on Zenoh: the same protocol a hardware driver speaks.

Threads:
- the **output tick** runs every on-time quantum (10 ms) on absolute deadlines: it takes the
  commands that arrived (the subscriber callback only appends raw payloads), validates them,
  applies at most one quantum of drive per axis to the simulated stage, runs the dead-man and
  publishes the state;
- the **camera** renders and publishes frames at ``camera.frame_rate_hz``.

Safety: the output is 0 V unless a valid, unexpired command asks otherwise. A ``jog`` is held
only until ``ttl_s`` after its receipt (refresh it to keep moving); a ``pulse`` that could not
start within its ``ttl_s`` expires unexecuted; ``stop`` always wins; shutting down drives 0 V
and withdraws the liveliness token. See docs/protocol.md.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from daemon import __version__
from daemon.errors import ProtocolError
from daemon.io import messages as msg
from daemon.io.clock import Deadlines
from daemon.io.keys import PROTOCOL_VERSION, StationKeys
from daemon.sim.stage import SimConfig, SimulatedStage

MAX_PENDING_PULSES = 16


@dataclass
class _Active:
    vx: float
    vy: float
    quanta_left: int
    cmd_seq: int


class StageProcess:
    """Serve a SimulatedStage on a Zenoh session until ``stop()``."""

    def __init__(self, config: SimConfig, session: zenoh.Session, seed: int | None = None):
        self.config = config
        self.session = session
        self.keys = StationKeys(config.station)
        self.stage = SimulatedStage(config, seed=seed)
        self._lock = threading.Lock()  # guards self.stage between the two threads
        self._inbox: collections.deque[tuple[bytes, float]] = collections.deque(maxlen=256)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()
        self._state_seq = 0
        self._event_seq = 0
        self._frame_seq = 0
        self._last_src_seq: dict[str, int] = {}
        self._pending: collections.deque[tuple[msg.StageCommand, float]] = collections.deque()
        self._active: _Active | None = None
        self._jog: tuple[msg.StageCommand, float] | None = None  # (cmd, received at)
        self._output_v = (0.0, 0.0)
        self._cmd_seq = -1
        self._pulses = 0
        self._limits = ((False, False), (False, False))
        self.frames_published = 0
        self.lateness_s: collections.deque[float] = collections.deque(maxlen=10_000)
        self._overruns = 0

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        s, k = self.session, self.keys
        self._pub_state = s.declare_publisher(k.stage_state)
        self._pub_event = s.declare_publisher(k.stage_event)
        self._pub_frame = s.declare_publisher(k.camera_frame, congestion_control=zenoh.CongestionControl.DROP)
        self._pub_truth = s.declare_publisher(k.sim_truth) if self.config.process.publish_truth else None
        self._sub_cmd = s.declare_subscriber(k.stage_cmd, self._on_command)
        self._queryable = s.declare_queryable(k.stage_info, self._on_info)
        self._token = s.liveliness().declare_token(k.stage_alive)
        for target, name in ((self._output_loop, "stage-output"), (self._camera_loop, "stage-camera")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self._event("started", f"simulated stage {self.config.station} up (protocol {PROTOCOL_VERSION})")

    def stop(self) -> None:
        """Drive 0 V, publish a last state, withdraw the token and end the threads."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._output_v = (0.0, 0.0)
        self._active, self._jog = None, None
        self._pending.clear()
        try:
            self._event("stopped", "stage process shutting down: 0 V")
            self._publish_state()
            self._token.undeclare()
            self._sub_cmd.undeclare()
            self._queryable.undeclare()
        except Exception:  # the session may already be closed; shutting down must not fail
            pass

    def wait(self, timeout: float | None = None) -> bool:
        return self._stop.wait(timeout)

    # ------------------------------------------------------------------ callbacks (store only)
    def _on_command(self, sample: zenoh.Sample) -> None:
        self._inbox.append((sample.payload.to_bytes(), time.monotonic()))

    def _on_info(self, query: zenoh.Query) -> None:
        with query:
            query.reply(query.key_expr, msg.encode_info(self.info()))

    def info(self) -> dict[str, Any]:
        c = self.config
        return {
            "kind": "simulated",
            "software": f"nanoalign {__version__}",
            "station": c.station,
            "axes": ["x", "y"],
            "um_per_count": c.stage.um_per_count,
            "travel_um": {"x": list(c.stage.x.travel_um), "y": list(c.stage.y.travel_um)},
            "pulse_on_s": c.stage.pulse_on_s,
            "pulse_period_s": c.stage.pulse_period_s,
            "max_on_s": c.process.max_on_s,
            "default_ttl_s": c.process.default_ttl_s,
            "state_rate_hz": c.process.state_rate_hz,
            "output_tick": self.tick_stats(),
            "camera": {
                "width": c.camera.width_px,
                "height": c.camera.height_px,
                "pixel_format": "mono8",
                "frame_rate_hz": c.camera.frame_rate_hz,
            },
        }

    def tick_stats(self) -> dict[str, float]:
        """Lateness of the output tick's wake-ups (ms) and the overrun count, since start."""
        lat = sorted(self.lateness_s)
        if not lat:
            return {"ticks": 0, "lateness_p50_ms": 0.0, "lateness_p99_ms": 0.0, "overruns": 0}
        return {
            "ticks": len(lat),
            "lateness_p50_ms": 1e3 * lat[len(lat) // 2],
            "lateness_p99_ms": 1e3 * lat[min(len(lat) - 1, int(0.99 * len(lat)))],
            "overruns": self._overruns,
        }

    # ------------------------------------------------------------------ publishing
    def _now_s(self) -> float:
        return time.monotonic() - self._t0

    def _event(self, kind: str, message: str, cmd_seq: int = -1, held_s: float = 0.0) -> None:
        self._event_seq += 1
        e = msg.StageEvent(seq=self._event_seq, stamp_ns=time.time_ns(), kind=kind, message=message,
                           cmd_seq=cmd_seq, held_s=held_s)
        self._pub_event.put(msg.encode_event(e))

    def _publish_state(self) -> None:
        r = self.stage.read()
        self._state_seq += 1
        st = msg.StageState(
            seq=self._state_seq, stamp_ns=time.time_ns(), t_s=self._now_s(), counts=r.counts,
            um_per_count=self.stage.um_per_count, at_min=r.at_min, at_max=r.at_max, homed=r.homed,
            output_v=self._output_v, cmd_seq=self._cmd_seq, pulses=self._pulses,
        )
        self._pub_state.put(msg.encode_state(st))
        if self._pub_truth is not None:
            t = self.stage.truth()
            self._pub_truth.put(msg.encode_truth(msg.SimTruth(
                source="state", seq=st.seq, stamp_ns=st.stamp_ns, position_um=t.position_um,
                mark_center_px=t.mark_center_px)))

    # ------------------------------------------------------------------ output tick
    def _take_commands(self, now: float) -> None:
        max_on_s = self.config.process.max_on_s
        while self._inbox:
            raw, received = self._inbox.popleft()
            try:
                cmd = msg.decode_command(raw, max_on_s=max_on_s)
            except ProtocolError as exc:
                self._event("rejected", f"malformed command: {exc}")
                continue
            if cmd.op == "stop":  # always obeyed, whatever its seq
                self._output_v = (0.0, 0.0)
                self._active, self._jog = None, None
                self._pending.clear()
                self._cmd_seq = cmd.seq
                self._event("stopped", "stop command: 0 V, queue cleared", cmd.seq)
                self._last_src_seq[cmd.src] = max(cmd.seq, self._last_src_seq.get(cmd.src, -1))
                continue
            last = self._last_src_seq.get(cmd.src, -1)
            if cmd.seq <= last:
                self._event("stale", f"command seq {cmd.seq} <= last seq {last} from {cmd.src!r}: ignored", cmd.seq)
                continue
            self._last_src_seq[cmd.src] = cmd.seq
            if cmd.op == "home":
                with self._lock:
                    self.stage.home()
                self._active, self._jog = None, None
                self._pending.clear()
                self._cmd_seq = cmd.seq
                self._event("homed", "at the reference mark", cmd.seq)
            elif cmd.op == "jog":
                self._active = None
                self._pending.clear()
                self._jog = (cmd, received)
            elif cmd.op == "pulse":
                self._jog = None
                if len(self._pending) >= MAX_PENDING_PULSES:
                    self._event("rejected", f"pulse queue full ({MAX_PENDING_PULSES}): command dropped", cmd.seq)
                else:
                    self._pending.append((cmd, received))

    def _select_output(self, now: float) -> tuple[float, float] | None:
        """The voltages for this quantum, or None for 0 V; runs the expiry and dead-man rules."""
        quantum_s = self.config.stage.pulse_on_s
        if self._active is None:
            while self._pending:
                cmd, received = self._pending.popleft()
                if now - received > cmd.ttl_s:
                    self._event("expired", f"pulse not started within its ttl {cmd.ttl_s} s: dropped", cmd.seq)
                    continue
                self._active = _Active(cmd.vx, cmd.vy, max(1, round(cmd.on_s / quantum_s)), cmd.seq)
                self._cmd_seq = cmd.seq
                break
        if self._active is not None:
            a = self._active
            a.quanta_left -= 1
            if a.quanta_left <= 0:
                self._active = None
            return (a.vx, a.vy)
        if self._jog is not None:
            cmd, received = self._jog
            if now - received > cmd.ttl_s:
                self._jog = None
                self._event("deadman", f"no jog refresh within ttl {cmd.ttl_s} s: 0 V", cmd.seq,
                            held_s=now - received)
                return None
            self._cmd_seq = cmd.seq
            return (cmd.vx, cmd.vy)
        return None

    def _output_loop(self) -> None:
        period_s = self.config.stage.pulse_on_s
        publish_every = max(1, round((1.0 / self.config.process.state_rate_hz) / period_s))
        timer = Deadlines(period_s)
        timer.start()
        tick = 0
        while not self._stop.is_set():
            self.lateness_s.append(timer.wait())
            self._overruns = timer.overruns
            now = time.monotonic()
            self._take_commands(now)
            out = self._select_output(now)
            changed = False
            if out is not None:
                with self._lock:
                    r = self.stage.drive(out[0], out[1], quanta=1, duration_s=period_s)
                self._pulses += 1
                changed = True
                limits = (r.at_min, r.at_max)
                if limits != self._limits and any(r.at_min + r.at_max):
                    self._event("limit", f"travel limit reached: at_min={r.at_min} at_max={r.at_max}",
                                self._cmd_seq)
                self._limits = limits
            new_v = out if out is not None else (0.0, 0.0)
            changed = changed or new_v != self._output_v
            self._output_v = new_v
            tick += 1
            if changed or tick % publish_every == 0:
                self._publish_state()

    # ------------------------------------------------------------------ camera
    def _camera_loop(self) -> None:
        timer = Deadlines(1.0 / self.config.camera.frame_rate_hz)
        timer.start()
        camera = self.stage.camera  # only this thread renders
        while not self._stop.is_set():
            timer.wait()
            stamp_ns = time.time_ns()  # time of validity: the exposure, before rendering
            with self._lock:
                center_px = camera.center_px_for(self.stage.position_um)
            image, truth = camera.render(center_px)
            self._frame_seq += 1
            self._pub_frame.put(msg.encode_frame(msg.Frame(seq=self._frame_seq, stamp_ns=stamp_ns, image=image)))
            self.frames_published += 1
            if self._pub_truth is not None:
                pos = self.stage.position_um
                self._pub_truth.put(msg.encode_truth(msg.SimTruth(
                    source="frame", seq=self._frame_seq, stamp_ns=stamp_ns, position_um=pos,
                    mark_center_px=truth.center_px)))
