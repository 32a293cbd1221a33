"""The control daemon: one fixed-period loop, ``read -> sense -> decide -> act -> record``.

Each tick (period ``period_s``, the paper's 30 ms driving time, on absolute deadlines):

1. **read** the newest stage state and camera frame (the stage link's callbacks only store them);
2. **sense**: vision on a new frame -> mark centre (px) and covariance;
3. **decide**: the operator requests go through the mode machine; while a procedure runs, the
   supervisor checks the stage (there? did it confirm the last command?) and the procedure
   (``daemon.procedures``) answers with at most one command;
4. **act**: send that command (sequence number, voltages, on-time, time-to-live);
5. **record**: hand the tick to the recorder (never blocking) and publish the status.

Every phase contains its own failures, the ros2_control way: a vision exception is a frame with
``found=False`` and a reason (counted), a frame of an unsupported kind is refused and counted, an
unexpected error in deciding or a failure to command the stage is a fault at 0 V, a recorder
error is counted and said; the process stays up. The Daemon only wires ports together
(``Ports``: stage link, operator endpoint, calibration store, recorder, clocks, systemd); what a
tick decides lives in ``daemon.procedures`` and ``daemon.supervisor``.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from daemon import __version__, paper
from daemon.control import CharacteristicMatrix, IdentificationStepper, StepModel, paper_positioner_factory
from daemon.control.alignment import AlignmentStepper
from daemon.control.characterize import CharacterizationPlanner, CharacterizationResult, paper_plan
from daemon.control.factory import make_positioner_factory
from daemon.errors import NanoalignError
from daemon.io.api import Endpoint, LocalEndpoint, OperatorEndpoint
from daemon.io.calibration import CalibrationStore
from daemon.io.clock import Deadlines
from daemon.io.daemon_config import DaemonConfig
from daemon.io.messages import (
    START_OPS,
    Event,
    Request,
    Status,
    encode_daemon_event,
    encode_reply,
    encode_status,
    parse_request,
)
from daemon.io.systemd import Notifier
from daemon.procedures import (
    PROCEDURE_MODE,
    AlignProcedure,
    CharacterizeProcedure,
    Done,
    Failed,
    Home,
    HomeProcedure,
    IdentifyProcedure,
    Mode,
    ModeMachine,
    Observation,
    Procedure,
    Pulse,
)
from daemon.records import CommandRecord, StaticRecord, TickRecord, VisionRecord
from daemon.supervisor import Fault, Pending, Supervisor
from daemon.vision import FiducialResult, find_fiducial
from daemon.vision.overlay import display_overlay

MAX_QUEUED_REQUESTS = 64


class StageLink(Protocol):
    """What the loop needs of a stage link (``daemon.io.stage_client.StageClient``, ``LockstepLink``)."""

    state: Any
    frame: Any
    alive: bool

    def send(self, op: str, vx: float = 0.0, vy: float = 0.0, on_s: float = paper.PULSE_ON_S,
             ttl_s: float = 0.1) -> int: ...
    def pulse(self, vx: float, vy: float, on_s: float = paper.PULSE_ON_S, ttl_s: float = 0.1) -> int: ...
    def stop(self) -> int: ...
    def dropped(self, cmd_seq: int) -> Any: ...
    def close(self) -> None: ...


class RecorderLike(Protocol):
    """What the loop needs of a recorder (``daemon.io.recording.Recorder``)."""

    def log_static(self, record: StaticRecord) -> None: ...
    def wants_image(self) -> bool: ...
    def log_tick(self, record: TickRecord) -> None: ...
    def close(self, timeout_s: float = 5.0) -> None: ...


@dataclass
class Ports:
    """Everything the daemon talks to, injected so that a test or a replay can supply its own."""

    stage: StageLink
    endpoint: Endpoint = field(default_factory=LocalEndpoint)
    calibration: CalibrationStore = field(default_factory=CalibrationStore)
    recorder: RecorderLike | None = None
    clock: Callable[[], float] = time.monotonic  # s, monotonic: deadlines and timeouts
    wall_ns: Callable[[], int] = time.time_ns  # ns, the stamps' clock (CLOCK_REALTIME)
    notifier: Notifier = field(default_factory=Notifier)


class Daemon:
    """The nanoalign daemon over its ``Ports``. ``run()`` until ``request_stop()``."""

    def __init__(self, config: DaemonConfig, ports: Ports, config_text: str = ""):
        self.config, self.ports, self.config_text = config, ports, config_text
        self.stage = ports.stage
        self.modes = ModeMachine()
        self.last_result: dict[str, Any] = {}
        self.target_px: tuple[float, float] | None = None
        self.counters = collections.Counter[str]()
        self.lateness_ms: collections.deque[float] = collections.deque(maxlen=2000)  # ~1 min of ticks
        self._requests: collections.deque[Request] = collections.deque()
        self._lock = threading.Lock()  # requests arrive on the endpoint's thread
        self._request_id = 0
        self._stopping = False  # a stop arrived: no pulse may leave until the tick has taken it
        self._stop = threading.Event()
        self._procedure: Procedure | None = None
        self._procedure_request = 0
        self._failed_result: dict[str, Any] = {}  # a failing procedure's result, for its fault
        self._saving: tuple[Any, Done] | None = None  # a calibration being written, and its result
        self._supervisor = Supervisor(config.faults)
        self._used_frame_seq = self._last_frame_seq = -1
        self._last_frame_t = ports.clock()
        self._stage_was_alive = False
        self._events: list[str] = []
        self._last_vision: FiducialResult | None = None
        self._tick = 0
        self._timer = Deadlines(config.period_s, clock=ports.clock)
        self.matrix: CharacteristicMatrix | None = ports.calibration.load_matrix()
        char = ports.calibration.load_characterization()
        self.models_source = str(ports.calibration.characterization_file) if char else "Table 1 (paper)"
        models = (char.to_step_model("x"), char.to_step_model("y")) if char else (StepModel.paper("x"),
                                                                                     StepModel.paper("y"))
        self._align_factory = AlignFactory(config, models)
        # the search's moves are known from the encoder; 50 nm is plenty for identification
        self._identify_factory = paper_positioner_factory(0.05)

    @property
    def mode(self) -> str:
        return self.modes.mode.value

    @property
    def fault_reason(self) -> str:
        return self.modes.fault_reason

    # ------------------------------------------------------------------ requests (any thread)
    def handle(self, op: str, payload: bytes = b"", who: str = "") -> tuple[bool, bytes]:
        """The endpoint's handler: (ok, reply). ``status`` is answered at once."""
        if op == "status":
            return True, encode_status(self.status())
        try:
            req = self.submit(op, payload, who)
        except NanoalignError as exc:
            self.counters["requests_refused"] += 1
            return False, encode_reply(False, error=str(exc))
        return True, encode_reply(True, request=req.id, op=op)

    def submit(self, op: str, payload: bytes = b"", who: str = "") -> Request:
        """Validate a request and queue it for the next tick, or raise NanoalignError saying why not
        (a refused request changes nothing). ``stop`` acts at once: 0 V now, whatever is queued."""
        with self._lock:
            req = parse_request(op, payload, self._request_id + 1, who)
            if req.op == "stop":
                self._stopping = True
                self.stage.stop()
            else:
                self._check_acceptable(req)
            self._request_id = req.id
            self._requests.append(req)
            return req

    def _check_acceptable(self, req: Request) -> None:
        if len(self._requests) >= MAX_QUEUED_REQUESTS:
            raise NanoalignError(f"request queue full ({MAX_QUEUED_REQUESTS} waiting): try again")
        starting = next((r for r in self._requests if r.op in START_OPS), None)
        if req.op in START_OPS and starting is not None:
            raise NanoalignError(f"busy: request {starting.id} ({starting.op}) starts at the next tick; "
                                 f"send stop first")
        event = req.op if req.op in PROCEDURE_MODE or req.op in ("target", "reset") else None
        why = self.modes.refusal(event) if event else None
        if why is not None:
            raise NanoalignError(why)
        if req.op in START_OPS and not self.stage.alive:
            raise NanoalignError("the stage is not up (no liveliness token): start it first")
        if req.op == "align" and self.matrix is None:
            raise NanoalignError("no characteristic matrix: run identify first")
        if req.op == "align" and req.target_px is None and self.target_px is None:
            raise NanoalignError("no target point yet (no camera frame seen): give target_px")
        if req.target_px is not None:
            self._check_target(req.target_px)

    def _check_target(self, target_px: tuple[float, float]) -> None:
        w, h = self._image_size()
        x, y = target_px
        if not (0 <= x <= w - 1 and 0 <= y <= h - 1):
            raise NanoalignError(f"target_px = [{x}, {y}]: outside the {w}x{h} image")
        v = self._last_vision
        r = v.radius_px if v is not None and v.found and math.isfinite(v.radius_px) else 0.0
        if not (r <= x <= w - 1 - r and r <= y <= h - 1 - r):
            raise NanoalignError(f"target_px = [{x}, {y}]: the mark (radius {r:.0f} px) would leave the "
                                 f"{w}x{h} image; keep the target at least {r:.0f} px from its edges")

    def _image_size(self) -> tuple[int, int]:
        f = self.stage.frame
        return (f.image.shape[1], f.image.shape[0]) if f is not None else (paper.CAMERA_WIDTH_PX,
                                                                          paper.CAMERA_HEIGHT_PX)

    # ------------------------------------------------------------------ status and events
    def status(self) -> Status:
        st, v = self.stage.state, self._last_vision
        lat = sorted(self.lateness_ms)
        return Status(
            software=f"nanoalign {__version__}", station=self.config.station, mode=self.mode,
            fault=self.fault_reason, tick=self._tick, stage_alive=bool(self.stage.alive),
            counts=tuple(st.counts) if st else None, homed=st.homed if st else False, target_px=self.target_px,
            matrix=tuple(map(tuple, np.asarray(self.matrix.matrix).tolist())) if self.matrix else None,
            step_models=self.models_source,
            mark={"found": v.found, "reason": v.reason, "center_px": list(v.center_px) if v.found else None,
                  "radius_px": v.radius_px if v.found else None} if v else None,
            last_result=self.last_result,
            lateness_ms={"p50": lat[len(lat) // 2], "p99": lat[min(len(lat) - 1, int(0.99 * len(lat)))]}
            if lat else None,
            overruns=self._timer.overruns, counters=dict(self.counters))

    def _event(self, level: str, message: str) -> None:
        self._events.append(f"{level}: {message}")
        # events are rare: one line each for the journal (systemd) or the terminal
        print(f"nanoalign daemon: {level}: {message}", flush=True)
        self.ports.endpoint.publish_event(encode_daemon_event(
            Event(level=level, message=message, mode=self.mode, tick=self._tick, stamp_ns=self.ports.wall_ns())))

    def _fire(self, event: str, why: str, reason: str = "") -> None:
        old, new = self.modes.fire(event, reason)
        if new is not old and event != "fault":
            self._event("info", f"mode {new}: {why}")

    def fault(self, reason: str) -> None:
        """Drive 0 V, latch ``fault`` with its reason and say so."""
        try:
            self.stage.stop()
        except Exception:  # the link may be gone; the stage's dead-man covers us then
            pass
        if self._procedure is not None:
            self._saving = None
            self._end({"success": False, "reason": reason, **self._failed_result}, None)
        self._supervisor.clear()
        self._fire("fault", reason, reason)
        self._event("error", f"fault: {reason}; stage commanded to 0 V")

    def _end(self, result: dict[str, Any], event: tuple[str, str] | None) -> None:
        """End the running procedure with ``result`` (its op the verb, tagged with its request)."""
        verb = self._procedure.verb if self._procedure is not None else result.get("op", "")
        self.last_result = {**result, "op": verb, "request": self._procedure_request}
        self._procedure, self._failed_result = None, {}
        if event is not None:
            self._fire(*event)

    # ------------------------------------------------------------------ the loop
    def request_stop(self) -> None:
        self._stop.set()

    def run(self, max_ticks: int | None = None) -> None:
        """Tick on absolute deadlines until ``request_stop()`` (or ``max_ticks``)."""
        if self.ports.recorder is not None:
            self.ports.recorder.log_static(self._static_record())
        self._timer.start()
        self.ports.notifier.ready(f"station {self.config.station}: idle")
        while not self._stop.is_set() and (max_ticks is None or self._tick < max_ticks):
            self.tick(self._timer.wait())
            self.ports.notifier.watchdog()

    def shutdown(self) -> None:
        """Stop the stage (0 V), withdraw the endpoint, write pending calibration, close the
        recorder: nothing recorded is lost."""
        self.ports.notifier.stopping()
        try:
            self.stage.stop()
        except Exception:
            pass
        self._event("info", "daemon shutting down: stage commanded to 0 V")
        self.ports.endpoint.close()
        self.stage.close()
        self.ports.calibration.close()
        if self.ports.recorder is not None:
            self.ports.recorder.close()
        self.ports.notifier.close()

    def tick(self, lateness_s: float = 0.0) -> TickRecord:
        """One tick: read -> sense -> decide -> act -> record."""
        t0 = self.ports.clock()
        self._tick += 1
        self._events = []
        self.lateness_ms.append(lateness_s * 1e3)
        state, frame = self._read()
        vision, vrec = self._sense(frame, t0)
        step = self._decide(t0, state, frame, vision)
        crec = self._act(step, state, t0)
        return self._record(t0, lateness_s, state, frame, vision, vrec, crec)

    def _read(self):
        state, frame, alive = self.stage.state, self.stage.frame, bool(self.stage.alive)
        if alive != self._stage_was_alive:
            # said once per change, in any mode: an idle station should know its stage is gone
            self._event("info" if alive else "warn", "stage up" if alive else "stage gone (liveliness token withdrawn)")
            self._stage_was_alive = alive
        return state, frame

    def _sense(self, frame, t0: float) -> tuple[FiducialResult | None, VisionRecord | None]:
        if frame is None or frame.seq == self._last_frame_seq:
            return None, None
        self._last_frame_seq, self._last_frame_t = frame.seq, t0
        if self.target_px is None:
            t = self.config.align.target_px
            h, w = frame.image.shape[:2]
            self.target_px = (t[0], t[1]) if t else ((w - 1) / 2.0, (h - 1) / 2.0)
        a = time.perf_counter()
        # intermediates only for frames whose image is recorded: they are for display
        keep = self.ports.recorder is not None and self.ports.recorder.wants_image()
        try:
            vision = find_fiducial(frame.image, self.config.vision, keep_intermediates=keep)
        except Exception as exc:  # an odd frame must not end the process
            self.counters["vision_errors"] += 1
            vision = FiducialResult(found=False, reason=f"vision error: {type(exc).__name__}: {exc}")
        self._last_vision = vision
        return vision, vision_record(frame.seq, vision, (time.perf_counter() - a) * 1e3)

    def _decide(self, now: float, state, frame, vision: FiducialResult | None):
        """The command (Pulse or Home) to send this tick, or None."""
        try:
            self._take_requests(state)
            if self._saving is not None:
                self._saved()
            if self._procedure is None or self._saving is not None:
                return None
            return self._step(now, state, frame, vision)
        except NanoalignError as exc:
            self.fault(str(exc))
        except Exception as exc:  # a bug must still leave the stage at 0 V and the process up
            self.counters["decide_errors"] += 1
            self.fault(f"internal error while deciding: {type(exc).__name__}: {exc}")
        return None

    def _take_requests(self, state) -> None:
        with self._lock:
            requests, self._requests = list(self._requests), collections.deque()
            self._stopping = False
        for req in requests:
            if req.op == "stop":
                self._supervisor.clear()
                if self._procedure is not None:
                    self._saving = None
                    self._end({"success": False, "reason": "stopped by the operator"}, ("stop", "stop requested: 0 V"))
                continue
            why = self.modes.refusal(req.op)
            if why is not None:  # the mode changed since it was accepted: its result says why
                self.last_result = {"op": req.op, "success": False, "reason": f"refused: {why}", "request": req.id}
                self._event("warn", f"request {req.id} ({req.op}) refused at the tick: {why}")
            elif req.op == "reset":
                self._fire("reset", "fault reset by the operator")
            elif req.op == "target":
                self.target_px = req.target_px
                self._event("info", f"target set to {req.target_px} px")
            else:
                self._start(req, state)

    def _start(self, req: Request, state) -> None:
        upc = state.um_per_count if state else paper.ENCODER_UM_PER_COUNT
        if req.op == "home":
            self._procedure, why = HomeProcedure(), "going to the reference mark"
        elif req.op == "characterize":
            plan = paper_plan(req.repetitions or 50)
            self._procedure = CharacterizeProcedure(CharacterizationPlanner(plan, upc))
            why = f"characterising the motors: {plan.recorded_pulses} recorded pulses"
        elif req.op == "identify":
            self._procedure = IdentifyProcedure(IdentificationStepper(self._identify_factory, frames_per_point=2,
                                                                      um_per_count=upc))
            why = "characteristic-matrix search"
        else:
            if req.target_px is not None:
                self.target_px = req.target_px
            assert self.matrix is not None and self.target_px is not None  # checked at admission
            self._procedure = AlignProcedure(AlignmentStepper(self.matrix, self.target_px, self._align_factory.get(),
                                                              self.config.align.alignment(), um_per_count=upc))
            why = f"to target {self.target_px} px"
        self._procedure_request = req.id
        self._supervisor.clear()
        self._used_frame_seq = self._last_frame_seq  # only frames from now on
        self._fire(req.op, why)

    def _step(self, now: float, state, frame, vision):
        proc = self._procedure
        needs_camera = isinstance(proc, (IdentifyProcedure, AlignProcedure))
        verdict = self._supervisor.check(now, self.ports.wall_ns(), state, bool(self.stage.alive),
                                         now - self._last_frame_t if needs_camera else None, self.stage.dropped)
        for w in self._supervisor.warnings:
            self._event("warn", w)
        if isinstance(verdict, Fault):
            raise NanoalignError(verdict.reason)
        if isinstance(verdict, Pending):
            return None
        # a frame is evidence only if exposed after the confirming state, and used once
        mark = None
        if (vision is not None and frame.seq > self._used_frame_seq
                and frame.stamp_ns > self._supervisor.confirmed_stamp_ns):
            mark, self._used_frame_seq = vision, frame.seq
        if (mark is None and proc.wants_frame
                and now - self._supervisor.confirmed_at_s < self.config.align.wait_for_frame_s):
            # visual servoing: decide on the camera's view of the completed pulse, not on the
            # encoder alone; a frame exposed after the confirmation is at most a frame period away
            return None
        out = proc.next(Observation(state, mark))
        if isinstance(out, Done):
            self._finished(out)
            return None
        if isinstance(out, Failed):
            self._failed_result = out.result
            raise NanoalignError(out.reason)
        return out if isinstance(out, (Pulse, Home)) else None

    def _finished(self, done: Done) -> None:
        """A procedure is done: keep what it found; a calibration is reported once it is on disk."""
        if isinstance(self._procedure, IdentifyProcedure):
            self.matrix = done.artifact
            self._saving = (self.ports.calibration.save_matrix(done.artifact, {"pulses": done.result["pulses"]}), done)
        elif isinstance(self._procedure, CharacterizeProcedure):
            self._align_factory.rebuild((done.artifact.to_step_model("x"), done.artifact.to_step_model("y")))
            self._saving = (self.ports.calibration.save_characterization(done.artifact),
                            Done(done.result, done.artifact, f"{done.message}; its step models now drive the controllers"))
        else:
            self._end(done.result, ("done", done.message))

    def _saved(self) -> None:
        """End the procedure whose calibration file is being written, once it is (or failed)."""
        future, done = self._saving  # type: ignore[misc]
        if not future.done():
            return
        self._saving = None
        result = dict(done.result)
        try:
            path = future.result()
            result["file"] = str(Path(path).resolve()) if path else ""
        except Exception as exc:  # kept in memory, not on disk: say so, the result says so too
            result["file"], result["save_error"] = "", str(exc)
            self._event("error", f"could not save the calibration: {exc}")
        if isinstance(done.artifact, CharacterizationResult):
            self.models_source = result["file"] or "characterisation (not saved)"
        self._end(result, ("done", done.message))

    def _act(self, step, state, t0: float) -> CommandRecord | None:
        if step is None:
            return None
        ttl_s = self.config.faults.pulse_ttl_s
        try:
            with self._lock:
                if self._stopping:  # a stop arrived during this tick: it wins
                    return None
                if isinstance(step, Home):
                    seq = self.stage.send("home")
                    self._supervisor.sent(seq, t0)
                    return CommandRecord(seq=seq, op="home", vx=0.0, vy=0.0, on_s=0.0, ttl_s=ttl_s)
                seq = self.stage.pulse(step.vx, step.vy, on_s=step.on_s, ttl_s=ttl_s)
            self._supervisor.sent(seq, t0, tuple(state.counts) if state else None, (step.vx, step.vy) != (0.0, 0.0))
            return CommandRecord(seq=seq, op="pulse", vx=step.vx, vy=step.vy, on_s=step.on_s, ttl_s=ttl_s)
        except Exception as exc:
            self.fault(f"could not command the stage: {type(exc).__name__}: {exc}")
            return None

    def _record(self, t0, lateness_s, state, frame, vision, vrec, crec) -> TickRecord:
        rec = tick_record(self, t0, lateness_s, state, frame, vision, vrec, crec)
        try:
            if self.ports.recorder is not None:
                self.ports.recorder.log_tick(rec)
            if self._tick % self.config.status_every == 0:
                self.ports.endpoint.publish_status(encode_status(self.status()))
        except Exception as exc:  # a recorder or publisher fault never stops the loop
            self.counters["record_errors"] += 1
            if self.counters["record_errors"] == 1:
                self._event("warn", f"recording/status failed (counted from now on): {type(exc).__name__}: {exc}")
        return rec

    def _static_record(self) -> StaticRecord:
        st = self.stage.state
        return StaticRecord(
            station=self.config.station, period_s=self.config.period_s, image_size_px=self._image_size(),
            um_per_count=st.um_per_count if st else paper.ENCODER_UM_PER_COUNT,
            stage_from_image=tuple(map(tuple, np.linalg.inv(np.asarray(self.matrix.matrix)).tolist()))
            if self.matrix else None,
            target_px=self.target_px, tolerance_um=self.config.align.tolerance_um,
            controller=self.config.align.controller, config_toml=self.config_text)


class AlignFactory:
    """The alignment positioners, (re)built from the step models. The dp controller solves its
    policy (seconds): that is done off the loop's thread and swapped in when ready; until then
    the previous factory stays in use."""

    def __init__(self, config: DaemonConfig, models: tuple[StepModel, StepModel]):
        self._align = config.align
        self._factory = self._build(models)

    def _build(self, models):
        a = self._align
        return make_positioner_factory(a.controller, models, a.tolerance_um - a.margin_um, stop_on=a.stop_on,
                                       confidence=a.confidence, vision_sd_um=a.vision_sd_um, adapt_gain=a.adapt_gain)

    def get(self):
        return self._factory

    def rebuild(self, models: tuple[StepModel, StepModel]) -> None:
        def build() -> None:
            self._factory = self._build(models)

        if self._align.controller == "dp":
            threading.Thread(target=build, name="dp-solve", daemon=True).start()
        else:
            build()


def tick_record(d: Daemon, t0, lateness_s, state, frame, vision, vrec, crec) -> TickRecord:
    """One record of everything the tick read, sensed, decided and did."""
    error_um = None
    v = d._last_vision
    if v is not None and v.found and d.matrix and d.target_px:
        e = d.matrix.stage_from_image(np.asarray(d.target_px) - np.asarray(v.center_px))
        error_um = (float(e[0]), float(e[1]))
    est = getattr(d._procedure, "estimate", None)
    now_ns = d.ports.wall_ns()
    return TickRecord(
        tick=d._tick, t_s=t0, stamp_ns=now_ns, lateness_ms=lateness_s * 1e3,
        busy_ms=(d.ports.clock() - t0) * 1e3, overruns=d._timer.overruns, mode=d.mode,
        counts=state.counts if state else None, position_um=state.position_um if state else None,
        output_v=state.output_v if state else None,
        state_age_ms=(now_ns - state.stamp_ns) * 1e-6 if state else None,
        frame_seq=frame.seq if frame else None, image=frame.image if vrec is not None else None,
        vision=vrec, target_px=d.target_px, error_um=error_um,
        estimate_um=est[0] if est else None, estimate_sd_um=est[1] if est else None,
        command=crec, events=tuple(d._events))


def vision_record(frame_seq: int, v: FiducialResult, elapsed_ms: float) -> VisionRecord:
    o = display_overlay(v)
    return VisionRecord(frame_seq=frame_seq, found=v.found, reason=v.reason, center_px=tuple(v.center_px),
                        radius_px=v.radius_px, covariance_px2=v.covariance_px2, rms_residual_px=v.rms_residual_px,
                        coverage=v.coverage, n_edge_points=v.n_edge_points, elapsed_ms=elapsed_ms,
                        edge_points_px=o.edge_points_px, edge_inliers=o.edge_inliers, binary=o.binary,
                        binary_factor=o.binary_factor)


def open_daemon(config: DaemonConfig, session=None, *, stage: StageLink | None = None,
                recorder: RecorderLike | None = None, config_text: str = "",
                clock: Callable[[], float] = time.monotonic, wall_ns: Callable[[], int] = time.time_ns) -> Daemon:
    """Wire a daemon: on a Zenoh ``session`` (its stage client and operator endpoint), or, with
    ``session=None``, on the given ``stage`` link alone (lock-step runs, replays: no network).
    A corrupt calibration file is refused here with a clear error."""
    cal = config.calibration
    calibration = CalibrationStore(cal.matrix_file, cal.characterization_file, config.station)
    if stage is None:
        from daemon.io.stage_client import StageClient

        stage = StageClient(session, config.station, src=f"nanoalign-daemon-{config.station}")
    ports = Ports(stage=stage, calibration=calibration, recorder=recorder, clock=clock, wall_ns=wall_ns)
    try:
        d = Daemon(config, ports, config_text)
    except BaseException:
        calibration.close()
        raise
    if session is not None:
        ports.endpoint = OperatorEndpoint(session, config.station, d.handle)
    return d


__all__ = ["AlignFactory", "Daemon", "Ports", "RecorderLike", "StageLink", "open_daemon", "tick_record",
           "vision_record"]
