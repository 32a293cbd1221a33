"""The Rerun recorder: every loop tick to an .rrd file and/or a live viewer, off the control thread.

The loop hands one ``TickRecord`` per tick to ``Recorder.log_tick``, which only appends it to a
bounded queue (about a microsecond, never blocks, does not even wake the background thread); a
background thread, polling the queue every ``flush_tick_s``, makes every Rerun call:
it sets the tick's time (``tick`` sequence, ``time`` wall-clock timestamp from ``stamp_ns``,
``loop_s`` the tick's deadline on the daemon's clock) and logs the tick's values. When the
queue is full the *oldest* queued tick is dropped and counted (``Recorder.dropped``, also
logged as ``recorder/dropped``): the recording loses history, the loop never waits.

Entity paths mirror the modules (all scalars are ``rr.Scalars``)::

    config/toml                 static TextDocument: the effective configuration
    config/summary              static TextDocument (markdown): station, period, calibration, ...
    calibration/stage_from_image  static Tensor 2x2 (µm per px), when calibrated
    camera/image                EncodedImage (JPEG) or Image (raw mono8), every n-th new frame
    camera/image/bounds         static Boxes2D: the frame's outline (width x height px)
    camera/image/center         Points2D: the mark's centre (cleared when not found)
    camera/image/circle         Ellipses2D: the fitted circle (cleared when not found)
    camera/image/target         Points2D: the target point, on change
    camera/frame_seq            newest frame's sequence number, on change
    stage/counts/{x,y}          encoder counts
    stage/position_um/{x,y}     µm
    stage/output_v/{x,y}        drive units (±1.0 V)
    stage/state_age_ms          age of the newest stage state
    vision/found                1 or 0, per processed frame
    vision/reason               TextLog (WARN) when not found
    vision/center_px/{x,y}      px (x = column, y = row, pixel centres at integers)
    vision/sd_px/{x,y}          sqrt of the covariance's diagonal, px
    vision/radius_px, vision/rms_residual_px, vision/coverage, vision/n_edge_points,
    vision/elapsed_ms
    control/error_um/{x,y}      target - mark through stage_from_image, µm
    control/estimate_um/{x,y}   Kalman estimate of the stage position, µm
    control/estimate_sd_um/{x,y}
    control/command/{vx,vy}     the pulse's voltages (drive units)
    control/command/on_s        the pulse's on-time, s
    loop/lateness_ms, loop/busy_ms, loop/overruns
    loop/mode                   TextLog on change
    events                      TextLog; a "level: message" event gets that level
                                (error -> ERROR, warn -> WARN, info -> INFO, debug -> DEBUG)
    recorder/dropped            cumulative ticks dropped because the queue was full

Pixel coordinates: nanoalign puts pixel *centres* at integers (OpenCV); Rerun draws pixel
(i, j) over [i, i + 1] x [j, j + 1], so overlays on ``camera/image`` are shifted by +0.5 px to
land on the right spot. The scalars under ``vision/`` are in nanoalign's convention.

Shutdown: ``close()`` drains the queue, flushes and disconnects, so the file gets its RRD
footer and ``rerun rrd verify`` passes. It is idempotent and re-entrant (safe to call again
from a SIGTERM-triggered shutdown path, or from a signal handler that interrupted
``log_tick``). A process killed without ``close`` keeps what was flushed, up to about
2 x ``flush_tick_s`` before the kill (the thread's poll plus Rerun's batcher), but the file lacks
its footer.
"""

from __future__ import annotations

import collections
import logging
import math
import socket
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from daemon.errors import ConfigError
from daemon.schema import load_section, rule
from daemon.records import StaticRecord, TickRecord, VisionRecord

_log = logging.getLogger(__name__)

#: Rerun text-log levels of the loop's "level: message" events.
_LEVELS = {"error": "ERROR", "fault": "ERROR", "critical": "CRITICAL", "warn": "WARN",
           "warning": "WARN", "info": "INFO", "debug": "DEBUG", "trace": "TRACE"}

_CENTER_COLOR = (255, 64, 32)
_CIRCLE_COLOR = (255, 200, 0)
_TARGET_COLOR = (32, 220, 64)
_BOUNDS_COLOR = (128, 128, 128)


