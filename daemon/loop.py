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
import dataclasses
import json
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
from daemon.admission import Admission, image_size
from daemon.errors import NanoalignError
from daemon.io.api import Endpoint, LocalEndpoint, OperatorEndpoint
from daemon.io.audit import AuditLog
from daemon.io.calibration import CalibrationStore
from daemon.io.clock import Deadlines
from daemon.io.daemon_config import DaemonConfig
from daemon.io.realtime import PhaseBudget, PhaseClock, Slack, apply_realtime, restore_gc
from daemon.io.messages import (
    STATUS_COUNTERS,
    Event,
    Request,
    Status,
    encode_daemon_event,
    encode_status,
    shape_result,
)
from daemon.io.systemd import Notifier, log_line, status_text
from daemon.procedures import (
    AlignProcedure,
    CharacterizeProcedure,
    Done,
    Failed,
    Home,
    HomeProcedure,
    IdentifyProcedure,
    ModeMachine,
    Observation,
    Procedure,
    Progress,
    Pulse,
)
from daemon.records import (
    CommandRecord,
    RequestRecord,
    StageEventRecord,
    StateRecord,
    StaticRecord,
    TickRecord,
    VisionRecord,
)
from daemon.supervisor import Fault, Pending, Supervisor
from daemon.vision import FiducialResult, find_fiducial
from daemon.vision.warmup import warm as warm_vision
from daemon.vision.overlay import display_overlay
from daemon.vision.track import Tracker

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
    #: vision on a frame: (frame, vision config, keep intermediates) -> (FiducialResult, VisionRecord);
    #: a replay hands in the recorded results instead
    vision: Callable[..., Any] = field(default_factory=lambda: locate)


