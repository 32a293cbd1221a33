"""The control daemon: one fixed-period loop, ``read -> sense -> decide -> act -> record``.

Each tick (period ``period_s``, the paper's 30 ms driving time, on absolute deadlines):

1. **read** the newest stage state and camera frame (Zenoh callbacks only store them);
2. **sense**: vision on a new frame -> mark centre (px) and covariance;
3. **decide**: operator requests, fault checks, and the mode's stepper (homing, characteristic-
   matrix identification, alignment) asks for at most one pulse;
4. **act**: publish the pulse command (sequence number, voltages, on-time, time-to-live);
5. **record**: hand the tick to the recorder (never blocking) and publish the status.

Modes: ``idle``, ``homing``, ``identifying``, ``aligning``, ``fault``. A fault (stage gone, frames
lost, mark out of view, a command not executed, no convergence) sends ``stop`` (0 V), latches the
mode ``fault`` with its reason, and publishes an event; ``reset`` clears it.

A pulse's effect is read only from a stage state that confirms it (``cmd_seq`` >= the pulse's
seq, output back at 0 V), and the camera is trusted only for frames exposed after that state, so
nothing is decided on a stale observation.
"""

from __future__ import annotations

import collections
import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from daemon import __version__
from daemon.control import (
    AlignmentConfig,
    AlignmentResult,
    AlignmentStepper,
    AwaitFrame,
    CharacteristicMatrix,
    IdentificationResult,
    IdentificationStepper,
    PulseCommand,
    StepModel,
    paper_positioner_factory,
)
from daemon.control.characterize import CharacterizationPlanner, paper_plan
from daemon.control.factory import make_positioner_factory
from daemon.errors import CalibrationError, NanoalignError, ProtocolError
from daemon.io.calibration import (
    load_characteristic_matrix,
    load_characterization,
    save_characteristic_matrix,
    save_characterization,
)
from daemon.io.clock import Deadlines
from daemon.io.daemon_config import DaemonConfig
from daemon.io.keys import StationKeys
from daemon.io.stage_client import StageClient
from daemon.io.systemd import Notifier
from daemon.records import CommandRecord, StaticRecord, TickRecord, VisionRecord
from daemon.vision import FiducialResult, find_fiducial
from daemon.vision.overlay import display_overlay

MODES = ("idle", "homing", "characterizing", "identifying", "aligning", "fault")
REQUESTS = ("align", "identify", "characterize", "home", "stop", "reset", "target")
BUSY_MODES = ("homing", "characterizing", "identifying", "aligning")


class RecorderLike:
    """What the loop needs of a recorder (daemon.io.recording.Recorder)."""

    def log_static(self, record: StaticRecord) -> None: ...
    def wants_image(self) -> bool: ...
    def log_tick(self, record: TickRecord) -> None: ...
    def close(self, timeout_s: float = 5.0) -> None: ...


@dataclass(frozen=True)
class Request:
    op: str
    id: int
    target_px: tuple[float, float] | None = None
    repetitions: int | None = None  # characterize: recorded pulses per voltage and axis


def parse_request(op: str, payload: bytes, request_id: int) -> Request:
    """Validate an API request; ProtocolError names the bad field and nothing changes."""
    if op not in REQUESTS:
        raise ProtocolError(f"unknown request {op!r}: expected one of {', '.join(REQUESTS)}")
    body: dict[str, Any] = {}
    if payload:
        try:
            body = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ProtocolError(f"request body is not JSON: {exc}") from exc
        if not isinstance(body, dict):
            raise ProtocolError("request body: expected a JSON object")
    allowed = {"target_px"} if op in ("align", "target") else {"repetitions"} if op == "characterize" else set()
    extra = sorted(set(body) - allowed)
    if extra:
        raise ProtocolError(f"unknown field {extra[0]!r} for {op!r}")
    target = None
    if "target_px" in body:
        t = body["target_px"]
        if (not isinstance(t, list) or len(t) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in t)):
            raise ProtocolError(f"target_px = {t!r}: expected [x, y], two finite numbers (px)")
        target = (float(t[0]), float(t[1]))
    elif op == "target":
        raise ProtocolError("target: expected a body {\"target_px\": [x, y]}")
    reps = None
    if "repetitions" in body:
        reps = body["repetitions"]
        if isinstance(reps, bool) or not isinstance(reps, int) or not 2 <= reps <= 10000:
            raise ProtocolError(f"repetitions = {reps!r}: expected an integer in [2, 10000]")
    return Request(op=op, id=request_id, target_px=target, repetitions=reps)