@dataclass(frozen=True)
class RerunConfig:
    """The ``[recording]`` section: where the recording goes and what it holds.

    ``path`` is an .rrd file path; ``{station}`` and ``{time}`` (UTC, ``YYYYmmddTHHMMSSZ``) are
    filled in at start; empty = no file. ``serve_grpc`` hosts a gRPC server a viewer connects to
    (``rerun --connect rerun+http://127.0.0.1:PORT/proxy``), bound to loopback unless
    ``grpc_bind`` says otherwise. With neither a file nor a server the recorder is inactive.
    """

    enabled: bool = True
    path: str = ""
    serve_grpc: bool = False
    grpc_bind: str = "127.0.0.1"
    grpc_port: int = rule(9876, min=1, max=65535)
    #: memory the gRPC server keeps for late-joining viewers (Rerun size string, e.g. "256MiB")
    grpc_memory_limit: str = "256MiB"
    #: log every n-th new frame (0 = no images); the overlays are logged for every frame
    image_every_n: int = rule(10, min=0, max=1_000_000)
    image_format: str = rule("jpeg", choices=("jpeg", "raw"))
    jpeg_quality: int = rule(85, min=1, max=100)
    #: Rerun's chunk batcher flush period and the recorder thread's poll period (s): a crash
    #: loses about twice this much; every flush writes one chunk per entity, so a short period
    #: makes large files (at 33 Hz: 0.05 s ~62 MB/min, 0.2 s ~24, 1 s ~8; docs/benchmarks.md)
    flush_tick_s: float = rule(0.2, gt=0.0, max=10.0)
    #: ticks queued for the background thread before the oldest are dropped
    queue_max: int = rule(512, min=1, max=1_000_000)
    #: write the RRD footer (a chunk manifest) at close; it costs memory that grows with the
    #: number of chunks for the life of the file: turn it off for recordings of many hours
    write_footer: bool = True
    #: send the default blueprint (camera view with overlays, time series, events)
    blueprint: bool = True

    def __post_init__(self) -> None:
        try:
            self.path.format(station="s", time="t")
        except (KeyError, IndexError, ValueError) as exc:
            raise ConfigError(
                f"recording.path = {self.path!r}: only {{station}} and {{time}} placeholders are allowed"
            ) from exc
        if not self.grpc_bind.strip():
            raise ConfigError(f"recording.grpc_bind = {self.grpc_bind!r}: expected an IP address")


def load_rerun_config(mapping: Mapping[str, Any] | None) -> RerunConfig:
    """Type the daemon config's raw ``[recording]`` table; errors name ``recording.<key>``."""
    return load_section(RerunConfig, mapping, "recording")