class Daemon:
    """The nanoalign daemon over its ``Ports``. ``run()`` until ``request_stop()``."""

    def __init__(self, config: DaemonConfig, ports: Ports, config_text: str = ""):
        self.config, self.ports, self.config_text = config, ports, config_text
        self.stage = ports.stage
        self.modes = ModeMachine()
        self.last_result: dict[str, Any] = {}
        self.target_px: tuple[float, float] | None = None
        self.counters = collections.Counter[str](dict.fromkeys(STATUS_COUNTERS, 0))  # all there from the start
        self.lateness_ms: collections.deque[float] = collections.deque(maxlen=2000)  # ~1 min of ticks
        self.admission = Admission(self)  # requests arrive on the endpoint's thread
        self._stop = threading.Event()
        self._procedure: Procedure | None = None
        self._procedure_request, self.progress = 0, Progress()
        self._saving: Saving | None = None  # a calibration being written, and its result
        self._supervisor = Supervisor(config.faults)
        self._last_frame_seq = -1
        self._last_frame_t = ports.clock()
        self._stage_was_alive = False
        self._events: list[str] = []
        self._state_memo: tuple[Any, StateRecord | None] = (None, None)  # the last state read, its record
        self.mark: FiducialResult | None = None  # the newest vision result
        self._tick = 0
        self._timer = Deadlines(config.period_s, clock=ports.clock)
        self.phase_clock = PhaseClock(ports.clock, PhaseBudget(config.realtime.budgets_ms()))
        self.sensing, self.slack = Sensing(config, ports), Slack(config.realtime, None, ports.clock)
        self.status_pacer, self.wake = StatusPacer(config), Wake(False, config.period_s)
        self.matrix: CharacteristicMatrix | None = ports.calibration.load_matrix()
        self.align_factory = AlignFactory(config, ports.calibration.load_characterization(),
                                          str(ports.calibration.characterization_file))

    @property
    def mode(self) -> str:
        return self.modes.mode.value

    @property
    def fault_reason(self) -> str:
        return self.modes.fault_reason

    def submit(self, op: str, payload: bytes = b"", who: str = "") -> Request:
        """Validate a request and queue it for the next tick, or raise NanoalignError saying why not
        (a refused request changes nothing). ``stop`` acts at once: 0 V now, whatever is queued."""
        return self.admission.submit(op, payload, who)

    def status(self) -> Status:
        return daemon_status(self)

    def _event(self, level: str, message: str) -> None:
        self._events.append(f"{level}: {message}")
        # events are rare: one line each for the journal (with its priority) or the terminal
        log_line(level, f"nanoalign daemon: {level}: {message}")
        self.ports.endpoint.publish_event(encode_daemon_event(
            Event(level=level, message=message, mode=self.mode, tick=self._tick, stamp_ns=self.ports.wall_ns())))

    def _fire(self, event: str, why: str, reason: str = "") -> None:
        if self.modes.fire(event, reason)[0] is not self.modes.mode or event == "fault":
            self.ports.notifier.status(status_text(self.config.station, self.mode, self.fault_reason))
            self._event(*(("error", f"fault: {reason}; stage commanded to 0 V") if event == "fault"
                          else ("info", f"mode {self.modes.mode}: {why}")))

    def fault(self, reason: str, result: dict[str, Any] | None = None) -> None:
        """Drive 0 V, latch ``fault`` with its reason and say so; a running procedure ends with
        ``result`` (what it had found) and the reason."""
        _quietly(self.stage.stop)  # the link may be gone; the stage's dead-man covers us then
        if self._procedure is not None:
            self._end({"success": False, "reason": reason, **(result or {})}, None)
        self._supervisor.clear(self.ports.clock())
        self._fire("fault", reason, reason)

    def _end(self, result: dict[str, Any], event: tuple[str, str] | None) -> None:
        """End the running procedure with ``result`` (its op the verb, tagged with its request)."""
        self.last_result = shape_result({"pulses": self.progress.pulses, **result, "op": self._procedure.verb,  # type: ignore[union-attr]
                                         "request": self._procedure_request})
        self._procedure, self._saving = None, None  # a calibration still being written stays unreported
        if event is not None:
            self._fire(*event)

    # ------------------------------------------------------------------ the loop
    def request_stop(self) -> None:
        self._stop.set()

    def run(self, max_ticks: int | None = None) -> None:
        """Tick on absolute deadlines until ``request_stop()`` (or ``max_ticks``): ``run_loop``."""
        run_loop(self, max_ticks)

    def shutdown(self) -> None:
        """Stop the stage (0 V), withdraw the endpoint, write pending calibration, close the
        recorder: nothing recorded is lost."""
        self.ports.notifier.stopping()
        _quietly(self.stage.stop)  # the link may be gone already: the stage's dead-man covers that
        self._event("info", "daemon shutting down: stage commanded to 0 V")
        for close in (self.ports.endpoint.close, self.stage.close, self.ports.calibration.close,
                      self.ports.recorder.close if self.ports.recorder else None, self.ports.notifier.close):
            _quietly(close)

    def tick(self, lateness_s: float = 0.0) -> TickRecord:
        """One tick: read -> sense -> decide -> act -> record, each phase timed (``phase_clock``)."""
        t0 = self.ports.clock()
        lap = self.phase_clock.start(t0, lateness_s)
        self._tick += 1
        self._events = []
        self.lateness_ms.append(lateness_s * 1e3)
        state, frame = self._read()
        lap()
        vision, vrec = self._sense(frame, t0)
        lap()
        step = self._decide(t0, state, frame, vision)
        lap()
        crec = self._act(step, state, t0)
        lap()
        rec = self._record(t0, lateness_s, state, frame, vision, vrec, crec)
        lap()
        return rec

    def _read(self):
        state, frame, alive = self.stage.state, self.stage.frame, bool(self.stage.alive)
        if alive != self._stage_was_alive:
            # said once per change, in any mode: an idle station should know its stage is gone
            self._event("info" if alive else "warn", "stage up" if alive else "stage gone (liveliness token withdrawn)")
            self._stage_was_alive = alive
            if alive:  # a stage (re)gained: its frames and states are awaited from now, not from the last process's
                self._last_frame_t = self.ports.clock()
                self._supervisor.stage_up(self.ports.wall_ns(), state)
        return state, frame

    def _sense(self, frame, t0: float) -> tuple[FiducialResult | None, VisionRecord | None]:
        if frame is None or frame.seq == self._last_frame_seq:
            return None, None
        self._last_frame_seq, self._last_frame_t = frame.seq, t0
        if self.target_px is None:  # the configured target, else the frame's centre
            t, (h, w) = self.config.align.target_px, frame.image.shape[:2]
            self.target_px = (t[0], t[1]) if t else ((w - 1) / 2.0, (h - 1) / 2.0)
        return sense(self, frame, t0)

    def _decide(self, now: float, state, frame, vision: FiducialResult | None):
        """The command (Pulse or Home) to send this tick, or None."""
        try:
            self._take_requests(state, now)
            if self._saving is not None:
                self._saved()
            if self._procedure is None:
                watch_idle(self, now, state)
            if self._procedure is None or self._saving is not None:
                return None
            return self._step(now, state, frame, vision)
        except NanoalignError as exc:
            self.fault(str(exc))
        except Exception as exc:  # a bug must still leave the stage at 0 V and the process up
            self.counters["decide_errors"] += 1
            self.fault(f"internal error while deciding: {type(exc).__name__}: {exc}")
        return None

    def _take_requests(self, state, now: float) -> None:
        for req in self.admission.take():
            take_request(self, req, state, now)

    def _start(self, req: Request, state) -> None:
        if req.op == "align" and req.target_px is not None:
            self.target_px = req.target_px
        self._procedure, why = make_procedure(self, req, state.um_per_count if state else paper.ENCODER_UM_PER_COUNT)
        self._procedure_request, self.progress = req.id, Progress(phase=why)
        self._supervisor.restart(self._last_frame_seq, state)  # only frames from now on
        self._fire(req.op, why)

    def _step(self, now: float, state, frame, vision):
        proc = self._procedure
        frame_age_s = now - self._last_frame_t if isinstance(proc, (IdentifyProcedure, AlignProcedure)) else None
        verdict = self._supervisor.check(now, self.ports.wall_ns(), state, bool(self.stage.alive), frame_age_s,
                                         self.stage.dropped)
        for w in self._supervisor.warnings:
            self._event("warn", w)
        if isinstance(verdict, Fault):
            raise NanoalignError(verdict.reason)
        if isinstance(verdict, Pending):
            return None
        mark = self._supervisor.evidence(frame, vision)
        if mark is None and proc.wants_frame and self._supervisor.frame_due(now, self.config.align.wait_for_frame_s):
            return None
        out = self.progress.note(proc.next(Observation(state, mark, limits_judged=True)))
        if isinstance(out, (Pulse, Home)):
            return out
        if isinstance(out, Done):
            self._finished(out)
        elif isinstance(out, Failed):
            self.fault(out.reason, out.result)
        return None

    def _finished(self, done: Done) -> None:
        """A procedure is done: keep what it found; a calibration is reported once it is on disk."""
        store = self.ports.calibration
        if isinstance(self._procedure, IdentifyProcedure):
            self.matrix = done.artifact
            self._saving = Saving(store.save_matrix(done.artifact, {"pulses": done.result["pulses"]}), done)
        elif isinstance(self._procedure, CharacterizeProcedure):
            self.align_factory.rebuild(done.artifact)
            self._saving = Saving(store.save_characterization(done.artifact), done)
        else:
            self._end(done.result, ("done", done.message))

    def _saved(self) -> None:
        """End the procedure whose calibration file is being written, once it is (or failed)."""
        result = self._saving.poll()  # type: ignore[union-attr]
        if result is None:
            return
        done, self._saving = self._saving.done, None  # type: ignore[union-attr]
        if "save_error" in result:
            self._event("error", f"could not save the calibration: {result['save_error']}")
        if isinstance(done.artifact, CharacterizationResult):
            self.align_factory.source = result["file"] or "characterisation (not saved)"
        self._end(result, ("done", done.message))

    def _act(self, step, state, t0: float) -> CommandRecord | None:
        if step is None:
            return None
        ttl_s = self.config.faults.pulse_ttl_s
        try:
            with self.admission.lock:
                if self.admission.stopping:  # a stop arrived during this tick: it wins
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
        if not publish(self, rec):
            self.counters["record_errors"] += 1
            if self.counters["record_errors"] == 1:
                self._event("warn", "recording or status publication failed (counted from now on)")
        return rec