class Daemon:
    """The nanoalign daemon on one Zenoh session. ``run()`` until ``request_stop()``."""

    def __init__(self, config: DaemonConfig, session: zenoh.Session, recorder: RecorderLike | None = None,
                 config_text: str = "", clock: Callable[[], float] = time.monotonic,
                 stage: StageClient | None = None, wall_ns: Callable[[], int] = time.time_ns):
        """``stage``: the stage link (default: a StageClient over ``session``; the in-process
        ``daemon.sim.link.LockstepLink`` for deterministic runs). ``clock`` (s, monotonic) and
        ``wall_ns`` (ns, the stamps' clock) are injected so a test can step them."""
        self.config = config
        self.session = session
        self.recorder = recorder
        self.config_text = config_text
        self.clock = clock
        self.wall_ns = wall_ns
        self.keys = StationKeys(config.station)
        self.client = stage if stage is not None else StageClient(
            session, config.station, src=f"nanoalign-daemon-{config.station}")
        self.mode = "idle"
        self.fault_reason = ""
        self.last_result: dict[str, Any] = {}
        self.matrix: CharacteristicMatrix | None = None
        self.target_px: tuple[float, float] | None = None
        self._stop = threading.Event()
        self._requests: collections.deque[Request] = collections.deque(maxlen=64)
        self._request_id = 0
        self._stepper: AlignmentStepper | IdentificationStepper | None = None
        self._pending: tuple[int, float] | None = None  # (cmd seq, sent at)
        self._confirmed_stamp_ns = 0  # stage state that confirmed the last pulse
        self._confirmed_at = -math.inf  # when the loop saw that confirmation (its clock)
        self._used_frame_seq = -1
        self._last_frame_seq = -1
        self._last_frame_t = clock()
        self._home_seq = -1
        self._procedure_request = 0  # id of the request whose procedure runs (or ran last)
        self._stalled_pulses = 0  # consecutive non-zero pulses that moved no axis
        self._stage_was_alive = False
        self._pulse_counts: tuple[int, int] | None = None  # counts when the last pulse was sent
        self._pulse_nonzero = False
        self._events: list[str] = []
        self._last_vision: FiducialResult | None = None
        self._tick = 0
        self._timer = Deadlines(config.period_s, clock=clock)
        self.notifier = Notifier()
        # the last minute of ticks: enough for percentiles, cheap to sort for a status
        self.lateness_ms: collections.deque[float] = collections.deque(maxlen=2000)
        self._load_calibration()
        self._models = self._step_models()
        self._align_factory = None
        self._build_align_factory()
        # the search's moves are known from the encoder; 50 nm is plenty for identification
        self._identify_factory = paper_positioner_factory(0.05)
        k = self.keys
        self._pub_status = session.declare_publisher(f"{k.root}/daemon/status")
        self._pub_event = session.declare_publisher(f"{k.root}/daemon/event")
        self._queryable = session.declare_queryable(f"{k.root}/api/*", self._on_api)
        self._token = session.liveliness().declare_token(f"{k.root}/daemon/alive")

    # ------------------------------------------------------------------ set-up
    def _load_calibration(self) -> None:
        cal = self.config.calibration
        path = Path(cal.matrix_file)
        if cal.matrix_file and path.exists():
            # a corrupt file is refused loudly at start: better no matrix than a wrong one
            self.matrix = load_characteristic_matrix(path)

    def _step_models(self) -> tuple[StepModel, StepModel]:
        f = self.config.calibration.characterization_file
        if not f or not Path(f).exists():
            self.models_source = "Table 1 (paper)"
            return (StepModel.paper("x"), StepModel.paper("y"))
        # a corrupt file is refused loudly at start, like the matrix
        result = load_characterization(f)
        self.models_source = str(f)
        return (result.to_step_model("x"), result.to_step_model("y"))

    # ------------------------------------------------------------------ API (callbacks: validate, store)
    def _on_api(self, query: zenoh.Query) -> None:
        op = str(query.key_expr).rsplit("/", 1)[-1]
        with query:
            if op == "status":
                query.reply(query.key_expr, json.dumps(self.status()).encode())
                return
            try:
                req = self.submit(op, query.payload.to_bytes() if query.payload is not None else b"")
            except NanoalignError as exc:
                query.reply_err(json.dumps({"ok": False, "error": str(exc)}).encode())
                return
            query.reply(query.key_expr, json.dumps({"ok": True, "request": req.id, "op": op}).encode())

    def submit(self, op: str, payload: bytes = b"") -> Request:
        """Validate a request and queue it for the next tick; NanoalignError (ProtocolError for
        malformed ones) says why it is refused, and a refused request changes nothing."""
        self._request_id += 1
        req = parse_request(op, payload, self._request_id)
        self._check_acceptable(req)
        self._requests.append(req)
        return req

    def _check_acceptable(self, req: Request) -> None:
        """Refuse at once what the current state cannot do (the loop re-checks on its tick)."""
        busy = self.mode in BUSY_MODES
        starts = ("align", "identify", "characterize", "home")
        if req.op in starts and self.mode == "fault":
            raise NanoalignError(f"in fault ({self.fault_reason}): send reset first")
        if req.op in starts and busy:
            raise NanoalignError(f"busy {self.mode}: send stop first")
        if req.op == "align" and self.matrix is None:
            raise NanoalignError("no characteristic matrix: run identify first")
        if req.op == "align" and req.target_px is None and self.target_px is None:
            raise NanoalignError("no target point yet (no camera frame seen): give target_px")
        if req.target_px is not None:
            w, h = self._image_size()
            x, y = req.target_px
            if not (0 <= x <= w - 1 and 0 <= y <= h - 1):
                raise NanoalignError(f"target_px = [{x}, {y}]: outside the {w}x{h} image")

    def _image_size(self) -> tuple[int, int]:
        f = self.client.frame
        if f is not None:
            return (f.image.shape[1], f.image.shape[0])
        return (768, 494)

    # ------------------------------------------------------------------ status / events
    def status(self) -> dict[str, Any]:
        st = self.client.state
        v = self._last_vision
        lat = sorted(self.lateness_ms)
        return {
            "v": 1, "type": "status", "software": f"nanoalign {__version__}", "station": self.config.station,
            "mode": self.mode, "fault": self.fault_reason, "tick": self._tick,
            "stage_alive": self.client.alive,
            "counts": list(st.counts) if st else None,
            "homed": st.homed if st else False,
            "target_px": list(self.target_px) if self.target_px else None,
            "matrix": [list(r) for r in np.asarray(self.matrix.matrix).tolist()] if self.matrix else None,
            "step_models": self.models_source,
            "mark": {"found": v.found, "reason": v.reason, "center_px": list(v.center_px)
                     if v.found else None} if v else None,
            "last_result": self.last_result,
            "lateness_ms": {"p50": lat[len(lat) // 2], "p99": lat[min(len(lat) - 1, int(0.99 * len(lat)))]}
            if lat else None,
            "overruns": self._timer.overruns,
        }

    def _event(self, level: str, message: str) -> None:
        self._events.append(f"{level}: {message}")
        # events are rare: one line each for the journal (systemd) or the terminal
        print(f"nanoalign daemon: {level}: {message}", flush=True)
        self._pub_event.put(json.dumps({"v": 1, "type": "event", "level": level, "message": message,
                                        "mode": self.mode, "tick": self._tick, "stamp_ns": self.wall_ns()}).encode())

    def _set_mode(self, mode: str, why: str) -> None:
        if mode != self.mode:
            self.mode = mode
            self._event("info", f"mode {mode}: {why}")

    def fault(self, reason: str) -> None:
        """Drive 0 V, latch ``fault`` with its reason and say so."""
        try:
            self.client.stop()
        except Exception:  # the session may be gone; the stage's dead-man covers us then
            pass
        if self.mode in BUSY_MODES and not (self.last_result.get("request") == self._procedure_request):
            self.last_result = {"op": self.mode, "success": False, "reason": reason}
            self.last_result["request"] = self._procedure_request
        self._stepper = None
        self._pending = None
        self.fault_reason = reason
        self.mode = "fault"
        self._event("error", f"fault: {reason}; stage commanded to 0 V")

    def _finish(self, result: dict[str, Any], why: str) -> None:
        """End the running procedure with ``result`` (tagged with its request id): mode idle."""
        self.last_result = {**result, "request": self._procedure_request}
        self._stepper = None
        self._set_mode("idle", why)

    # ------------------------------------------------------------------ the loop
    def request_stop(self) -> None:
        self._stop.set()

    def run(self, max_ticks: int | None = None) -> None:
        """Tick on absolute deadlines until ``request_stop()`` (or ``max_ticks``)."""
        if self.recorder is not None:
            self.recorder.log_static(self._static_record())
        self._timer.start()
        self.notifier.ready(f"station {self.config.station}: idle")
        while not self._stop.is_set() and (max_ticks is None or self._tick < max_ticks):
            lateness_s = self._timer.wait()
            self.tick(lateness_s)
            self.notifier.watchdog()

    def shutdown(self) -> None:
        """Stop the stage (0 V), withdraw the token, close the recorder: nothing recorded is lost."""
        self.notifier.stopping()
        try:
            self.client.stop()
        except Exception:
            pass
        self._event("info", "daemon shutting down: stage commanded to 0 V")
        for thing in (self._token, self._queryable):
            try:
                thing.undeclare()
            except Exception:
                pass
        self.client.close()
        if self.recorder is not None:
            self.recorder.close()
        self.notifier.close()

    def _static_record(self) -> StaticRecord:
        return StaticRecord(
            station=self.config.station, period_s=self.config.period_s, image_size_px=self._image_size(),
            um_per_count=self.client.state.um_per_count if self.client.state else 0.02,
            stage_from_image=tuple(map(tuple, np.linalg.inv(np.asarray(self.matrix.matrix)).tolist()))
            if self.matrix else None,
            target_px=self.target_px, tolerance_um=self.config.align.tolerance_um,
            controller=self.config.align.controller, config_toml=self.config_text)

    def tick(self, lateness_s: float = 0.0) -> TickRecord:
        """One tick: read -> sense -> decide -> act -> record."""
        t0 = self.clock()
        self._tick += 1
        self._events = []
        self.lateness_ms.append(lateness_s * 1e3)
        # read
        state, frame = self.client.state, self.client.frame
        alive = bool(self.client.alive)
        if alive != self._stage_was_alive:
            # said once per change, in any mode: an idle station should know its stage is gone
            self._event("info" if alive else "warn", "stage up" if alive else "stage gone (liveliness token withdrawn)")
            self._stage_was_alive = alive
        # sense
        vision, vrec, image = None, None, None
        if frame is not None and frame.seq != self._last_frame_seq:
            self._last_frame_seq = frame.seq
            self._last_frame_t = t0
            image = frame.image
            a = time.perf_counter()
            # intermediates only for frames whose image is recorded: they are for display
            keep = self.recorder is not None and self.recorder.wants_image()
            vision = find_fiducial(frame.image, self.config.vision, keep_intermediates=keep)
            vrec = _vision_record(frame.seq, vision, (time.perf_counter() - a) * 1e3)
            self._last_vision = vision
        if self.target_px is None and frame is not None:
            self.target_px = self._default_target(frame.image.shape)
        # decide
        command = None
        try:
            self._take_requests()
            command = self._decide(t0, state, frame, vision)
        except NanoalignError as exc:
            self.fault(str(exc))
        # act
        crec = None
        if command is not None:
            vx, vy = command
            ttl_s = self.config.faults.pulse_ttl_s
            seq = self.client.pulse(vx, vy, ttl_s=ttl_s)
            self._pending = (seq, t0)
            self._pulse_counts = state.counts if state else None
            self._pulse_nonzero = (vx, vy) != (0.0, 0.0)
            crec = CommandRecord(seq=seq, op="pulse", vx=vx, vy=vy, on_s=0.010, ttl_s=ttl_s)
        # record
        rec = self._record(t0, lateness_s, state, frame, image, vrec, crec)
        if self.recorder is not None:
            self.recorder.log_tick(rec)
        if self._tick % self.config.status_every == 0:
            self._pub_status.put(json.dumps(self.status()).encode())
        return rec

    def _default_target(self, shape: tuple[int, ...]) -> tuple[float, float]:
        t = self.config.align.target_px
        if t:
            return (t[0], t[1])
        return ((shape[1] - 1) / 2.0, (shape[0] - 1) / 2.0)

    def _take_requests(self) -> None:
        while self._requests:
            req = self._requests.popleft()
            if req.op == "stop":
                self.client.stop()
                self._pending = None
                if self.mode in BUSY_MODES:
                    self._finish({"op": self.mode, "success": False, "reason": "stopped by the operator"},
                                 "stop requested: 0 V")
                self._stepper = None
                continue
            if req.op == "reset":
                if self.mode == "fault":
                    self.fault_reason = ""
                    self._set_mode("idle", "fault reset by the operator")
                continue
            if req.op == "target":
                self.target_px = req.target_px
                self._event("info", f"target set to {req.target_px} px")
                continue
            if self.mode != "idle":
                self._event("warn", f"request {req.op} ignored: mode {self.mode}")
                continue
            self._procedure_request = req.id
            if req.op == "home":
                self._home_seq = self.client.send("home")
                self._pending = (self._home_seq, self.clock())
                self._set_mode("homing", "going to the reference mark")
            elif req.op == "characterize":
                plan = paper_plan(req.repetitions or 50)
                self._stepper = CharacterizationPlanner(plan, self._um_per_count())
                self._set_mode("characterizing", f"Section 3.1: {plan.recorded_pulses} recorded pulses")
            elif req.op == "identify":
                self._stalled_pulses = 0
                self._stepper = IdentificationStepper(self._identify_factory, frames_per_point=2,
                                                      um_per_count=self._um_per_count())
                self._used_frame_seq = self._last_frame_seq  # only frames from now on
                self._set_mode("identifying", "characteristic-matrix search")
            elif req.op == "align":
                if req.target_px is not None:
                    self.target_px = req.target_px
                if self.matrix is None or self.target_px is None:
                    self._event("warn", "align ignored: no characteristic matrix or no target")
                    continue
                a = self.config.align
                self._stalled_pulses = 0
                self._stepper = AlignmentStepper(
                    self.matrix, self.target_px, self._align_factory,
                    AlignmentConfig(tolerance_um=a.tolerance_um, margin_um=a.margin_um,
                                    max_iterations=a.max_iterations, max_pulses=a.max_pulses,
                                    positioning_max_pulses=a.positioning_max_pulses,
                                    frames_per_measurement=a.frames_per_measurement,
                                    max_missed_frames=a.max_missed_frames),
                    um_per_count=self._um_per_count())
                self._used_frame_seq = self._last_frame_seq
                self._set_mode("aligning", f"to target {self.target_px} px")

    def _um_per_count(self) -> float:
        return self.client.state.um_per_count if self.client.state else 0.02

    def _decide(self, now: float, state, frame, vision: FiducialResult | None) -> tuple[float, float] | None:
        """The pulse (vx, vy) to send this tick, or None."""
        f = self.config.faults
        if self.mode == "fault":
            return None
        active = self.mode in BUSY_MODES
        # stage gone: its token went away, or its state stopped coming
        if active or self.mode == "idle":
            if state is None or not self.client.alive:
                if active:
                    raise NanoalignError("stage gone (no liveliness token)")
                return None
            age_s = (self.wall_ns() - state.stamp_ns) * 1e-9
            if age_s > f.stage_timeout_s:
                if active:
                    raise NanoalignError(f"stage gone (no state for {age_s:.2f} s)")
                return None
        if not active:
            return None
        if self.mode in ("identifying", "aligning") and now - self._last_frame_t > f.frame_timeout_s:
            raise NanoalignError(f"camera frames lost (none for {now - self._last_frame_t:.2f} s)")
        # wait for the stage to confirm the last command
        if self._pending is not None:
            seq, sent = self._pending
            dropped = self.client.dropped(seq)
            if state.cmd_seq >= seq and state.output_v == (0.0, 0.0):
                self._pending = None
                self._confirmed_stamp_ns = state.stamp_ns
                self._confirmed_at = now
                self._account_motion(state.counts)
            elif dropped is not None:
                # the stage dropped it (expired, stale, queue full): to the stepper it is a pulse
                # that did not move, like a stall; its compensator and filter handle that
                self._pending = None
                self._confirmed_stamp_ns = state.stamp_ns
                self._confirmed_at = now
                self._event("warn", f"pulse {seq} not executed by the stage ({dropped.kind}: {dropped.message})")
            elif now - sent > f.command_timeout_s:
                raise NanoalignError(f"stage did not execute command {seq} within {f.command_timeout_s} s")
            else:
                return None
        if state.fault:
            raise NanoalignError(f"stage fault: {state.fault}")
        if any(state.at_min) or any(state.at_max):
            raise NanoalignError(f"travel limit reached (at_min={state.at_min}, at_max={state.at_max})")
        if self.mode == "homing":
            if state.homed:
                self._finish({"op": "home", "success": True, "counts": list(state.counts)},
                             f"homed at counts {state.counts}")
            return None
        if self.mode == "characterizing":
            return self._characterize_step(state)
        # a frame is evidence only if exposed after the confirming state, and used once
        mark = None
        if (vision is not None and frame is not None and frame.seq > self._used_frame_seq
                and frame.stamp_ns > self._confirmed_stamp_ns):
            mark = vision
            self._used_frame_seq = frame.seq
        if (mark is None and self._stepper.wants_frame
                and now - self._confirmed_at < self.config.align.wait_for_frame_s):
            # visual servoing: decide on the camera's view of the completed pulse, not on the
            # encoder alone; a frame exposed after the confirmation is at most a frame period away
            return None
        try:
            out = self._stepper.next(state.counts, mark)
        except CalibrationError as exc:
            raise NanoalignError(f"identification failed: {exc}") from exc
        if isinstance(out, PulseCommand):
            return out.voltages_v
        if isinstance(out, AwaitFrame):
            return None
        if isinstance(out, IdentificationResult):
            self.matrix = out.matrix
            path = self.config.calibration.matrix_file
            if path:
                save_characteristic_matrix(path, out.matrix, {"station": self.config.station,
                                                              "pulses": out.pulses})
            m = np.asarray(out.matrix.matrix)
            self._finish({"op": "identify", "success": True, "pulses": out.pulses, "matrix": m.tolist(),
                          "residual_rms_px": out.matrix.residual_rms_px,
                          "condition_number": out.matrix.condition_number},
                         f"characteristic matrix identified in {out.pulses} pulses: {m.round(5).tolist()}")
            return None
        if isinstance(out, AlignmentResult):
            result = {"op": "align", "success": out.success, "reason": out.reason, "pulses": out.pulses,
                      "iterations": out.iterations, "residual_um": list(out.residual_um),
                      "residual_px": list(out.residual_px)}
            if out.success:
                self._finish(result, f"aligned: residual {out.residual_um[0] * 1e3:+.1f}, "
                                     f"{out.residual_um[1] * 1e3:+.1f} nm in {out.pulses} pulses")
            else:
                self.last_result = {**result, "request": self._procedure_request}
                raise NanoalignError(f"alignment failed: {out.reason} after {out.pulses} pulses")
        return None

    def _characterize_step(self, state) -> tuple[float, float] | None:
        """One step of the Section 3.1 procedure on whatever stage this is (no camera needed)."""
        planner: CharacterizationPlanner = self._stepper  # type: ignore[assignment]
        if not planner.started:
            planner.start(state)
        else:
            planner.observe(state)  # the state that confirmed the last pulse
        cmd = planner.next_command()
        if cmd is not None:
            return (cmd.vx, cmd.vy)
        result = planner.result()
        path = self.config.calibration.characterization_file or "nanoalign-characterization.json"
        save_characterization(path, result, {"station": self.config.station})
        self._models = (result.to_step_model("x"), result.to_step_model("y"))
        self.models_source = str(path)
        self._build_align_factory()
        self._finish({"op": "characterize", "success": True, "file": str(path),
                      "pulses": planner.plan.recorded_pulses + planner.return_pulses_total,
                      "table": {a: [[r.voltage, r.n, r.mean_um, r.sd_um, r.stall_fraction]
                                    for r in result.stats[a]] for a in result.axes}},
                     f"characterised: saved {path}; its step models drive the controllers")
        return None

    def _build_align_factory(self) -> None:
        """(Re)build the alignment positioners from the current step models.

        The dp controller solves its policy (seconds): built off the loop's thread, swapped in
        when ready; until then the previous factory stays in use.
        """
        a = self.config.align
        models = self._models

        def build() -> None:
            self._align_factory = make_positioner_factory(
                a.controller, models, a.tolerance_um - a.margin_um, stop_on=a.stop_on,
                confidence=a.confidence, vision_sd_um=a.vision_sd_um, adapt_gain=a.adapt_gain)

        if a.controller == "dp" and getattr(self, "_align_factory", None) is not None:
            threading.Thread(target=build, name="dp-solve", daemon=True).start()
        else:
            build()

    def _account_motion(self, counts: tuple[int, int]) -> None:
        """Count non-zero pulses that moved nothing; a run of them is a stall fault."""
        if self._pulse_counts is None or not self._pulse_nonzero:
            return
        if counts == self._pulse_counts:
            self._stalled_pulses += 1
            if self._stalled_pulses >= self.config.faults.stall_pulses:
                raise NanoalignError(f"stall: {self._stalled_pulses} pulses without motion at counts {counts}")
        else:
            self._stalled_pulses = 0

    def _record(self, t0, lateness_s, state, frame, image, vrec, crec) -> TickRecord:
        error_um = None
        if self._last_vision is not None and self._last_vision.found and self.matrix and self.target_px:
            b = np.asarray(self.target_px) - np.asarray(self._last_vision.center_px)
            e = self.matrix.stage_from_image(b)
            error_um = (float(e[0]), float(e[1]))
        est = getattr(self._stepper, "estimate", None)
        return TickRecord(
            tick=self._tick, t_s=t0, stamp_ns=self.wall_ns(),
            lateness_ms=lateness_s * 1e3, busy_ms=(self.clock() - t0) * 1e3, overruns=self._timer.overruns,
            mode=self.mode,
            counts=state.counts if state else None,
            position_um=state.position_um if state else None,
            output_v=state.output_v if state else None,
            state_age_ms=(self.wall_ns() - state.stamp_ns) * 1e-6 if state else None,
            frame_seq=frame.seq if frame else None,
            image=image, vision=vrec, target_px=self.target_px, error_um=error_um,
            estimate_um=est[0] if est else None, estimate_sd_um=est[1] if est else None,
            command=crec, events=tuple(self._events))


def _vision_record(frame_seq: int, v: FiducialResult, elapsed_ms: float) -> VisionRecord:
    o = display_overlay(v)
    return VisionRecord(frame_seq=frame_seq, found=v.found, reason=v.reason, center_px=tuple(v.center_px),
                        radius_px=v.radius_px, covariance_px2=v.covariance_px2, rms_residual_px=v.rms_residual_px,
                        coverage=v.coverage, n_edge_points=v.n_edge_points, elapsed_ms=elapsed_ms,
                        edge_points_px=o.edge_points_px, edge_inliers=o.edge_inliers, binary=o.binary,
                        binary_factor=o.binary_factor)


__all__ = ["Daemon", "MODES", "REQUESTS", "Request", "parse_request"]