def resolve_path(template: str, station: str, now_s: float | None = None) -> str:
    """Fill ``{station}`` and ``{time}`` (UTC, second resolution) into an .rrd path template."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(time.time() if now_s is None else now_s))
    return template.format(station=station, time=stamp)


def default_blueprint() -> Any:
    """Camera image with overlays; errors, commands, loop timing as time series; the events."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="camera/image", name="camera"),
                rrb.TextLogView(origin="events", name="events"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="control/error_um", name="error (µm)"),
                rrb.TimeSeriesView(origin="control/command", contents=["control/command/vx", "control/command/vy"],
                                   name="command (drive units)"),
                rrb.TimeSeriesView(origin="stage/position_um", name="stage position (µm)"),
                rrb.TimeSeriesView(origin="loop", contents=["loop/lateness_ms", "loop/busy_ms"], name="loop (ms)"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _check_port_free(bind: str, port: int) -> None:
    # Rerun's server only logs "address in use" from its own thread and carries on without
    # serving: find out here, where it can still be a clear error.
    try:
        with socket.socket(socket.AF_INET6 if ":" in bind else socket.AF_INET, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((bind, port))
    except OSError as exc:
        raise ConfigError(f"recording.grpc_port = {port}: cannot listen on {bind}:{port} ({exc})") from exc


def _yield_gil() -> None:
    # A tick is ~1-2 ms of Python holding the GIL; the control thread waking meanwhile would
    # wait for it (up to the 5 ms switch interval). Releasing the GIL twice per tick bounds that
    # wait to about a millisecond; it costs some throughput (see docs/benchmarks.md).
    time.sleep(0)


class _Stop:
    """Queue sentinel: the worker exits when it reaches it (after everything queued before)."""


class Recorder:
    """Records static constants once and every tick to Rerun, from a background thread.

    ``config``: the ``[recording]`` section (typed, or the raw table, typed here with errors
    naming ``recording.<key>``); ``app_id``: Rerun application id;
    ``recording_id``: defaults to a fresh UUID (``self.recording_id``); ``station`` fills the
    path's ``{station}``. An explicit ``rr.RecordingStream`` is used, never the global one.

    Attributes: ``path`` (the resolved .rrd path or None), ``grpc_uri`` (or None), ``active``
    (False when disabled or with no sink: every call is then a no-op), ``dropped`` (ticks
    dropped because the queue was full), ``errors`` (ticks whose logging raised; the first
    error is logged), ``logged`` (ticks written), ``images`` (frames written).
    """

    def __init__(self, config: RerunConfig | Mapping[str, Any] | None, app_id: str = "nanoalign",
                 recording_id: str | None = None, *, station: str = "") -> None:
        if not isinstance(config, RerunConfig):  # the daemon config's raw [recording] table
            config = load_rerun_config(config)
        self.config = config
        self.recording_id = recording_id or str(uuid.uuid4())
        self.path: str | None = None
        self.grpc_uri: str | None = None
        self.dropped = 0
        self.errors = 0
        self.logged = 0
        self.images = 0
        self._closed = False
        self._closing = False
        self._drained = True
        self._close_lock = threading.RLock()
        # RLock: a signal handler that interrupts log_tick in the main thread may call close(),
        # which takes this lock again in the same thread.
        self._lock = threading.RLock()
        self._queue: collections.deque[Any] = collections.deque()
        self._ticks_queued = 0  # ticks in the queue (the static record does not count)
        self._wake = threading.Event()
        self._abort = False
        self._frames_seen = 0
        self._rec: Any = None
        self._thread: threading.Thread | None = None
        # the worker's memory of what it logged last (logged on change only)
        self._last_mode: str | None = None
        self._last_target: tuple[float, float] | None = None
        self._last_frame_seq: int | None = None
        self._last_dropped = 0

        self.active = bool(config.enabled and (config.path or config.serve_grpc))
        if not self.active:
            return

        import rerun as rr

        self._rr = rr
        sinks: list[Any] = []
        if config.path:
            self.path = resolve_path(config.path, station)
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(self.path, write_footer=config.write_footer))
        if config.serve_grpc:
            _check_port_free(config.grpc_bind, config.grpc_port)
            server = rr.GrpcServerSink(bind_ip=config.grpc_bind, port=config.grpc_port,
                                       server_memory_limit=config.grpc_memory_limit)
            self.grpc_uri = server.uri
            sinks.append(server)
        self._rec = rr.RecordingStream(
            app_id, recording_id=self.recording_id,
            batcher_config=rr.ChunkBatcherConfig(flush_tick=config.flush_tick_s),
        )
        self._rec.set_sinks(*sinks, default_blueprint=default_blueprint() if config.blueprint else None)
        if station:
            self._rec.send_recording_name(f"{station} {resolve_path('{time}', station)}")
        self._thread = threading.Thread(target=self._run, name="rerun-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ calling thread
    def log_static(self, record: StaticRecord) -> bool:
        """Queue the run's constants, to be logged once as static (never dropped)."""
        return self._put(("static", record), force=True)

    def wants_image(self) -> bool:
        """Whether the next tick that carries a new frame will have its image recorded (so the
        caller can keep the vision intermediates for that frame only)."""
        n = self.config.image_every_n
        return self.active and n > 0 and self._frames_seen % n == 0

    def log_tick(self, record: TickRecord) -> bool:
        """Queue one tick; returns at once. Never blocks: a full queue drops its oldest tick.

        Returns False when the recorder is inactive or closed (the tick is not recorded). The
        record (and its image array) is kept by reference until written: do not mutate it.
        """
        if not self.active or self._closed:
            return False
        log_image = False
        if record.image is not None and self.config.image_every_n > 0:
            # count frames here, so skipped frames are never held in the queue
            log_image = self._frames_seen % self.config.image_every_n == 0
            self._frames_seen += 1
        return self._put((record, log_image), force=False)

    def _put(self, item: Any, force: bool) -> bool:
        if not self.active:
            return False
        with self._lock:
            if self._closed:
                return False
            if not force:
                if self._ticks_queued >= self.config.queue_max:
                    # drop the oldest *tick* (the static record stays)
                    for i, old in enumerate(self._queue):
                        if isinstance(old, tuple) and isinstance(old[0], TickRecord):
                            del self._queue[i]
                            self._ticks_queued -= 1
                            self.dropped += 1
                            break
                self._ticks_queued += 1
            self._queue.append(item)
            urgent = force or self._ticks_queued * 2 >= self.config.queue_max
        if urgent:
            # Waking the thread costs a futex syscall (~30 µs on a VM); otherwise it polls
            # every flush_tick_s, so a tick waits at most that long before it is logged.
            self._wake.set()
        if self._closed:
            # a signal handler ran close() while this call was in progress: the item may sit
            # behind the stop sentinel, where it would never be written
            with self._lock:
                for i, queued in enumerate(self._queue):
                    if queued is item:
                        del self._queue[i]
                        self._ticks_queued -= 0 if force else 1
                        return False
        return True

    def close(self, timeout_s: float = 5.0) -> bool:
        """Write what is queued, flush, disconnect (the file gets its footer). Idempotent.

        Waits at most ``timeout_s`` for the queue to drain; ticks still queued after that are
        counted as dropped and the file is closed without them. Returns True when everything
        queued was written (a re-entrant call from a signal handler returns at once).
        """
        with self._close_lock:
            # _closing, not _closed: a signal handler re-entering close() while this very call
            # is under way (same thread, RLock) must return, not close a second time
            if self._closing:
                return self._drained
            self._closing = True
            if not self.active:
                self._closed = True
                return True
            deadline = time.monotonic() + timeout_s
            with self._lock:
                self._closed = True
                self._queue.append(_Stop())
            self._wake.set()
            assert self._thread is not None
            self._thread.join(max(0.0, deadline - time.monotonic()))
            if self._thread.is_alive():
                # the worker is behind (or stuck in a call): stop it at the next record
                self._abort = True
                with self._lock:
                    left = sum(1 for it in self._queue if isinstance(it, tuple))
                    self.dropped += left
                self._drained = False
                _log.warning("recording: close timed out after %.1f s; %d queued ticks not written",
                             timeout_s, left)
            if self.dropped:
                _log.warning("recording: %d ticks dropped (queue full at %d)", self.dropped,
                             self.config.queue_max)
            try:
                self._rec.flush(timeout_sec=max(0.1, deadline - time.monotonic()))
            finally:
                self._rec.disconnect()
            return self._drained

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ background thread
    def _run(self) -> None:
        while True:
            self._wake.wait(self.config.flush_tick_s)
            self._wake.clear()
            while True:
                with self._lock:
                    if not self._queue:
                        break
                    item = self._queue.popleft()
                    if isinstance(item, tuple) and isinstance(item[0], TickRecord):
                        self._ticks_queued -= 1
                if self._abort:  # close() gave up waiting and has disconnected the stream
                    return
                if isinstance(item, _Stop):
                    self._write_dropped(final=True)
                    return
                try:
                    if item[0] == "static":
                        self._write_static(item[1])
                    else:
                        self._write_tick(item[0], item[1])
                        self.logged += 1
                    self._write_replay(item)
                except Exception:  # the recorder must never take the daemon down
                    self.errors += 1
                    if self.errors == 1:
                        _log.exception("recording: logging a record failed (further failures are counted)")

    def _write_replay(self, item: Any) -> None:
        """What the tick decided from, for ``nanoalign replay`` (daemon.io.replay_record)."""
        from daemon.io.replay_record import ReplayLog

        if getattr(self, "_replay", None) is None:
            self._replay = ReplayLog(self._rec, frames=getattr(self.config, "decision_frames", True))
        self._replay.write(item[1] if item[0] == "static" else item[0])  # type: ignore[union-attr]

    def _scalar(self, path: str, value: float | int | None) -> None:
        if value is not None:
            self._rec.log(path, self._rr.Scalars(float(value)))

    def _pair(self, path: str, value: tuple[float, float] | None, names: tuple[str, str] = ("x", "y")) -> None:
        if value is not None:
            self._rec.log(f"{path}/{names[0]}", self._rr.Scalars(float(value[0])))
            self._rec.log(f"{path}/{names[1]}", self._rr.Scalars(float(value[1])))

    def _write_static(self, s: StaticRecord) -> None:
        rr = self._rr
        log = self._rec.log
        log("config/toml", rr.TextDocument(s.config_toml, media_type=rr.MediaType.TEXT), static=True)
        lines = [
            f"| station | {s.station} |", "| --- | --- |",
            f"| period | {s.period_s * 1e3:g} ms |",
            f"| image size | {s.image_size_px[0]} x {s.image_size_px[1]} px |",
            f"| µm per count | {s.um_per_count:g} |",
            f"| tolerance | {s.tolerance_um * 1e3:g} nm |",
            f"| controller | {s.controller} |",
            f"| target | {'none' if s.target_px is None else f'({s.target_px[0]:.3f}, {s.target_px[1]:.3f}) px'} |",
            f"| stage_from_image (µm/px) | {'not calibrated' if s.stage_from_image is None else s.stage_from_image} |",
        ]
        log("config/summary", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)
        if s.stage_from_image is not None:
            log("calibration/stage_from_image",
                rr.Tensor(np.asarray(s.stage_from_image, dtype=np.float64), dim_names=["stage", "image"]),
                static=True)
        w, h = s.image_size_px
        log("camera/image/bounds", rr.Boxes2D(mins=[0.0, 0.0], sizes=[float(w), float(h)],
                                              colors=[_BOUNDS_COLOR], radii=0.5), static=True)

    def _write_tick(self, r: TickRecord, log_image: bool) -> None:
        rr = self._rr
        rec = self._rec
        log = rec.log
        # time is per thread in Rerun: set here, in the thread that logs
        rec.set_time("tick", sequence=r.tick)
        rec.set_time("time", timestamp=np.datetime64(r.stamp_ns, "ns"))
        rec.set_time("loop_s", duration=r.t_s)

        # loop accounting
        log("loop/lateness_ms", rr.Scalars(r.lateness_ms))
        log("loop/busy_ms", rr.Scalars(r.busy_ms))
        log("loop/overruns", rr.Scalars(float(r.overruns)))
        if r.mode != self._last_mode:
            log("loop/mode", rr.TextLog(f"mode {r.mode}", level="INFO"))
            self._last_mode = r.mode

        # read
        self._pair("stage/counts", r.counts)
        self._pair("stage/position_um", r.position_um)
        self._pair("stage/output_v", r.output_v)
        self._scalar("stage/state_age_ms", r.state_age_ms)
        if r.frame_seq is not None and r.frame_seq != self._last_frame_seq:
            self._scalar("camera/frame_seq", r.frame_seq)
            self._last_frame_seq = r.frame_seq
        _yield_gil()

        # sense
        imaged = log_image and r.image is not None
        if imaged:
            self._write_image(r.image)
        if r.vision is not None:
            # overlays only on frames whose image is in the recording: an overlay of a newer
            # frame on an older image would show the mark where it is not
            self._write_vision(r.vision, overlay=imaged or self.config.image_every_n == 0)
        if r.target_px is not None and r.target_px != self._last_target:
            log("camera/image/target", rr.Points2D([[r.target_px[0] + 0.5, r.target_px[1] + 0.5]],
                                                   radii=4.0, colors=[_TARGET_COLOR], labels=["target"]))
            self._last_target = r.target_px
        elif r.target_px is None and self._last_target is not None:
            log("camera/image/target", rr.Clear(recursive=False))
            self._last_target = None
        self._pair("control/error_um", r.error_um)
        self._pair("control/estimate_um", r.estimate_um)
        self._pair("control/estimate_sd_um", r.estimate_sd_um)

        # decide / act
        if r.command is not None:
            log("control/command/vx", rr.Scalars(r.command.vx))
            log("control/command/vy", rr.Scalars(r.command.vy))
            log("control/command/on_s", rr.Scalars(r.command.on_s))
        for ev in r.events:
            level, _, text = ev.partition(": ")
            lvl = _LEVELS.get(level.strip().lower())
            log("events", rr.TextLog(ev if lvl is None else text, level=lvl or "INFO"))
        self._write_dropped(final=False)
        _yield_gil()

    def _write_dropped(self, final: bool) -> None:
        d = self.dropped
        if d != self._last_dropped:
            self._rec.log("recorder/dropped", self._rr.Scalars(float(d)))
            self._last_dropped = d
        if final and d:
            self._rec.log("events", self._rr.TextLog(
                f"recorder: {d} ticks dropped (queue full at {self.config.queue_max})", level="WARN"))

    def _write_image(self, image: np.ndarray) -> None:
        rr = self._rr
        if self.config.image_format == "jpeg":
            import cv2  # imencode releases the GIL: the control thread keeps running meanwhile

            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality])
            if not ok:
                raise ValueError(f"JPEG encoding of a {image.shape} {image.dtype} frame failed")
            self._rec.log("camera/image", rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))
        else:
            self._rec.log("camera/image", rr.Image(image))
        self.images += 1

    def _write_vision_intermediates(self, v: VisionRecord) -> None:
        """The final pass's edge points on the image (fit in green, rejected in red) and the
        coarse search's thresholded image: what the pipeline saw, next to what it concluded."""
        rr = self._rr
        if v.edge_points_px is not None and len(v.edge_points_px):
            pts = np.asarray(v.edge_points_px, dtype=np.float32) + 0.5
            ok = np.ones(len(pts), bool) if v.edge_inliers is None else np.asarray(v.edge_inliers, bool)
            colors = np.where(ok[:, None], np.array([[60, 220, 90]], np.uint8), np.array([[240, 60, 60]], np.uint8))
            self._rec.log("camera/image/edges", rr.Points2D(pts, radii=0.6, colors=colors))
        if v.binary is not None:
            self._rec.log("vision/binary", rr.Image(np.asarray(v.binary, dtype=np.uint8) * (255 if v.binary.max() <= 1 else 1)))

    def _write_vision(self, v: VisionRecord, overlay: bool = True) -> None:
        rr = self._rr
        log = self._rec.log
        log("vision/found", rr.Scalars(1.0 if v.found else 0.0))
        log("vision/elapsed_ms", rr.Scalars(v.elapsed_ms))
        if not v.found:
            log("vision/reason", rr.TextLog(v.reason or "not found", level="WARN"))
            if overlay:
                # a stale overlay would show a mark that is not there
                log("camera/image/center", rr.Clear(recursive=False))
                log("camera/image/circle", rr.Clear(recursive=False))
            return
        cx, cy = v.center_px
        self._pair("vision/center_px", (cx, cy))
        cov = v.covariance_px2
        sd = (math.sqrt(max(cov[0][0], 0.0)), math.sqrt(max(cov[1][1], 0.0)))
        self._pair("vision/sd_px", sd)
        log("vision/radius_px", rr.Scalars(v.radius_px))
        log("vision/rms_residual_px", rr.Scalars(v.rms_residual_px))
        log("vision/coverage", rr.Scalars(v.coverage))
        log("vision/n_edge_points", rr.Scalars(float(v.n_edge_points)))
        if not overlay:
            return
        self._write_vision_intermediates(v)
        centre = [[cx + 0.5, cy + 0.5]]
        log("camera/image/center", rr.Points2D(centre, radii=2.0, colors=[_CENTER_COLOR]))
        if math.isfinite(v.radius_px) and v.radius_px > 0:
            log("camera/image/circle", rr.Ellipses2D(centers=centre, half_sizes=[[v.radius_px, v.radius_px]],
                                                     colors=[_CIRCLE_COLOR], line_radii=0.5))


__all__ = ["RerunConfig", "Recorder", "default_blueprint", "load_rerun_config", "resolve_path"]