def take_request(d: Daemon, req: Request, state, now: float) -> None:
    """One request the tick took: every accepted request ends in an event (and a procedure in a
    result): a stop or a reset with nothing to stop or clear says so too."""
    if req.op == "stop":
        d._supervisor.clear(now)
        why = f" ({req.reason})" if req.reason else ""
        if d._procedure is not None:
            d._end({"success": False, "reason": "stopped by the operator" + (f": {req.reason}" if req.reason else "")},
                   ("stop", f"stop requested: 0 V{why}"))
        else:
            d._event("info", f"stop: 0 V, nothing was running{why}")
        return
    why = d.modes.refusal(req.op)
    if why is not None:  # the mode changed since it was accepted: its result says why
        d.last_result = shape_result({"op": req.op, "success": False, "reason": f"refused: {why}", "pulses": 0,
                                      "request": req.id})
        d._event("warn", f"request {req.id} ({req.op}) refused at the tick: {why}")
    elif req.op == "reset":
        if d.mode == "fault":
            d._fire("reset", "fault reset by the operator")
        else:
            d._event("info", "reset: nothing to clear")
    elif req.op == "target":
        d.target_px = req.target_px
        d._event("info", f"target set to {req.target_px} px")
    else:
        d._start(req, state)


def watch_idle(d: Daemon, now: float, state) -> None:
    """Idle, the stage must stay put. Motion nobody here commanded is a fault (0 V at once: a
    stop is obeyed from anyone, so it also ends a stranger's jog); a restarted stage (its clock went
    back, its counts begin again) is said as what it is. Either way the last result (an alignment
    the stage no longer holds) is marked invalid."""
    sup = d._supervisor
    moved = sup.foreign_motion(now, state) if d.stage.alive else None
    for why in (sup.restarted, moved):
        if why and d.last_result:
            d.last_result = {**d.last_result, "valid": False, "invalidated": why}
    if sup.restarted:
        d._event("warn", f"{sup.restarted}; home it before aligning")
        sup.restarted = ""
    if moved is not None:
        d.fault(moved)


