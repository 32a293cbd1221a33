"""The Rerun recorder: every loop tick to an .rrd file and/or a live viewer, off the control thread.

The loop hands one ``TickRecord`` per tick to ``Recorder.log_tick``, which only appends it to a
bounded queue (about a microsecond, never blocks, does not even wake the background thread); a
background thread takes the ticks from the queue every 0.1 s and makes every Rerun call. When
the queue is full the *oldest* queued tick is dropped and counted (``Recorder.dropped``, also
logged as ``recorder/dropped``): the recording loses history, the loop never waits.

Size and memory. The numeric series are buffered in the background thread and written with
``send_columns`` every ``flush_tick_s`` (default 2 s): one chunk per series per write, instead of
one per series per 0.2 s batcher flush. The number of chunks is what a file's footer (its chunk
manifest, kept in memory until the file is closed) grows with: about 2.8 KB of memory per chunk,
so the old one-row-per-call recording (~160 chunks a second) grew by ~21 MB per minute. The x and y of a pair are one
series with two instances (half the chunks, one colour each). ``rotate_mb`` / ``rotate_minutes``
close the file (with its footer) and open the next, each a complete recording with its static
data, under the same recording id (open them together and the viewer joins them); only the
newest ``keep_files`` files this recorder wrote are kept. Nothing keeps a closed file's stream:
its sink, batcher and manifest are freed at the rotation (the memory a file's stream holds,
~10-15 MB after 5 minutes of aligning, comes back then: docs/reliability.md, the soak).

Timelines: ``tick`` (sequence), ``time`` (wall clock, from ``stamp_ns``) and ``loop_s`` (time
since the daemon's first tick, on its monotonic clock).

Entity paths (all numeric series are ``rr.Scalars``; a pair is two instances named x and y)::

    config/toml, config/summary     static TextDocuments: the effective configuration, a summary
    calibration/stage_from_image    static Tensor 2x2 (µm per px), when calibrated
    camera/image                    EncodedImage (JPEG) or Image (mono8), every n-th new frame
    camera/image/bounds             static Boxes2D: the frame's outline
    camera/image/mark               Points2D: the mark's centre (first point) and the edge points
    camera/image/{circle,target}    the fitted circle, the target
    camera/zoom                     a 128 x 128 px crop around the mark; .../marks: mark and target; .../circle
    camera/frame_seq                newest frame's sequence number, on change
    stage/position_um               [x, y] encoder position, µm
    stage/output_v                  [x, y] what the stage reports it applies, V (±1 V full scale)
    stage/state_age_ms              age of the newest stage state
    vision/found                    1 or 0, per processed frame; vision/reason TextLog on change
    vision/center_px                [x, y] px (x = column, y = row, pixel centres at integers)
    vision/sd_px                    [x, y] sqrt of the covariance's diagonal, px
    vision/{radius_px,rms_residual_px,coverage,n_edge_points,elapsed_ms}
    control/error_nm                [x, y] target - mark through stage_from_image, nm
    control/tolerance_nm            [+tol, -tol] the success band, nm
    control/estimate_um             [x, y] Kalman estimate of the stage position, µm
    control/estimate_sd_nm          [x, y]
    control/vision_um               [x, y] the camera's view of the stage position: goal - error, µm
                                    (when the tick carries the positioning's goal_um)
    control/command_v               [x, y] the pulse's voltages, V; control/pulses: pulses sent
    loop/{lateness_ms,busy_ms}, loop/overruns (on change)
    loop/mode                       StateChange on change (a state timeline)
    events                          TextLog; a "level: message" event gets that level
    recorder/dropped                cumulative ticks dropped because the queue was full
    calibration/characterize/...    steps per pulse against voltage, histograms (while characterising)
    calibration/identify/...        the search pattern and the fit's residuals (while identifying)

Pixel coordinates: nanoalign puts pixel *centres* at integers (OpenCV); Rerun draws pixel
(i, j) over [i, i + 1] x [j, j + 1], so overlays on ``camera/image`` are shifted by +0.5 px to
land on the right spot. The scalars under ``vision/`` are in nanoalign's convention.

Shutdown: ``close()`` drains the queue, writes the buffered series, flushes and disconnects, so
the file gets its RRD footer and ``rerun rrd verify`` passes. It is idempotent and re-entrant
(safe to call again from a SIGTERM-triggered shutdown path, or from a signal handler that
interrupted ``log_tick``). A process killed without ``close`` keeps what was written, up to
about ``flush_tick_s`` before the kill, but the file lacks its footer.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from daemon.errors import ConfigError
from daemon.io.replay_record import time_columns
from daemon.records import StaticRecord, TickRecord, VisionRecord
from daemon.schema import load_section, rule

_log = logging.getLogger(__name__)

#: Rerun text-log levels of the loop's "level: message" events.
_LEVELS = {"error": "ERROR", "fault": "ERROR", "critical": "CRITICAL", "warn": "WARN",
           "warning": "WARN", "info": "INFO", "debug": "DEBUG", "trace": "TRACE"}

#: x is blue and y is orange in every panel; the Kalman estimate in lighter shades of the same
X_COLOR, Y_COLOR = (31, 119, 180), (255, 127, 14)
X_LIGHT, Y_LIGHT = (120, 180, 230), (255, 190, 120)
_TOL_COLOR = (150, 150, 150)
_CENTER_COLOR = (255, 64, 32)
_CIRCLE_COLOR = (255, 200, 0)
_TARGET_COLOR = (32, 220, 64)
_BOUNDS_COLOR = (128, 128, 128)
_MODE_COLORS = {"idle": (140, 140, 140), "homing": (148, 103, 189), "characterizing": (23, 190, 207),
                "identifying": (188, 189, 34), "aligning": (44, 160, 44), "fault": (214, 39, 40)}


def _packed(*rgb: tuple[int, int, int]) -> np.ndarray:
    """Colours as Rerun's packed 0xRRGGBBAA: its fast path (from RGB tuples it converts each
    batch through numpy at ~0.1 ms a call, on every recorded image)."""
    return np.array([(r << 24) | (g << 16) | (b << 8) | 0xFF for r, g, b in rgb], dtype=np.uint32)


_CENTER_U32, _CIRCLE_U32, _TARGET_U32 = _packed(_CENTER_COLOR), _packed(_CIRCLE_COLOR), _packed(_TARGET_COLOR)
_FIT_U32, _REJECTED_U32 = _packed((60, 220, 90))[0], _packed((240, 60, 60))[0]
_ZOOM_PX = 128  # side of the crop around the mark: the whole hole of the simulated mask and its edge
_POLL_S = 0.1  # how often the background thread takes ticks from the queue


@dataclass(frozen=True)
class RerunConfig:
    """The ``[recording]`` section: where the recording goes and what it holds.

    ``path`` is an .rrd file path; ``{station}`` and ``{time}`` (UTC, ``YYYYmmddTHHMMSSZ``) are
    filled in at start (and again at each rotation); empty = no file. ``serve_grpc`` hosts a
    gRPC server a viewer connects to (``rerun --connect rerun+http://127.0.0.1:PORT/proxy``),
    bound to loopback unless ``grpc_bind`` says otherwise. With neither a file nor a server the
    recorder is inactive.
    """

    enabled: bool = True
    path: str = ""
    serve_grpc: bool = False
    grpc_bind: str = "127.0.0.1"
    grpc_port: int = rule(9876, min=1, max=65535)
    #: memory the gRPC server keeps for late-joining viewers (Rerun size string, e.g. "256MiB")
    grpc_memory_limit: str = "256MiB"
    #: while a procedure runs, log every n-th new frame (0 = no images)
    image_every_n: int = rule(10, min=0, max=1_000_000)
    #: while idle or in fault, log every n-th new frame (0 = no images): 30 = one a second at 30 Hz
    idle_image_every_n: int = rule(30, min=0, max=1_000_000)
    image_format: str = rule("jpeg", choices=("jpeg", "raw"))
    jpeg_quality: int = rule(75, min=1, max=100)
    #: how often the buffered series are written (s): one chunk per series per write. A crash
    #: loses about this much; a short period makes larger files and a footer (memory) that
    #: grows faster (docs/benchmarks.md)
    flush_tick_s: float = rule(5.0, gt=0.0, max=60.0)
    #: ticks queued for the background thread before the oldest are dropped
    queue_max: int = rule(512, min=1, max=1_000_000)
    #: write the RRD footer (a chunk manifest) at close; it is held in memory until the file
    #: closes and grows with its chunks: rotation bounds it
    write_footer: bool = True
    #: start a new file when this one reaches this size (MB; 0 = no size limit)
    rotate_mb: float = rule(0.0, min=0.0, max=1e6)
    #: start a new file after this many minutes (0 = never)
    rotate_minutes: float = rule(5.0, min=0.0, max=1e6)
    #: keep only the newest n files (0 = keep all): 288 x 5 min = a day. With ``{time}`` in
    #: ``path`` the files of earlier runs of the same template count too
    keep_files: int = rule(288, min=0, max=1_000_000)
    #: the coarse search's thresholded image (vision/binary), for debugging the vision: large
    vision_binary: bool = False
    #: the frames a decision was taken on, lossless (replay/frame, for ``nanoalign replay
    #: --vision``): ~210 KB each, ~4 MB per alignment; off, a replay uses the recorded vision results
    decision_frames: bool = False
    #: send the default blueprint (camera view with overlays, time series, events, calibration)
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


def default_blueprint(active_tab: int = 0, only: str | None = None) -> Any:
    """What a process engineer reads at a glance, in two tabs.

    "alignment": the camera with mark, target and fitted circle, a zoom around the mark, the
    events; the error in nm with the ±tolerance band (full range, and ±100 nm for the endgame),
    encoder against Kalman estimate, voltages and pulses, the mode as a state timeline, vision
    quality and loop timing. Every time series shares one time axis. "calibration": the
    characterisation (step per pulse against voltage, histograms) and the identification (the
    search pattern, the fit's residuals).
    """
    import rerun.blueprint as rrb
    from rerun.blueprint.components import LinkAxis
    from rerun.blueprint.encodings import TextLogColumn, TextLogColumnKind, TimelineColumn

    # every time series on one time axis: the whole run, zoomed and panned together
    whole = rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    linked = rrb.TimeAxis(link=LinkAxis.LinkToGlobal, view_range=whole)

    def series(origin: str, name: str, contents: list[str] | None = None, y_range=None, legend: bool = True) -> Any:
        return rrb.TimeSeriesView(origin="/", contents=contents or [origin], name=name, axis_x=linked,
                                  axis_y=rrb.ScalarAxis(range=y_range, zoom_lock=False) if y_range else None,
                                  plot_legend=rrb.PlotLegend("RightTop", visible=legend))

    # the time since the daemon started: short, and the same in every file of a rotated run
    events = rrb.TextLogView(
        origin="events", name="events",
        columns=rrb.TextLogColumns(
            timeline_columns=[TimelineColumn("loop_s", visible=True), TimelineColumn("tick", visible=False),
                              TimelineColumn("time", visible=False)],
            text_log_columns=[TextLogColumn(TextLogColumnKind.LogLevel), TextLogColumn(TextLogColumnKind.Body)]))
    alignment = rrb.Horizontal(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial2DView(origin="camera/image", name="camera: mark red, target green, fit yellow"),
                rrb.Spatial2DView(origin="camera/zoom", name="zoom (128 px)"),
                column_shares=[3, 1]),
            rrb.StateTimelineView(origin="loop/mode", name="mode", time_view=linked),
            events,
            row_shares=[5, 1, 2]),
        rrb.Vertical(
            series("control/error_nm", "error (nm), ±tolerance", ["control/error_nm", "control/tolerance_nm"]),
            series("control/error_nm", "error, last 100 nm (nm)", ["control/error_nm", "control/tolerance_nm"],
                   y_range=(-100.0, 100.0)),
            series("stage/position_um", "position (µm): encoder, Kalman, camera",
                   ["stage/position_um", "control/estimate_um", "control/vision_um"]),
            series("control/command_v", "pulse voltages (V)", ["control/command_v"]),
            series("control/pulses", "pulses sent"),
            row_shares=[2, 2, 2, 1, 1]),
        rrb.Vertical(
            series("vision/found", "mark found", legend=False),
            series("vision/sd_px", "mark SD (px)"),
            series("vision/rms_residual_px", "fit RMS (px)", legend=False),
            series("loop", "loop (ms)", ["loop/lateness_ms", "loop/busy_ms"]),
        ),
        column_shares=[5, 4, 2], name="alignment")
    calibration = rrb.Horizontal(
        rrb.Vertical(
            rrb.BarChartView(origin="calibration/characterize/mean_step_um/x", name="x: mean step (µm) vs voltage (V)", plot_legend=rrb.PlotLegend(visible=False)),
            rrb.BarChartView(origin="calibration/characterize/mean_step_um/y", name="y: mean step (µm) vs voltage (V)", plot_legend=rrb.PlotLegend(visible=False)),
        ),
        rrb.Vertical(
            rrb.BarChartView(origin="calibration/characterize/histogram/x", name="x: histogram of the steps at the latest voltage (µm)", plot_legend=rrb.PlotLegend(visible=False)),
            rrb.BarChartView(origin="calibration/characterize/histogram/y", name="y: histogram of the steps at the latest voltage (µm)", plot_legend=rrb.PlotLegend(visible=False)),
        ),
        rrb.Vertical(
            rrb.Spatial2DView(origin="calibration/identify/pattern", name="identification: search pattern (stage µm)"),
            rrb.Spatial2DView(origin="calibration/identify/residuals", name="identification: fit residuals (px x 200)"),
        ),
        name="calibration")
    if only is not None:  # one tab alone ("alignment" or "calibration"), e.g. for screenshots
        return rrb.Blueprint({"alignment": alignment, "calibration": calibration}[only], collapse_panels=True)
    return rrb.Blueprint(rrb.Tabs(alignment, calibration, active_tab=active_tab), collapse_panels=True)


def _check_port_free(bind: str, port: int) -> None:
    # Rerun's server only logs "address in use" from its own thread and carries on without
    # serving: find out here, where it can still be a clear error.
    try:
        with socket.socket(socket.AF_INET6 if ":" in bind else socket.AF_INET, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((bind, port))
    except OSError as exc:
        raise ConfigError(f"recording.grpc_port = {port}: cannot listen on {bind}:{port} ({exc.strerror}); "
                          f"another viewer server runs there: choose another port (--serve-rerun PORT)") from exc


def release_dropped_streams() -> None:
    """Free the native side of every Rerun stream that nothing refers to any more.

    Rerun 0.46 keeps a dropped ``RecordingStream`` (its batcher and its thread, and the blueprint
    stream ``set_sinks`` makes) registered until this sweep, which ``rr.init`` runs and explicit
    streams never do: without it every rotation left two streams and four threads behind
    (docs/reliability.md, the soak). It also flushes the live streams (without waiting for them).
    """
    import rerun_bindings

    # twice: a file stream's default blueprint is a stream of its own, held by the file stream
    # until that one is freed, so it is an orphan only at the second sweep
    rerun_bindings.flush_and_cleanup_orphaned_recordings()
    rerun_bindings.flush_and_cleanup_orphaned_recordings()


def _yield_gil() -> None:
    # The background thread holding the GIL delays the control thread's wake-up (up to the
    # switch interval): release it between pieces of work.
    time.sleep(0)


class _Stop:
    """Queue sentinel: the worker exits when it reaches it (after everything queued before)."""


class _Series:
    """Rows of one numeric series buffered until the next write: times and values."""

    __slots__ = ("ticks", "stamps", "loop", "values")

    def __init__(self) -> None:
        self.ticks: list[int] = []
        self.stamps: list[int] = []
        self.loop: list[float] = []
        self.values: list[Any] = []


class _Calibration:
    """What the calibration tab shows, derived from the ticks of a characterisation or an
    identification (the procedures themselves live in daemon.control)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.last_cmd: tuple[float, float] | None = None
        self.last_pos: tuple[float, float] | None = None
        self.steps: dict[str, dict[float, list[float]]] = {"x": {}, "y": {}}
        self.latest: dict[str, float | None] = {"x": None, "y": None}
        self.points: list[tuple[tuple[float, float], tuple[float, float]]] = []  # (stage µm, mark px)
        self.prev_pos: tuple[float, float] | None = None
        self.dirty = False


class Recorder:
    """Records static constants once and every tick to Rerun, from a background thread.

    ``config``: the ``[recording]`` section (typed, or the raw table, typed here with errors
    naming ``recording.<key>``); ``app_id``: Rerun application id;
    ``recording_id``: defaults to a fresh UUID (``self.recording_id``); ``station`` fills the
    path's ``{station}``. Explicit ``rr.RecordingStream``s are used, never the global one.

    Attributes: ``path`` (the current .rrd path or None), ``paths`` (the files written and
    kept, oldest first), ``grpc_uri`` (or None), ``active`` (False when disabled or with no
    sink: every call is then a no-op), ``dropped`` (ticks dropped because the queue was full),
    ``errors`` (ticks whose logging raised; the first error is logged), ``logged`` (ticks
    written), ``images`` (frames written), ``chunks`` (series writes, i.e. chunks sent).
    """

    def __init__(self, config: RerunConfig | Mapping[str, Any] | None, app_id: str = "nanoalign",
                 recording_id: str | None = None, *, station: str = "") -> None:
        if not isinstance(config, RerunConfig):  # the daemon config's raw [recording] table
            config = load_rerun_config(config)
        self.config = config
        self.app_id = app_id
        self.station = station
        self.recording_id = recording_id or str(uuid.uuid4())
        self.path: str | None = None
        self.paths: list[str] = []
        self.grpc_uri: str | None = None
        self.dropped = 0
        self.errors = 0
        self.logged = 0
        self.images = 0
        self.chunks = 0
        self.rotations = 0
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
        self._since_image = 1 << 30  # new frames since the last recorded image
        self._mode_seen = "idle"
        self._file: Any = None  # the stream of the file sink (rotated)
        self._live: Any = None  # the stream of the gRPC server (never rotated)
        self._blueprint_stream: Any = None  # logs the default blueprint for each new sink
        self._replay: Any = None  # the replay entities' writer (a ReplayLog) of the file now open
        self._replay_file: Any = None  # the file it writes to
        self._thread: threading.Thread | None = None
        # the worker's memory: what it logged last (logged on change only), buffered series
        self._series: dict[str, _Series] = {}
        self._last_write = time.monotonic()
        self._file_opened = time.monotonic()
        self._t0: float | None = None  # the first tick's t_s: loop_s counts from there
        self._time_for: int | None = None
        self._time: tuple[int, int, float] = (0, 0, 0.0)
        self._static: StaticRecord | None = None
        self._last_mode: str | None = None
        self._last_target: tuple[float, float] | None = None
        self._last_frame_seq: int | None = None
        self._last_reason: str | None = None
        self._last_dropped = 0
        self._last_overruns: int | None = None
        self._last_on_s: float | None = None
        self._tolerance_nm: float | None = None
        self._pulses = 0
        self._cal = _Calibration()

        self.active = bool(config.enabled and (config.path or config.serve_grpc))
        if not self.active:
            return

        import rerun as rr

        self._rr = rr
        if config.serve_grpc:
            _check_port_free(config.grpc_bind, config.grpc_port)
            server = rr.GrpcServerSink(bind_ip=config.grpc_bind, port=config.grpc_port,
                                       server_memory_limit=config.grpc_memory_limit)
            self.grpc_uri = server.uri
            self._live = self._stream()
            self._set_sinks(self._live, server)
            self._name(self._live)
        if config.path:
            self.paths = self._earlier_files()
            self._open_file()
            self._retain()
        self._thread = threading.Thread(target=self._run, name="rerun-recorder", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ streams and files
    def _stream(self) -> Any:
        rr = self._rr
        # the batcher only carries the sparse rows (images, overlays, text); the series go as
        # columns. Its flush period is the series' write period: a few chunks per write.
        return rr.RecordingStream(self.app_id, recording_id=self.recording_id,
                                  batcher_config=rr.ChunkBatcherConfig(flush_tick=self.config.flush_tick_s))

    def _set_sinks(self, stream: Any, sink: Any) -> None:
        """``stream.set_sinks(sink, default_blueprint=...)``, the blueprint logged by one blueprint
        stream this recorder keeps: Rerun's ``set_sinks`` makes a new blueprint stream per call
        and never frees it (a stream and two threads per rotated file, docs/reliability.md). This
        is what ``rerun.sinks.set_sinks`` does inside, through the same functions of rerun-sdk
        0.46 (pinned), but with one blueprint stream for the recorder's life."""
        if not self.config.blueprint:
            stream.set_sinks(sink)
            return
        import rerun_bindings

        if self._blueprint_stream is None:
            self._blueprint_stream = self._rr.RecordingStream._from_native(rerun_bindings.new_blueprint(
                application_id=self.app_id, make_default=False, make_thread_default=False, default_enabled=True))
        bp = self._blueprint_stream
        bp.set_time("blueprint", sequence=0)
        default_blueprint().to_blueprint()._log_to_stream(bp)
        storage = bp.memory_recording().storage  # a fresh memory sink, drained into the new file
        rerun_bindings.set_sinks([sink], default_blueprint=storage, recording=stream.to_native())

    def _name(self, stream: Any) -> None:
        if self.station:
            stream.send_recording_name(f"{self.station} {resolve_path('{time}', self.station)}")

    def _part_path(self) -> str:
        first = resolve_path(self.config.path, self.station)
        k = self.rotations
        if k == 0:
            return first
        if "{time}" in self.config.path and first not in self.paths and not Path(first).exists():
            return first
        p = Path(first)
        return str(p.with_name(f"{p.stem}.{k:03d}{p.suffix}"))

    def _open_file(self) -> None:
        rr = self._rr
        self.path = self._part_path()
        Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        stream = self._stream()
        self._set_sinks(stream, rr.FileSink(self.path, write_footer=self.config.write_footer))
        self._name(stream)
        self._file = stream
        self._file_opened = time.monotonic()
        self.paths.append(self.path)

    def _earlier_files(self) -> list[str]:
        """Files of earlier runs of the same ``{time}`` template (oldest first): the retention
        limit counts them too, so a service restarted every day still keeps only ``keep_files``."""
        if "{time}" not in self.config.path:
            return []
        pattern = Path(self.config.path.replace("{time}", "*").format(station=self.station))
        found = [str(p) for p in pattern.parent.glob(pattern.name) if p.is_file()]
        return sorted(found, key=lambda f: (os.path.getmtime(f), f))

    def _retain(self) -> None:
        keep = self.config.keep_files
        while keep and len(self.paths) > keep:
            gone = self.paths.pop(0)
            try:
                os.unlink(gone)
            except OSError as exc:
                _log.warning("recording: cannot remove old file %s (%s)", gone, exc)

    def _close_stream(self, stream: Any, timeout_s: float) -> None:
        try:
            stream.flush(timeout_sec=max(0.1, timeout_s))
        finally:
            stream.disconnect()

    def _rotate(self) -> None:
        """Close the file (footer written), open the next with the run's static data and state."""
        if self._replay is not None:
            self._replay.flush()  # its ticks belong in the file being closed
        old = self._file
        self._file = None
        self._replay = self._replay_file = None  # nothing keeps the closed file's stream alive
        self._close_stream(old, 10.0)
        del old
        release_dropped_streams()
        self.rotations += 1
        self._open_file()
        self._retain()
        streams = [self._file]
        self._write_styles(streams)
        if self._static is not None:
            self._write_static(self._static, streams)
        if self._last_mode is not None and self._time_for is not None:
            self._set_time_on(streams, *self._time)
            self._file.log("loop/mode", self._rr.StateChange(state=self._last_mode))
            if self._last_target is not None:
                self._file.log("camera/image/target", self._target_points(self._last_target))

    def _due_rotation(self) -> bool:
        if self._file is None or not self.path:
            return False
        c = self.config
        if c.rotate_minutes > 0 and time.monotonic() - self._file_opened >= c.rotate_minutes * 60.0:
            return True
        if c.rotate_mb > 0:
            try:
                return os.path.getsize(self.path) >= c.rotate_mb * 1e6
            except OSError:
                return False
        return False

    @property
    def _streams(self) -> list[Any]:
        return [s for s in (self._file, self._live) if s is not None]

    def _log(self, path: str, arch: Any, static: bool = False) -> None:
        for s in self._streams:
            s.log(path, arch, static=static)

    def _set_time_on(self, streams: list[Any], tick: int, stamp_ns: int, loop_s: float) -> None:
        for s in streams:
            s.set_time("tick", sequence=tick)
            s.set_time("time", timestamp=np.datetime64(stamp_ns, "ns"))
            s.set_time("loop_s", duration=loop_s)

    def _at(self, r: TickRecord) -> None:
        """Set this tick's time on the streams (once per tick, only when a row is logged)."""
        if self._time_for != r.tick:
            self._time = (r.tick, r.stamp_ns, self._loop_s(r))
            self._set_time_on(self._streams, *self._time)
            self._time_for = r.tick

    def _loop_s(self, r: TickRecord) -> float:
        if self._t0 is None:
            self._t0 = r.t_s
        return r.t_s - self._t0

    # ------------------------------------------------------------------ calling thread
    def log_static(self, record: StaticRecord) -> bool:
        """Queue the run's constants, to be logged once as static (never dropped)."""
        return self._put(("static", record), force=True)

    def _image_every(self) -> int:
        busy = self._mode_seen not in ("idle", "fault")
        return self.config.image_every_n if busy else self.config.idle_image_every_n

    def wants_image(self) -> bool:
        """Whether the next tick that carries a new frame will have its image recorded (so the
        caller can keep the vision intermediates for that frame only)."""
        n = self._image_every()
        return self.active and n > 0 and self._frames_seen % n == 0

    def log_tick(self, record: TickRecord) -> bool:
        """Queue one tick; returns at once. Never blocks: a full queue drops its oldest tick.

        Returns False when the recorder is inactive or closed (the tick is not recorded). The
        record (and the image array, when it is to be logged) is kept by reference until
        written: do not mutate it. A frame that is not to be logged is not kept.
        """
        if not self.active or self._closed:
            return False
        if record.mode != self._mode_seen:
            # the first frame after a procedure ends is always recorded: it shows where the mark
            # ended up, whatever the image rate. The first of a procedure's too, unless an image
            # was recorded within the procedure's image period: the stage has not moved since
            # (the daemon would have said so), and back-to-back alignments would else record two
            # images each, one of them a copy of the last
            busy = record.mode not in ("idle", "fault")
            if not busy or self._since_image >= self.config.image_every_n:
                self._frames_seen = 0
            self._mode_seen = record.mode
        image = None
        if record.image is not None:
            n = self._image_every()
            # count frames here, so skipped frames are never held in the queue
            if n > 0 and self._frames_seen % n == 0:
                image = record.image
                self._since_image = 0
            self._frames_seen += 1
            self._since_image += 1
        return self._put((record, image), force=False)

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
            # Waking the thread costs a futex syscall (~30 µs on a VM); otherwise it polls.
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
        """Write what is queued and buffered, flush, disconnect (the file gets its footer).
        Idempotent.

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
            self._close_streams(deadline)
            if not self._thread.is_alive():  # (a worker still in a call keeps its streams)
                self._file = self._live = self._replay = self._replay_file = self._blueprint_stream = None
                release_dropped_streams()
            return self._drained

    def _close_streams(self, deadline: float) -> None:
        for stream in self._streams:
            self._close_stream(stream, deadline - time.monotonic())

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ background thread
    def _run(self) -> None:
        self._write_styles(self._streams)
        while True:
            self._wake.wait(min(_POLL_S, self.config.flush_tick_s))
            self._wake.clear()
            while True:
                with self._lock:
                    if not self._queue:
                        break
                    item = self._queue.popleft()
                    if isinstance(item, tuple) and isinstance(item[0], TickRecord):
                        self._ticks_queued -= 1
                if self._abort:  # close() gave up waiting and disconnects the streams
                    return
                if isinstance(item, _Stop):
                    self._guard(self._write_dropped, True)
                    self._guard(self._write_series)
                    return
                if item[0] == "static":
                    self._guard(self._write_static, item[1], self._streams)
                elif self._guard(self._write_tick, item[0], item[1]):
                    self.logged += 1
                self._guard(self._write_replay, item)
            if time.monotonic() - self._last_write >= self.config.flush_tick_s:
                self._guard(self._write_series)
                if self._due_rotation():
                    self._guard(self._rotate)

    def _guard(self, fn, *args) -> bool:
        try:
            fn(*args)
            return True
        except Exception:  # the recorder must never take the daemon down
            self.errors += 1
            if self.errors == 1:
                _log.exception("recording: logging failed (further failures are counted)")
            return False

    def _write_replay(self, item: Any) -> None:
        """What the tick decided from, for ``nanoalign replay`` (daemon.io.replay_record), in the
        file (each rotated file starts with the run's static replay record, so it replays alone)."""
        from daemon.io.replay_record import ReplayLog

        if self._file is None:
            return
        if self._replay_file is not self._file:
            self._replay = ReplayLog(self._file, frames=self.config.decision_frames)
            self._replay_file = self._file
            if item[0] != "static" and self._static is not None:
                self._replay.write(self._static)
        if item[0] == "static":
            self._replay.write(item[1])
        else:
            if self.config.decision_frames and item[0].decision_image is not None:
                self._at(item[0])  # the frame is logged at once, at the tick's time
            self._replay.write(item[0], self._loop_s(item[0]))

    def _add(self, path: str, r: TickRecord, value: Any) -> None:
        s = self._series.get(path)
        if s is None:
            s = self._series[path] = _Series()
        s.ticks.append(r.tick)
        s.stamps.append(r.stamp_ns)
        s.loop.append(self._loop_s(r))
        s.values.append(value)

    def _write_series(self) -> None:
        """Every buffered series as one chunk (send_columns), then the calibration views."""
        rr = self._rr
        self._last_write = time.monotonic()
        if self._tolerance_nm is not None:
            # the band over every tick of the run (the loop's series has them all), so the error
            # views span the whole run like the others, even before a matrix is known
            err = self._series.get("loop/lateness_ms")
            if err is not None and err.ticks:
                tol = self._series.setdefault("control/tolerance_nm", _Series())
                for i in (0, -1):
                    tol.ticks.append(err.ticks[i])
                    tol.stamps.append(err.stamps[i])
                    tol.loop.append(err.loop[i])
                    tol.values.append((self._tolerance_nm, -self._tolerance_nm))
        for path, s in self._series.items():
            if not s.ticks:
                continue
            vals = np.asarray(s.values, dtype=np.float64)
            cols = rr.Scalars.columns(scalars=vals.reshape(-1))
            if vals.ndim == 2:
                cols = cols.partition([vals.shape[1]] * vals.shape[0])
            indexes = time_columns(rr, s.ticks, s.stamps, s.loop)
            for stream in self._streams:
                stream.send_columns(path, indexes=indexes, columns=cols)
            self.chunks += 1
            s.ticks, s.stamps, s.loop, s.values = [], [], [], []
            _yield_gil()  # ~40 series a write: never one long hold of the interpreter
        if self._replay is not None:
            self._replay.flush()
        _yield_gil()
        if self._cal.dirty:
            self._write_calibration()

    def _write_styles(self, streams: list[Any]) -> None:
        """Names and colours of the series (static): x blue, y orange, everywhere."""
        rr = self._rr
        pair = rr.SeriesLines(names=["x", "y"], colors=[X_COLOR, Y_COLOR], widths=[1.5, 1.5])
        styles = {
            "stage/position_um": rr.SeriesLines(names=["x encoder", "y encoder"], colors=[X_COLOR, Y_COLOR]),
            "control/estimate_um": rr.SeriesLines(names=["x Kalman", "y Kalman"], colors=[X_LIGHT, Y_LIGHT],
                                                  widths=[1.0, 1.0]),
            "control/vision_um": rr.SeriesPoints(names=["x camera", "y camera"], colors=[X_COLOR, Y_COLOR],
                                                 marker_sizes=[2.0, 2.0]),
            "control/error_nm": pair, "control/estimate_sd_nm": pair, "control/command_v": pair,
            "stage/output_v": pair, "vision/center_px": pair, "vision/sd_px": pair,
            "control/tolerance_nm": rr.SeriesLines(names=["+tolerance", "-tolerance"], colors=[_TOL_COLOR] * 2,
                                                   widths=[1.0, 1.0]),
            "control/pulses": rr.SeriesLines(names=["pulses"], colors=[(90, 90, 90)]),
            "vision/found": rr.SeriesPoints(names=["found"], colors=[(44, 160, 44)], marker_sizes=[1.5]),
            # (loop/lateness_ms and loop/busy_ms keep Rerun's defaults: readers of the recording
            # count the ticks there and expect every chunk to carry them)
        }
        modes = list(_MODE_COLORS)
        for s in streams:
            for path, style in styles.items():
                s.log(path, style, static=True)
            s.log("loop/mode", rr.StateConfiguration(values=modes, labels=modes,
                                                     colors=[_MODE_COLORS[m] for m in modes]), static=True)

    def _write_static(self, s: StaticRecord, streams: list[Any]) -> None:
        rr = self._rr
        self._static = s
        self._tolerance_nm = s.tolerance_um * 1e3
        lines = [
            f"| station | {s.station} |", "| --- | --- |",
            f"| period | {s.period_s * 1e3:g} ms |",
            f"| image size | {s.image_size_px[0]} x {s.image_size_px[1]} px |",
            f"| µm per count | {s.um_per_count:g} |",
            f"| tolerance | ±{s.tolerance_um * 1e3:g} nm |",
            f"| controller | {s.controller} |",
            f"| target | {'none' if s.target_px is None else f'({s.target_px[0]:.3f}, {s.target_px[1]:.3f}) px'} |",
            f"| stage_from_image (µm/px) | {'not calibrated' if s.stage_from_image is None else s.stage_from_image} |",
        ]
        w, h = s.image_size_px
        for st in streams:
            st.log("config/toml", rr.TextDocument(s.config_toml, media_type=rr.MediaType.TEXT), static=True)
            st.log("config/summary", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN),
                   static=True)
            if s.stage_from_image is not None:
                st.log("calibration/stage_from_image",
                       rr.Tensor(np.asarray(s.stage_from_image, dtype=np.float64), dim_names=["stage", "image"]),
                       static=True)
            st.log("camera/image/bounds", rr.Boxes2D(mins=[0.0, 0.0], sizes=[float(w), float(h)],
                                                     colors=[_BOUNDS_COLOR], radii=0.5), static=True)

    def _target_points(self, t: tuple[float, float]) -> Any:
        return self._rr.Points2D([[t[0] + 0.5, t[1] + 0.5]], radii=self._rr.Radius.ui_points(5.0),
                                 colors=_TARGET_U32)

    def _write_tick(self, r: TickRecord, image: np.ndarray | None) -> None:
        rr = self._rr
        add = self._add
        # loop accounting
        add("loop/lateness_ms", r, r.lateness_ms)
        add("loop/busy_ms", r, r.busy_ms)
        if r.overruns != self._last_overruns:
            add("loop/overruns", r, float(r.overruns))
            self._last_overruns = r.overruns
        if r.mode != self._last_mode:
            if r.mode in ("characterizing", "identifying") or self._last_mode in ("characterizing", "identifying"):
                self._calibration_mode_change(self._last_mode, r.mode)
            self._at(r)
            self._log("loop/mode", rr.StateChange(state=r.mode))
            self._last_mode = r.mode

        # read
        if r.position_um is not None:
            add("stage/position_um", r, r.position_um)
        if r.output_v is not None:
            add("stage/output_v", r, r.output_v)
        if r.state_age_ms is not None:
            add("stage/state_age_ms", r, r.state_age_ms)
        if r.frame_seq is not None and r.frame_seq != self._last_frame_seq:
            add("camera/frame_seq", r, float(r.frame_seq))
            self._last_frame_seq = r.frame_seq

        # sense
        if image is not None:
            self._at(r)
            self._write_image(image)
        if r.vision is not None:
            # overlays only on frames whose image is in the recording: an overlay of a newer
            # frame on an older image would show the mark where it is not
            self._write_vision(r, r.vision, image if image is not None else None,
                               overlay=image is not None or self._image_every() == 0)
        if r.target_px is not None and r.target_px != self._last_target:
            self._at(r)
            self._log("camera/image/target", self._target_points(r.target_px))
            self._last_target = r.target_px
        elif r.target_px is None and self._last_target is not None:
            self._at(r)
            self._log("camera/image/target", rr.Clear(recursive=False))
            self._last_target = None
        if r.error_um is not None:
            add("control/error_nm", r, (r.error_um[0] * 1e3, r.error_um[1] * 1e3))
        if r.estimate_um is not None:
            add("control/estimate_um", r, r.estimate_um)
        if r.goal_um is not None and r.error_um is not None:
            # the camera's view of the stage position: the goal minus what is still to go
            add("control/vision_um", r, (r.goal_um[0] - r.error_um[0], r.goal_um[1] - r.error_um[1]))
        if r.estimate_sd_um is not None:
            add("control/estimate_sd_nm", r, (r.estimate_sd_um[0] * 1e3, r.estimate_sd_um[1] * 1e3))

        # decide / act
        if r.command is not None:
            add("control/command_v", r, (r.command.vx, r.command.vy))
            if r.command.on_s != self._last_on_s:
                add("control/command_on_ms", r, r.command.on_s * 1e3)
                self._last_on_s = r.command.on_s
            if (r.command.vx, r.command.vy) != (0.0, 0.0):
                self._pulses += 1
            add("control/pulses", r, float(self._pulses))
        if r.mode in ("characterizing", "identifying"):
            self._calibration_tick(r)
        for ev in r.events:
            level, _, text = ev.partition(": ")
            lvl = _LEVELS.get(level.strip().lower())
            self._at(r)
            self._log("events", rr.TextLog(ev if lvl is None else text, level=lvl or "INFO"))
        self._write_dropped(False, r)

    def _write_dropped(self, final: bool, r: TickRecord | None = None) -> None:
        d = self.dropped
        if d != self._last_dropped:
            if r is not None:
                self._add("recorder/dropped", r, float(d))
            else:
                self._log("recorder/dropped", self._rr.Scalars(float(d)))
            self._last_dropped = d
        if final and d:
            self._log("events", self._rr.TextLog(
                f"recorder: {d} ticks dropped (queue full at {self.config.queue_max})", level="WARN"))

    def _write_image(self, image: np.ndarray) -> None:
        rr = self._rr
        if self.config.image_format == "jpeg":
            import cv2  # imencode releases the GIL: the control thread keeps running meanwhile

            ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality])
            if not ok:
                raise ValueError(f"JPEG encoding of a {image.shape} {image.dtype} frame failed")
            self._log("camera/image", rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))
        else:
            self._log("camera/image", rr.Image(image))
        self.images += 1

    def _write_zoom(self, image: np.ndarray, v: VisionRecord, target: tuple[float, float] | None) -> None:
        """A crop around the mark's centre, with the centre and the target on it."""
        rr = self._rr
        h, w = image.shape[:2]
        half = _ZOOM_PX // 2
        x0 = int(min(max(round(v.center_px[0]) - half, 0), max(w - _ZOOM_PX, 0)))
        y0 = int(min(max(round(v.center_px[1]) - half, 0), max(h - _ZOOM_PX, 0)))
        crop = np.ascontiguousarray(image[y0:y0 + _ZOOM_PX, x0:x0 + _ZOOM_PX])
        if self.config.image_format == "jpeg":
            import cv2

            ok, buf = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, max(self.config.jpeg_quality, 90)])
            self._log("camera/zoom", rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))
        else:
            self._log("camera/zoom", rr.Image(crop))
        c = [[v.center_px[0] - x0 + 0.5, v.center_px[1] - y0 + 0.5]]
        pts, colors = list(c), _CENTER_U32
        if target is not None:
            pts.append([target[0] - x0 + 0.5, target[1] - y0 + 0.5])
            colors = np.concatenate([_CENTER_U32, _TARGET_U32])
        # one entity for both points: fewer chunks
        self._log("camera/zoom/marks", rr.Points2D(pts, radii=rr.Radius.ui_points(4.0), colors=colors))
        if math.isfinite(v.radius_px) and v.radius_px > 0:
            self._log("camera/zoom/circle", rr.Ellipses2D(centers=c, half_sizes=[[v.radius_px, v.radius_px]],
                                                          colors=_CIRCLE_U32, line_radii=rr.Radius.ui_points(1.0)))

    def _write_mark(self, v: VisionRecord) -> None:
        """The mark's centre and, when the vision kept them, the final pass's edge points (fit
        in green, rejected in red), as one entity: the centre is the first point."""
        rr = self._rr
        cx, cy = v.center_px
        pts = np.array([[cx + 0.5, cy + 0.5]], dtype=np.float32)
        colors = _CENTER_U32
        radii = np.array([rr.Radius.ui_points(5.0)], dtype=np.float32)
        if v.edge_points_px is not None and len(v.edge_points_px):
            edges = np.asarray(v.edge_points_px, dtype=np.float32) + 0.5
            ok = np.ones(len(edges), bool) if v.edge_inliers is None else np.asarray(v.edge_inliers, bool)
            ecol = np.where(ok, _FIT_U32, _REJECTED_U32).astype(np.uint32)
            pts = np.concatenate([pts, edges])
            colors = np.concatenate([colors, ecol])
            radii = np.concatenate([radii, np.full(len(edges), 0.6, np.float32)])
        self._log("camera/image/mark", rr.Points2D(pts, radii=radii, colors=colors))

    def _write_vision_intermediates(self, v: VisionRecord) -> None:
        """When asked for: the coarse search's thresholded image."""
        rr = self._rr
        if v.binary is not None and self.config.vision_binary:
            self._log("vision/binary", rr.Image(np.asarray(v.binary, dtype=np.uint8) * (255 if v.binary.max() <= 1 else 1)))

    def _write_vision(self, r: TickRecord, v: VisionRecord, image: np.ndarray | None, overlay: bool = True) -> None:
        rr = self._rr
        add = self._add
        add("vision/found", r, 1.0 if v.found else 0.0)
        add("vision/elapsed_ms", r, v.elapsed_ms)
        if not v.found:
            if v.reason != self._last_reason:
                self._at(r)
                self._log("vision/reason", rr.TextLog(v.reason or "not found", level="WARN"))
                self._last_reason = v.reason
            if overlay:
                # a stale overlay would show a mark that is not there
                self._at(r)
                self._log("camera/image/mark", rr.Clear(recursive=False))
                self._log("camera/image/circle", rr.Clear(recursive=False))
            return
        self._last_reason = None
        cx, cy = v.center_px
        add("vision/center_px", r, (cx, cy))
        cov = v.covariance_px2
        add("vision/sd_px", r, (math.sqrt(max(cov[0][0], 0.0)), math.sqrt(max(cov[1][1], 0.0))))
        add("vision/radius_px", r, v.radius_px)
        add("vision/rms_residual_px", r, v.rms_residual_px)
        add("vision/coverage", r, v.coverage)
        add("vision/n_edge_points", r, float(v.n_edge_points))
        if not overlay:
            return
        self._at(r)
        self._write_vision_intermediates(v)
        centre = [[cx + 0.5, cy + 0.5]]
        self._write_mark(v)
        if math.isfinite(v.radius_px) and v.radius_px > 0:
            self._log("camera/image/circle", rr.Ellipses2D(centers=centre, half_sizes=[[v.radius_px, v.radius_px]],
                                                           colors=_CIRCLE_U32, line_radii=0.5))
        if image is not None:
            self._write_zoom(image, v, r.target_px)

    # ------------------------------------------------------------------ calibration tab
    def _calibration_mode_change(self, old: str | None, new: str) -> None:
        if new in ("characterizing", "identifying"):
            self._cal.reset()
        elif old == "identifying":
            self._write_identification_fit()

    def _calibration_tick(self, r: TickRecord) -> None:
        c = self._cal
        if r.mode == "characterizing":
            if r.command is not None and r.position_um is not None:
                # a pulse is sent only once the previous one is confirmed: the displacement of
                # the previous pulse is the position now minus the position when it was sent
                if c.last_cmd is not None and c.last_pos is not None:
                    for i, axis in enumerate("xy"):
                        v = c.last_cmd[i]
                        if v != 0.0:
                            c.steps[axis].setdefault(round(v, 4), []).append(r.position_um[i] - c.last_pos[i])
                            c.latest[axis] = round(v, 4)
                            c.dirty = True
                c.last_cmd, c.last_pos = (r.command.vx, r.command.vy), r.position_um
        elif r.mode == "identifying":
            v = r.vision
            if v is not None and v.found and r.position_um is not None and r.command is None:
                # a measurement point: the stage stood still since the previous tick
                if c.prev_pos == r.position_um:
                    c.points.append((r.position_um, v.center_px))
                    c.dirty = True
                c.prev_pos = r.position_um

    def _write_calibration(self) -> None:
        rr = self._rr
        c = self._cal
        c.dirty = False
        for axis in "xy":
            steps = c.steps[axis]
            if steps:
                volts = sorted(steps)
                self._log(f"calibration/characterize/mean_step_um/{axis}",
                          rr.BarChart([float(np.mean(steps[v])) for v in volts], abscissa=volts,
                                      widths=[0.04] * len(volts), color=X_COLOR if axis == "x" else Y_COLOR))
                latest = steps[c.latest[axis]]
                if len(latest) >= 2:
                    counts, edges = np.histogram(latest, bins=min(20, max(5, len(latest) // 3)))
                    self._log(f"calibration/characterize/histogram/{axis}",
                              rr.BarChart(counts.astype(np.float64), abscissa=(edges[:-1] + edges[1:]) / 2,
                                          widths=np.diff(edges) * 0.9, color=X_COLOR if axis == "x" else Y_COLOR))
        if c.points:
            pos = np.asarray([p for p, _ in c.points], dtype=np.float64)
            self._log("calibration/identify/pattern", rr.Points2D(pos, radii=rr.Radius.ui_points(4.0),
                                                                  colors=[(188, 189, 34)]))

    def _write_identification_fit(self) -> None:
        """After an identification: a least-squares fit of the mark (px) to the stage position
        (µm) through the recorded points, and each point's residual (the view's check, not the
        daemon's own result)."""
        rr = self._rr
        c = self._cal
        if len(c.points) < 4:
            return
        pos = np.asarray([p for p, _ in c.points], dtype=np.float64)
        px = np.asarray([m for _, m in c.points], dtype=np.float64)
        design = np.column_stack([pos, np.ones(len(pos))])
        coef, *_ = np.linalg.lstsq(design, px, rcond=None)
        res = px - design @ coef
        self._log("calibration/identify/residuals", rr.Arrows2D(origins=pos, vectors=res * 200.0,
                                                                colors=[_CENTER_COLOR]))
        self._log("calibration/identify/residuals/points", rr.Points2D(pos, radii=rr.Radius.ui_points(3.0),
                                                                       colors=[(188, 189, 34)]))
        self._log("calibration/identify/residual_rms_px", rr.Scalars(float(np.sqrt(np.mean(res ** 2)))))


__all__ = ["RerunConfig", "Recorder", "default_blueprint", "load_rerun_config", "release_dropped_streams", "resolve_path",
           "X_COLOR", "Y_COLOR"]
