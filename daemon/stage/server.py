"""The stage server: the protocol of docs/protocol.md on Zenoh, over any motion and camera driver.

Threads:
- the **output tick** runs every on-time quantum of the motion driver (10 ms on the simulator)
  on absolute deadlines: it hands the commands that arrived (the subscriber callback only
  appends raw payloads) to ``StageRules``, applies what they decide to the motion driver (one
  quantum of drive, or 0 V), reads the scales and publishes the state;
- the **camera** thread grabs the newest frame from the camera driver and publishes it.

Zenoh callbacks only store: commands go to the inbox, owner tokens and claims update the rules
under a lock and return. See ``daemon.stage.rules`` for the rules and ``daemon.stage.drivers``
for the two interfaces a driver implements.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

import zenoh

from daemon import __version__
from daemon.errors import ProtocolError
from daemon.io import messages as msg
from daemon.io import qos
from daemon.io.clock import Deadlines
from daemon.io.keys import PROTOCOL_VERSION, StationKeys
from daemon.stage.config import ServerConfig
from daemon.stage.drivers import CameraDriver, CameraInfo, MotionDriver, MotionInfo, MotionReading
from daemon.stage.rules import StageRules

#: after this long without a frame the stage says so once (a ``camera`` event)
CAMERA_LOST_S = 1.0


class StageServer:
    """Serve one motion driver (and optionally one camera driver) on a Zenoh session."""

    def __init__(self, session: zenoh.Session, station: str, motion: MotionDriver,
                 camera: CameraDriver | None = None, config: ServerConfig | None = None):
        self.session = session
        self.keys = StationKeys(station)
        self.station = station
        self.motion = motion
        self.camera = camera
        self.config = config or ServerConfig()
        self._lock = threading.Lock()  # guards self.rules between the Zenoh callbacks and the output tick
        self._pub_lock = threading.Lock()  # orders event publishing between the threads
        self._inbox: collections.deque[tuple[bytes, float]] = collections.deque(maxlen=256)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()
        self._state_seq = 0
        self._settled_ns, self._driven_out = 0, False  # when the output last came back to 0 V
        self._frame_seq = 0
        self._reading: MotionReading | None = None
        self._driver_fault = ""
        self.motion_info: MotionInfo | None = None
        self.camera_info: CameraInfo | None = None
        self.rules: StageRules | None = None
        self.frames_published = 0
        self.lateness_s: collections.deque[float] = collections.deque(maxlen=10_000)
        self._overruns = 0

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        """Open the drivers (0 V), declare everything, start the threads."""
        self.motion_info = self.motion.open()
        self.motion.zero()
        self._reading = self.motion.read()
        c = self.config
        self.rules = StageRules(quantum_s=self.motion_info.quantum_s, max_on_s=c.max_on_s,
                                max_pending=c.max_pending, claim_grace_s=c.claim_grace_s)
        self.rules.wall_ns = time.time_ns
        if self.camera is not None:
            self.camera_info = self.camera.open()
        s, k = self.session, self.keys
        self._pub_state = s.declare_publisher(k.stage_state, **qos.STATE)
        self._pub_event = s.declare_publisher(k.stage_event, **qos.EVENT)
        self._pub_frame = s.declare_publisher(k.camera_frame, **qos.FRAME)
        has_truth = hasattr(self.motion, "truth")
        self._pub_truth = s.declare_publisher(k.sim_truth, **qos.TRUTH) if c.publish_truth and has_truth else None
        self._subs = [
            s.declare_subscriber(k.stage_cmd, self._on_command),
            s.liveliness().declare_subscriber(k.stage_owner("*"), self._on_owner_token, history=True),
        ]
        self._queryables = [s.declare_queryable(k.stage_info, self._on_info),
                            s.declare_queryable(k.stage_claim, self._on_claim)]
        self._token = s.liveliness().declare_token(k.stage_alive)
        loops = [(self._output_loop, "stage-output")]
        if self.camera is not None:
            loops.append((self._camera_loop, "stage-camera"))
        for target, name in loops:
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        with self._lock:
            self.rules.event("started", f"{self._kind()} stage {self.station} up (protocol {PROTOCOL_VERSION}; "
                                        f"motion {self.motion_info.model}"
                                        + (f", camera {self.camera_info.model}" if self.camera_info else "") + ")")
        self._publish_events()

    def stop(self) -> None:
        """Drive 0 V, publish a last state, withdraw the token, end the threads, close the drivers."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        try:
            self.motion.zero()
        except Exception:  # nothing more can be done from here; the driver's own timing ends the pulse
            pass
        if self.rules is not None:
            with self._lock:
                self.rules._cancel_all("stopped", "stage process shutting down")
                self.rules.event("stopped", "stage process shutting down: 0 V", reason="stopped")
        try:
            self._publish_events()
            self._publish_state()
            self._token.undeclare()
            for x in (*self._subs, *self._queryables):
                x.undeclare()
        except Exception:  # the session may already be closed; shutting down must not fail
            pass
        for close in (self.motion.close, getattr(self.camera, "close", None)):
            try:
                if close is not None:
                    close()
            except Exception:
                pass

    def wait(self, timeout: float | None = None) -> bool:
        return self._stop.wait(timeout)

    # ------------------------------------------------------------------ callbacks (store only)
    def _on_command(self, sample: zenoh.Sample) -> None:
        self._inbox.append((sample.payload.to_bytes(), time.monotonic()))

    def _on_owner_token(self, sample: zenoh.Sample) -> None:
        src = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.rules.token_put(src, time.monotonic())
            else:
                self.rules.token_gone(src, time.monotonic())

    def _on_claim(self, query: zenoh.Query) -> None:
        with query:
            try:
                src, key = msg.decode_claim(query.payload.to_bytes() if query.payload is not None else b"")
            except ProtocolError as exc:
                query.reply_err(msg.encode_lease(msg.LeaseReply(False, self.rules.lease.owner,
                                                                self.rules.lease.since_ns, f"malformed claim: {exc}")))
                return
            with self._lock:
                reply = self.rules.claim(src, time.monotonic(), key)
            query.reply(query.key_expr, msg.encode_lease(reply))

    def _on_info(self, query: zenoh.Query) -> None:
        with query:
            query.reply(query.key_expr, msg.encode_info(self.info()))

    # ------------------------------------------------------------------ info
    def _kind(self) -> str:
        kinds = {self.motion_info.kind} | ({self.camera_info.kind} if self.camera_info else set())
        return "simulated" if kinds == {"simulated"} else "hardware"

    def info(self) -> dict[str, Any]:
        m, c, cfg = self.motion_info, self.camera_info, self.config
        out: dict[str, Any] = {
            "kind": self._kind(),
            "software": f"nanoalign {__version__}",
            "protocol": PROTOCOL_VERSION,
            "station": self.station,
            "axes": list(m.axes),
            "um_per_count": m.um_per_count,
            "travel_um": {"x": list(m.travel_um[0]), "y": list(m.travel_um[1])},
            "pulse_on_s": m.quantum_s,
            "pulse_period_s": m.pulse_period_s,
            "max_on_s": cfg.max_on_s,
            "default_ttl_s": cfg.default_ttl_s,
            "state_rate_hz": cfg.state_rate_hz,
            "max_pending": cfg.max_pending,
            "claim_grace_s": cfg.claim_grace_s,
            "owner": self.rules.lease.owner,
            "owner_since_ns": self.rules.lease.since_ns,
            "output_tick": self.tick_stats(),
            "motion": {"kind": m.kind, "model": m.model},
            "camera": None,
        }
        if c is not None:
            out["camera"] = {"width": c.width, "height": c.height, "pixel_format": c.pixel_format,
                             "frame_rate_hz": c.frame_rate_hz}
            out["camera_driver"] = {"kind": c.kind, "model": c.model, **dict(c.extra)}
        return out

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
    def _publish_events(self) -> None:
        # one publisher at a time, so events leave in their seq order whichever thread drains them
        with self._pub_lock:
            with self._lock:
                events = self.rules.drain_events()
            for e in events:
                self._pub_event.put(msg.encode_event(e))

    def _publish_state(self) -> None:
        r = self._reading
        rules = self.rules
        self._state_seq += 1
        stamp_ns = time.time_ns()
        at_rest = tuple(rules.output_v) == (0.0, 0.0)
        if at_rest and self._driven_out:
            self._settled_ns = stamp_ns
        self._driven_out = not at_rest
        st = msg.StageState(
            seq=self._state_seq, stamp_ns=stamp_ns, t_s=time.monotonic() - self._t0, counts=r.counts,
            um_per_count=self.motion_info.um_per_count, at_min=r.at_min, at_max=r.at_max, homed=r.homed,
            output_v=rules.output_v, cmd_seq=rules.cmd_seq, pulses=rules.pulses, fault=rules.fault,
            owner=rules.lease.owner, settled_ns=self._settled_ns,
        )
        self._pub_state.put(msg.encode_state(st))
        if self._pub_truth is not None:
            t = self.motion.truth()  # type: ignore[attr-defined]
            if t is not None:
                self._pub_truth.put(msg.encode_truth(msg.SimTruth(
                    source="state", seq=st.seq, stamp_ns=st.stamp_ns, position_um=t[0], mark_center_px=t[1])))

    # ------------------------------------------------------------------ output tick
    def _output_loop(self) -> None:
        period_s = self.motion_info.quantum_s
        publish_every = max(1, round((1.0 / self.config.state_rate_hz) / period_s))
        timer = Deadlines(period_s)
        timer.start()
        tick = 0
        driven = False
        rules = self.rules
        while not self._stop.is_set():
            self.lateness_s.append(timer.wait())
            self._overruns = timer.overruns
            before = rules.output_v
            with self._lock:
                while self._inbox:
                    rules.command(*self._inbox.popleft())
                # the tick's time is taken after the drain, so that every command handed to the
                # rules was received before it: a command stamped after ``now`` (it arrived while
                # this thread waited for the lock or the interpreter) would have a negative age,
                # and a pulse that must expire (ttl shorter than its wait) would run instead
                now = time.monotonic()
                # a driver that raised latches its fault for the life of the process; what the
                # hardware reports in read().fault clears when the hardware clears it
                rules.set_fault(self._driver_fault or self._reading.fault)
                plan = rules.tick(now)
            try:
                if plan.home_seq is not None:
                    self.motion.zero()
                    error = ""
                    try:
                        self.motion.home()
                    except Exception as exc:  # a driver's failure is a fault, never the end of the server
                        error = str(exc) or type(exc).__name__
                    with self._lock:
                        rules.home_done(plan.home_seq, error)
                if plan.output is not None:
                    self.motion.drive(plan.output[0], plan.output[1], period_s)
                    driven = True
                elif driven:
                    self.motion.zero()
                    driven = False
                self._reading = self.motion.read()
            except Exception as exc:
                try:
                    self.motion.zero()
                except Exception:
                    pass
                driven = False
                self._driver_fault = f"motion driver failed: {exc or type(exc).__name__} (restart the stage process)"
                with self._lock:
                    rules.set_fault(self._driver_fault)
            with self._lock:
                rules.limits(self._reading.at_min, self._reading.at_max)
            self._publish_events()
            tick += 1
            if plan.output is not None or plan.home_seq is not None or rules.output_v != before \
                    or tick % publish_every == 0:
                self._publish_state()

    # ------------------------------------------------------------------ camera
    def _camera_loop(self) -> None:
        cam = self.camera
        last_frame = time.monotonic()
        lost = False
        try:
            cam.start()
        except Exception as exc:
            self._camera_event(f"camera start failed: {exc}")
        while not self._stop.is_set():
            try:
                f = cam.grab(0.5)
            except Exception as exc:  # the driver reconnects by itself; say so and keep serving
                f = None
                if not lost:
                    self._camera_event(f"camera error: {exc}")
                    lost = True
                self._stop.wait(0.2)
            now = time.monotonic()
            if f is None:
                if not lost and now - last_frame > CAMERA_LOST_S:
                    self._camera_event(f"no camera frame for {now - last_frame:.1f} s")
                    lost = True
                continue
            if lost:
                self._camera_event("camera frames back")
                lost = False
            last_frame = now
            self._frame_seq += 1
            self._pub_frame.put(msg.encode_frame(msg.Frame(seq=self._frame_seq, stamp_ns=f.stamp_ns, image=f.image)))
            self.frames_published += 1
            truth = getattr(f, "truth", None)
            if self._pub_truth is not None and truth is not None:
                self._pub_truth.put(msg.encode_truth(msg.SimTruth(
                    source="frame", seq=self._frame_seq, stamp_ns=f.stamp_ns, position_um=truth[0],
                    mark_center_px=truth[1])))
        try:
            cam.stop()
        except Exception:
            pass

    def _camera_event(self, message: str) -> None:
        with self._lock:
            self.rules.event("camera", message)
        self._publish_events()