def run_loop(d: Daemon, max_ticks: int | None = None) -> None:
    """``Daemon.run``: the ``[realtime]`` settings applied to this thread (each refusal said
    once), then ticks on absolute deadlines; the slack after a tick, before the sleep, is where
    the garbage collector runs (never inside a tick). The vision kernels are compiled (or loaded
    from their cache) first, so that no tick pays for it."""
    warmed = warm_vision()
    if d.ports.recorder is not None:
        d.ports.recorder.log_static(static_record(d))
    applied = apply_realtime(d.config.realtime)
    for level, line in zip(applied.levels, applied.lines):
        d._event(level, line)
    d._event("info", vision_path_line(warmed))
    d.slack = Slack(d.config.realtime, applied.tid if applied.realtime else None, d.ports.clock)
    if d.config.realtime.wake_on_arrival and hasattr(d.stage, "on_frame"):
        d.wake = Wake(True, d.config.period_s, d.ports.clock)
        d.stage.on_frame, d.admission.on_queued = d.wake.frame, d.wake.request
    d._timer.start()
    d.ports.notifier.ready(f"station {d.config.station}: idle")
    try:
        while not d._stop.is_set() and (max_ticks is None or d._tick < max_ticks):
            d.wake.arm(d, d.tick(d.wake.wait(d._timer)))
            d.ports.notifier.watchdog()
            d.slack.run(d._timer.next_s)
    finally:
        if d.config.realtime.gc_in_slack:
            restore_gc()


def vision_path_line(warmed_s: float) -> str:
    """What vision runs on, said once at start: the compiled kernels (and what loading or, on a
    first start, compiling them took) or numpy, and why."""
    from daemon.vision import _kernels

    if not _kernels.ENABLED:
        return f"vision on numpy ({_kernels.WHY_NOT})"
    return f"vision on compiled kernels (ready in {warmed_s:.1f} s; a first start compiles them, later ones load them)"


class Wake:
    """The loop's early wake-up. After a tick of a running procedure that wants the camera and
    sent no command (it waits for a frame of a pulse's result, or a standstill frame), the next
    frame's arrival wakes the loop at once instead of at the next deadline; idle, a request does.
    That tick runs early and the schedule restarts from it (``Deadlines.woken``): a tick that sent
    a command is always followed by a full period, so commands still leave at most once per
    period. Its lateness is the time from the arrival to the tick."""

    def __init__(self, enabled: bool, period_s: float, clock: Callable[[], float] = time.monotonic):
        self.enabled, self.period_s, self._clock = enabled, period_s, clock
        self._event = threading.Event()
        self._frames = self._requests = False
        self._seen_seq = -1
        self._at_s = 0.0  # when the event was set
        self.early = 0  # ticks run early

    def frame(self, fr) -> None:
        """A frame arrived (the stage link's thread)."""
        if self._frames and fr.seq > self._seen_seq and not self._event.is_set():
            self._at_s = self._clock()
            self._event.set()

    def request(self) -> None:
        """A request was queued (the endpoint's thread)."""
        if self._requests and not self._event.is_set():
            self._at_s = self._clock()
            self._event.set()

    def arm(self, d: Daemon, rec: TickRecord) -> None:
        """After a tick (the loop's thread): what may wake the next one early."""
        self._event.clear()
        if not self.enabled:
            return
        proc = d._procedure
        self._seen_seq = rec.frame_seq if rec.frame_seq is not None else -1
        self._frames = proc is not None and proc.wants_frame and rec.command is None and d._saving is None
        self._requests = proc is None
        fr = d.stage.frame
        if self._frames and fr is not None and fr.seq > self._seen_seq:
            self.frame(fr)  # it arrived during the tick
        elif self._requests and d.admission.waiting():
            self.request()

    def wait(self, timer: Deadlines) -> float:
        """Until the next deadline or an early wake-up, whichever first; the tick's lateness (s)."""
        if self._frames or self._requests:
            left = timer.next_s - self._clock()
            if left > 0 and self._event.wait(left):
                now = self._clock()
                if now < timer.next_s:
                    self.early += 1
                    return timer.woken(now, max(0.0, now - self._at_s))
        return timer.wait()


def sense(d: Daemon, frame, t0: float) -> tuple[FiducialResult | None, VisionRecord | None]:
    """The sense phase on a new frame: vision when it is due (``Sensing``), the result kept."""
    if not d.sensing.due(t0, d._procedure is not None):
        return None, None  # idle: vision at its lower rate
    # intermediates only for frames whose image is recorded: they are for display
    keep = d.ports.recorder is not None and d.ports.recorder.wants_image()
    vision, vrec = d.sensing.locate(frame, keep)
    d.counters["vision_errors"] += vision.reason.startswith("vision error")
    d.mark = vision
    return vision, vrec


class Sensing:
    """Vision on new frames, no more than needed: every frame while a procedure runs, at
    ``realtime.idle_vision_hz`` otherwise (enough for the status and the live view); with
    ``realtime.roi_tracking`` the mark is measured around its last fit (``daemon.vision.track``),
    the full frame searched only when that loses it."""

    def __init__(self, config: DaemonConfig, ports: Ports | None = None):
        """``ports.vision``: the full search (``locate``; a replay hands in the recorded results,
        and then nothing is tracked here), looked up at each frame."""
        rt, self.vision_config, self._ports = config.realtime, config.vision, ports
        self.idle_period_s = 1.0 / rt.idle_vision_hz if rt.idle_vision_hz > 0 else 0.0
        # the search looked up at each call: a test may replace find_fiducial
        self.tracker = Tracker(config.vision, lambda img, cfg: find_fiducial(img, cfg)) if rt.roi_tracking else None
        self._last_s = -float("inf")
        self.tracked = False  # the last result came from the tracker (a replay re-runs it the same way)

    def due(self, now_s: float, busy: bool) -> bool:
        """Whether a new frame at ``now_s`` gets vision (``busy``: a procedure runs)."""
        if busy or now_s - self._last_s >= self.idle_period_s - 1e-6:
            self._last_s = now_s
            return True
        return False

    def locate(self, frame, keep_intermediates: bool) -> tuple[FiducialResult, VisionRecord]:
        """Vision on one frame, contained (``locate``); a frame kept for display gets the full
        search, its intermediates in the frame's coordinates."""
        full = self._ports.vision if self._ports is not None else locate
        self.tracked = False
        if self.tracker is None or keep_intermediates or full is not locate:
            vision, vrec = full(frame, self.vision_config, keep_intermediates)
            if self.tracker is not None:
                self.tracker.seen(vision)
            return vision, vrec
        a, tracked = time.perf_counter(), self.tracker.tracked
        try:
            vision = self.tracker.find(frame.image)
        except Exception as exc:  # an odd frame must not end the process
            vision = FiducialResult(found=False, reason=f"vision error: {type(exc).__name__}: {exc}")
        self.tracked = self.tracker.tracked > tracked
        return vision, vision_record(frame.seq, vision, (time.perf_counter() - a) * 1e3)


def publish(d: Daemon, rec: TickRecord) -> bool:
    """Hand the tick to the recorder and publish the status; False when either failed (a
    recorder or publisher fault never stops the loop)."""
    try:
        if d.ports.recorder is not None:
            d.ports.recorder.log_tick(rec)
        if d.status_pacer.due(d, rec.tick, rec.t_s):
            d.ports.endpoint.publish_status(encode_status(d.status()))
        return True
    except Exception:
        return False


class StatusPacer:
    """When the status is published: at ``realtime.busy_status_hz`` while a procedure runs, at
    ``realtime.idle_status_hz`` otherwise (0: every ``status_every`` ticks), and at once when
    something a client waits on changes (mode, fault, result, target, stage liveliness, homing,
    calibration, an event; idle also the encoder counts: someone moving the stage)."""

    def __init__(self, config: DaemonConfig):
        rt = config.realtime
        self.every = config.status_every
        self.idle_s, self.busy_s = (1.0 / hz - 1e-4 if hz > 0 else 0.0 for hz in (rt.idle_status_hz, rt.busy_status_hz))
        self._key: tuple = ()
        self._last_s = -float("inf")

    def due(self, d: Daemon, tick: int, now_s: float) -> bool:
        if tick % self.every:
            return False
        st, busy = d.stage.state, d._procedure is not None
        key = (d.mode, d.fault_reason, d.last_result, d.target_px, bool(d.stage.alive),
               st.counts if st and not busy else None, st.homed if st else None, id(d.matrix), d.align_factory.source)
        if not d._events and key == self._key and now_s - self._last_s < (self.busy_s if busy else self.idle_s):
            return False
        self._key, self._last_s = key, now_s
        return True


def _quietly(fn: Callable[[], Any] | None) -> None:
    """Call ``fn`` for its effect on the way down; an error there must not hide the first one."""
    try:
        if fn is not None:
            fn()
    except Exception:
        pass


class Saving:
    """A finished procedure whose calibration file is being written (a ``Future`` of its path)."""

    def __init__(self, future: Any, done: Done):
        self.future, self.done = future, done

    def poll(self) -> dict[str, Any] | None:
        """The procedure's result with ``file`` (or ``save_error``) once written, else None."""
        if not self.future.done():
            return None
        result = dict(self.done.result)
        try:
            path = self.future.result()
            result["file"] = str(Path(path).resolve()) if path else ""
        except Exception as exc:  # kept in memory, not on disk: the result says so
            result["file"], result["save_error"] = "", str(exc)
        return result


class AlignFactory:
    """The alignment positioners, (re)built from the step models. The dp and belief controllers
    solve their policies (seconds): a rebuild does that off the loop's thread and swaps it in when
    ready; until then the previous factory stays in use (at start the solve is part of start-up)."""

    def __init__(self, config: DaemonConfig, characterization: CharacterizationResult | None = None,
                 source: str = ""):
        """Step models from ``characterization`` (read from ``source``) when there is one, else
        the paper's Table 1."""
        self._align = config.align
        self.source = source if characterization is not None else "Table 1 (paper)"
        self._factory = self._build(step_models(characterization))

    def _build(self, models):
        a = self._align
        return make_positioner_factory(a.controller, models, a.tolerance_um - a.margin_um, stop_on=a.stop_on,
                                       confidence=a.confidence, vision_sd_um=a.vision_sd_um, adapt_gain=a.adapt_gain)

    def get(self):
        return self._factory

    def rebuild(self, characterization: CharacterizationResult) -> None:
        def build() -> None:
            self._factory = self._build(step_models(characterization))

        if self._align.controller in ("dp", "belief"):
            threading.Thread(target=build, name=f"{self._align.controller}-solve", daemon=True).start()
        else:
            build()


def daemon_status(d: Daemon) -> Status:
    """The daemon's status as published (docs/api.md)."""
    v = d.mark
    st = d.stage.state if d.stage.alive else None  # a gone stage's last counts are not where it is
    phases = d.phase_clock.budget.summary()  # cached: refreshed every 33 ticks, not sorted per status
    lat = phases["lateness"] if d.phase_clock.budget.ticks else None
    return Status(
        software=f"nanoalign {__version__}", station=d.config.station, mode=d.mode,
        fault=d.fault_reason, tick=d._tick, stage_alive=bool(d.stage.alive),
        counts=tuple(st.counts) if st else None, homed=st.homed if st else False, target_px=d.target_px,
        matrix=tuple(map(tuple, np.asarray(d.matrix.matrix).tolist())) if d.matrix else None,
        step_models=d.align_factory.source,
        mark={"found": v.found, "reason": v.reason, "center_px": list(v.center_px) if v.found else None,
              "radius_px": v.radius_px if v.found else None} if v else None,
        last_result=d.last_result,
        lateness_ms={"p50": lat["p50"], "p99": lat["p99"], "max": lat["max"]} if lat else None,
        overruns=d._timer.overruns, phases_ms={**phases, "gc": d.slack.summary()},
        counters={**d.counters, **({"early_ticks": d.wake.early} if d.wake.enabled else {})},
        progress={"pulses": d.progress.pulses, "phase": d.progress.phase,
                  "error_nm": [v * 1e3 for v in e] if (e := mark_error_um(d)) else None}
        if d._procedure is not None else None)


def static_record(d: Daemon) -> StaticRecord:
    """The run's constants, logged once: configuration and calibration."""
    st = d.stage.state
    return StaticRecord(
        station=d.config.station, period_s=d.config.period_s, image_size_px=image_size(d.stage.frame),
        um_per_count=st.um_per_count if st else paper.ENCODER_UM_PER_COUNT,
        stage_from_image=tuple(map(tuple, np.linalg.inv(np.asarray(d.matrix.matrix)).tolist()))
        if d.matrix else None,
        target_px=d.target_px, tolerance_um=d.config.align.tolerance_um,
        controller=d.config.align.controller, config_toml=d.config_text, **replay_static(d))


def replay_static(d: Daemon) -> dict[str, Any]:
    """What a replay needs of the start: the effective config, the calibration files in force
    (verbatim), the software, the stage link's sender name and, for a simulated stage, its setup."""
    def text(path, in_force: bool) -> str:
        try:
            return Path(path).read_text(encoding="utf-8") if in_force and path and Path(path).exists() else ""
        except OSError:
            return ""

    cal, sim = d.ports.calibration, getattr(d.stage, "stage", None)
    simulation = ""
    if sim is not None and dataclasses.is_dataclass(getattr(sim, "config", None)):
        simulation = json.dumps({"seed": sim.seed, "config": dataclasses.asdict(sim.config)})
    return dict(software=f"nanoalign {__version__}", config_json=json.dumps(dataclasses.asdict(d.config)),
                matrix_json=text(cal.matrix_file, d.matrix is not None),
                characterization_json=text(cal.characterization_file, d.align_factory.source != "Table 1 (paper)"),
                step_models=d.align_factory.source, stage_src=str(getattr(d.stage, "src", "")),
                simulation_json=simulation)


def make_procedure(d: Daemon, req: Request, um_per_count: float) -> tuple[Procedure, str]:
    """The procedure a start request asks for, and the line that says what it does."""
    if req.op == "home":
        return HomeProcedure(), "going to the reference mark"
    if req.op == "characterize":
        plan = paper_plan(req.repetitions or 50)
        return (CharacterizeProcedure(CharacterizationPlanner(plan, um_per_count)),
                f"characterising the motors: {plan.recorded_pulses} recorded pulses")
    if req.op == "identify":
        # the search's moves are known from the encoder; 50 nm is plenty for identification
        stepper = IdentificationStepper(paper_positioner_factory(0.05), frames_per_point=2, um_per_count=um_per_count)
        return IdentifyProcedure(stepper), "characteristic-matrix search"
    assert d.matrix is not None and d.target_px is not None  # checked at admission
    stepper = AlignmentStepper(d.matrix, d.target_px, d.align_factory.get(), d.config.align.alignment(),
                               um_per_count=um_per_count)
    return AlignProcedure(stepper), f"to target {d.target_px} px"


def step_models(characterization: CharacterizationResult | None) -> tuple[StepModel, StepModel]:
    if characterization is None:
        return (StepModel.paper("x"), StepModel.paper("y"))
    return (characterization.to_step_model("x"), characterization.to_step_model("y"))


def mark_error_um(d: Daemon) -> tuple[float, float] | None:
    """target − mark through the matrix (µm), from the newest vision result; None without one."""
    v = d.mark
    if v is None or not v.found or d.matrix is None or d.target_px is None:
        return None
    key = (v, d.target_px, d.matrix)  # asked twice a tick (record, status), changes with a new mark
    if _ERROR_CACHE[0] is not None and all(a is b for a, b in zip(_ERROR_CACHE[0], key)):
        return _ERROR_CACHE[1]
    e = d.matrix.stage_from_image(np.asarray(d.target_px) - np.asarray(v.center_px))
    _ERROR_CACHE[:] = [key, (float(e[0]), float(e[1]))]
    return _ERROR_CACHE[1]


_ERROR_CACHE: list[Any] = [None, None]  # (mark, target, matrix) -> mark_error_um


def tick_record(d: Daemon, t0, lateness_s, state, frame, vision, vrec, crec) -> TickRecord:
    """One record of everything the tick read, sensed, decided and did."""
    error_um = mark_error_um(d)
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
        command=crec, events=tuple(d._events), phases_ms=d.phase_clock.laps_ms(),
        goal_um=getattr(d._procedure, "goal_um", None),
        **replay_inputs(d, state, frame, vision))


_STATE_FIELDS = tuple(f.name for f in dataclasses.fields(StateRecord))


def _state_record(d: Daemon, state) -> StateRecord:
    """The record of the state read, built once per state: ticks outnumber new states when idle."""
    if d._state_memo[0] is not state:
        d._state_memo = (state, StateRecord(**{name: getattr(state, name) for name in _STATE_FIELDS}))
    return d._state_memo[1]


def replay_inputs(d: Daemon, state, frame, vision) -> dict[str, Any]:
    """The TickRecord fields a replay feeds back (docs/recording.md): the state read, every field;
    the frame's stamp and size; the vision result; the frame a decision was taken on (the
    supervisor's evidence used it this tick); the requests taken; the stage events since the last
    tick; the last result."""
    events = getattr(d.stage, "events", None)
    seen = getattr(d, "_replay_event_seq", -1)
    newest = events[-1].seq if events else seen  # O(1): most ticks have no new stage event
    if newest < seen:  # the stage restarted its numbering
        seen = -1
    new = [e for e in list(events) if e.seq > seen] if events is not None and newest > seen else []
    d._replay_event_seq = max([seen, *(e.seq for e in new)])  # type: ignore[attr-defined]
    used = vision is not None and frame is not None and d._supervisor.used_frame_seq == frame.seq
    return dict(
        state=_state_record(d, state) if state is not None else None,
        stage_alive=bool(d.stage.alive), frame_stamp_ns=frame.stamp_ns if frame is not None else None,
        frame_size_px=(frame.image.shape[1], frame.image.shape[0]) if frame is not None else None,
        vision_result=vision, vision_tracked=vision is not None and d.sensing.tracked,
        decision_image=frame.image if used else None,
        requests=tuple(RequestRecord(r.op, r.id, r.target_px, r.repetitions, r.who) for r in d.admission.taken),
        stage_events=tuple(StageEventRecord(e.seq, e.stamp_ns, e.kind, e.message, e.cmd_seq, getattr(e, "src", ""),
                                            getattr(e, "reason", "")) for e in new),
        last_result=d.last_result or None)


def locate(frame, config, keep_intermediates: bool) -> tuple[FiducialResult, VisionRecord]:
    """Vision on one frame, contained: an exception is a result with ``found=False`` and a
    reason starting "vision error", never the end of the process."""
    a = time.perf_counter()
    try:
        vision = find_fiducial(frame.image, config, keep_intermediates=keep_intermediates)
    except Exception as exc:  # an odd frame must not end the process
        vision = FiducialResult(found=False, reason=f"vision error: {type(exc).__name__}: {exc}")
    return vision, vision_record(frame.seq, vision, (time.perf_counter() - a) * 1e3)


def vision_record(frame_seq: int, v: FiducialResult, elapsed_ms: float) -> VisionRecord:
    o = display_overlay(v)
    return VisionRecord(frame_seq=frame_seq, found=v.found, reason=v.reason, center_px=tuple(v.center_px),
                        radius_px=v.radius_px, covariance_px2=v.covariance_px2, rms_residual_px=v.rms_residual_px,
                        coverage=v.coverage, n_edge_points=v.n_edge_points, elapsed_ms=elapsed_ms,
                        edge_points_px=o.edge_points_px, edge_inliers=o.edge_inliers, binary=o.binary,
                        binary_factor=o.binary_factor)


def claim_stage(stage, wait_s: float) -> None:
    """Take the stage's ownership lease at start when the stage is up (StageOwnedError, naming
    the owner, when another controller holds it); a stage not up yet is claimed by the first
    command sent to it."""
    from daemon.io.stage_client import StageOwnedError

    try:
        stage.wait_alive(wait_s)
        stage.claim()
    except StageOwnedError:
        raise
    except NanoalignError:
        pass


def open_daemon(config: DaemonConfig, session=None, *, stage: StageLink | None = None,
                recorder: RecorderLike | None = None, config_text: str = "",
                clock: Callable[[], float] = time.monotonic, wall_ns: Callable[[], int] = time.time_ns) -> Daemon:
    """Wire a daemon: on a Zenoh ``session`` (its stage client and operator endpoint), or, with
    ``session=None``, on the given ``stage`` link alone (lock-step runs, replays: no network).
    A corrupt calibration file is refused here with a clear error."""
    cal = config.calibration
    # in lock-step (no session) a save is written in the tick: the run stays reproducible
    calibration = CalibrationStore(cal.matrix_file, cal.characterization_file, config.station, inline=session is None)
    if stage is None:
        from daemon.io.stage_client import StageClient

        # the loop reads the state once a tick: the newest only, without a Python callback per state
        stage = StageClient(session, config.station, src=f"nanoalign-daemon-{config.station}", latest_state=True)
    ports = Ports(stage=stage, calibration=calibration, recorder=recorder, clock=clock, wall_ns=wall_ns)
    try:
        d = Daemon(config, ports, config_text)
        if session is not None:
            claim_stage(stage, config.faults.stage_timeout_s * 4)  # a second daemon is refused here
    except BaseException:
        calibration.close()
        if session is not None:
            stage.close()
        raise
    if session is not None:
        a = config.audit
        ports.endpoint = OperatorEndpoint(session, config.station, submit=d.submit, status=d.status,
                                          refused=lambda: d.counters.update(["requests_refused"]),
                                          audit=AuditLog(a.file, a.max_bytes, a.backups) if a.file else None)
    return d


__all__ = ["AlignFactory", "Daemon", "Ports", "RecorderLike", "StageLink", "locate", "open_daemon", "static_record",
           "tick_record", "vision_record"]
