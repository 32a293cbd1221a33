"""What a tick decided from, encoded for the recording, and read back for ``nanoalign replay``.

Two entities in the Rerun recording hold it (schema ``nanoalign-replay``, version ``VERSION``;
docs/recording.md is the reference):

    replay/static   static TextDocument, JSON: software, the effective configuration, the
                    calibration files in force (verbatim), the stage link's sender name, the
                    simulated stage's setup (seed, SimConfig) when the station is simulated
    replay/tick     TextDocument, JSON, one per tick (timeline ``tick``): the stage state read
                    (every field), liveliness, the newest frame's seq/stamp/size, the vision
                    result sensed, the requests taken (op, id, body), the stage events since
                    the previous tick, the command sent, the mode after the tick, the events,
                    the last result when it changed
    replay/frame    EncodedImage, PNG (lossless), only for frames a decision was taken on

JSON keeps every float exactly (``repr`` round trip; NaN as ``NaN``). Encoding happens in the
recorder's thread, never in the tick. Reading uses Rerun's own reader (``rerun.chunk.RrdReader``):
a file with no footer (a process killed with SIGKILL) reads up to its last complete chunk.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from daemon.errors import NanoalignError
from daemon.io.messages import fields_of
from daemon.records import StaticRecord, TickRecord

SCHEMA = "nanoalign-replay"
#: the schema version this code writes and reads; bump it when a field changes meaning
VERSION = 1
STATIC_PATH, TICK_PATH, FRAME_PATH = "replay/static", "replay/tick", "replay/frame"
_VISION_FIELDS = ("found", "reason", "center_px", "radius_px", "covariance_px2", "n_edge_points",
                  "rms_residual_px", "coverage", "mark", "polarity", "contrast", "blur_sigma_px")


class ReplayFormatError(NanoalignError):
    """A recording without replay data, or written with a schema this version cannot read."""


def _plain(value: Any) -> Any:
    """Tuples and numpy values as JSON types (NaN stays NaN: json writes and reads it)."""
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def encode_static(s: StaticRecord) -> str:
    return json.dumps({
        "schema": SCHEMA, "v": VERSION, "software": s.software, "station": s.station, "period_s": s.period_s,
        "image_size_px": list(s.image_size_px), "config": json.loads(s.config_json) if s.config_json else None,
        "config_toml": s.config_toml, "matrix_json": s.matrix_json, "characterization_json": s.characterization_json,
        "step_models": s.step_models, "stage_src": s.stage_src,
        "simulation": json.loads(s.simulation_json) if s.simulation_json else None})


def vision_dict(v: Any) -> dict[str, Any] | None:
    """A daemon.vision.FiducialResult as JSON types (without its intermediates)."""
    return None if v is None else {k: _plain(getattr(v, k)) for k in _VISION_FIELDS}


def encode_tick(r: TickRecord, last_result: bool = True) -> str:
    """One tick as JSON; ``last_result`` False leaves out an unchanged last result."""
    return json.dumps({
        "schema": SCHEMA, "v": VERSION, "tick": r.tick, "t_s": r.t_s, "stamp_ns": r.stamp_ns,
        "lateness_ms": r.lateness_ms, "mode": r.mode, "alive": r.stage_alive,
        "state": _plain(fields_of(r.state)) if r.state is not None else None,
        "frame": None if r.frame_seq is None else {"seq": r.frame_seq, "stamp_ns": r.frame_stamp_ns,
                                                   "size_px": _plain(r.frame_size_px)},
        "vision": vision_dict(r.vision_result), "tracked": r.vision_tracked,
        "decision_frame": r.decision_image is not None,
        "requests": [_plain(asdict(q)) for q in r.requests],
        "stage_events": [_plain(fields_of(e)) for e in r.stage_events],
        "command": _plain(fields_of(r.command)) if r.command is not None else None,
        "events": list(r.events),
        **({"last_result": _plain(r.last_result)} if last_result else {})})


def encode_frame_png(image: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:
        raise ValueError(f"PNG encoding of a {image.shape} {image.dtype} frame failed")
    return buf.tobytes()


def time_columns(rr: Any, ticks: list[int], stamps_ns: list[int], loop_s: list[float]) -> list[Any]:
    """The recording's three timelines for rows sent as columns: ``tick``, ``time`` (the wall
    clock) and ``loop_s`` (since the run's first tick)."""
    return [rr.TimeColumn("tick", sequence=ticks),
            rr.TimeColumn("time", timestamp=np.asarray(stamps_ns, dtype="datetime64[ns]")),
            rr.TimeColumn("loop_s", duration=np.asarray(loop_s, dtype=np.float64))]


class ReplayLog:
    """Logs the replay entities on a recording stream, from the recorder's thread. The static
    record and the decision frames are logged at once (the frames at the tick's time, already
    set); the ticks' documents are buffered and written as one chunk by ``flush`` (the recorder
    flushes with its series, before a rotation and at close): a ``log`` call per tick cost ~0.3 ms
    of CPU, a column of them a few µs a tick. Remembers the last result logged, so it is
    written on change."""

    def __init__(self, rec: Any, frames: bool = True):
        """``frames``: log the decision frames (PNG, ~200 KB each for a noisy 768x494 frame)."""
        import rerun as rr

        self._rec, self._rr, self._frames = rec, rr, frames
        self._last_result: Any = None
        self._ticks: list[int] = []
        self._stamps: list[int] = []
        self._loop: list[float] = []
        self._texts: list[str] = []

    def write(self, record: StaticRecord | TickRecord, loop_s: float = 0.0) -> None:
        """``loop_s``: the tick's time on the recorder's ``loop_s`` timeline."""
        rr = self._rr
        if isinstance(record, StaticRecord):
            self._rec.log(STATIC_PATH, rr.TextDocument(encode_static(record)), static=True)
            return
        changed = record.last_result is not self._last_result
        self._last_result = record.last_result
        self._ticks.append(record.tick)
        self._stamps.append(record.stamp_ns)
        self._loop.append(loop_s)
        self._texts.append(encode_tick(record, last_result=changed))
        if self._frames and record.decision_image is not None:
            self._rec.log(FRAME_PATH, rr.EncodedImage(contents=encode_frame_png(record.decision_image),
                                                      media_type="image/png"))

    def flush(self) -> None:
        """Write the buffered ticks' documents as one chunk."""
        if not self._ticks:
            return
        rr = self._rr
        ticks, stamps, loop, texts = self._ticks, self._stamps, self._loop, self._texts
        self._ticks, self._stamps, self._loop, self._texts = [], [], [], []
        self._rec.send_columns(TICK_PATH, indexes=time_columns(rr, ticks, stamps, loop),
                               columns=rr.TextDocument.columns(text=texts))


# ------------------------------------------------------------------------------------ reading
@dataclass
class Recording:
    """A recording's replay data: ``static`` (dict), ``ticks`` (dicts in tick order, each with
    ``last_result`` filled in from the last change), ``frames`` (tick -> image), ``gaps`` (ticks
    missing between the first and the last: the recorder dropped them), ``truncated``."""

    path: str
    static: dict[str, Any]
    ticks: list[dict[str, Any]]
    frames: dict[int, np.ndarray] = field(default_factory=dict)
    gaps: list[int] = field(default_factory=list)
    truncated: bool = False  # no RRD footer: the writer was killed; read up to its last complete chunk


def _text(row: dict[str, Any]) -> str | None:
    for k, v in row.items():
        if k.endswith(":text") and v:
            return v[0] if isinstance(v, list) else v
    return None


def _frames(batch: Any, cv2: Any) -> dict[int, np.ndarray]:
    """tick -> decoded image of a chunk of ``replay/frame`` (the blobs read as arrays, not lists)."""
    names = batch.schema.names
    blob = next((n for n in names if n.endswith(":blob")), None)
    if blob is None or "tick" not in names:
        return {}
    out = {}
    ticks, blobs = batch.column("tick").to_pylist(), batch.column(blob)
    for i, tick in enumerate(ticks):
        cell = blobs[i]
        if tick is None or not cell.is_valid or len(cell.values) == 0:
            continue
        data = cell.values[0].values.to_numpy(zero_copy_only=False)
        out[int(tick)] = cv2.imdecode(np.asarray(data, np.uint8), cv2.IMREAD_UNCHANGED)
    return out


def _check(doc: dict[str, Any], where: str) -> dict[str, Any]:
    if doc.get("schema") != SCHEMA:
        raise ReplayFormatError(f"{where}: schema {doc.get('schema')!r}, expected {SCHEMA!r}")
    v = doc.get("v")
    if not isinstance(v, int) or v > VERSION:
        raise ReplayFormatError(f"{where}: replay schema version {v!r}, written by a newer nanoalign "
                                f"(this one reads version {VERSION})")
    return doc


def read_recording(path: str | Path, frames: bool = True) -> Recording:
    """Read the replay entities of an .rrd file with Rerun's reader; ReplayFormatError when the
    file holds none (recorded by a version before replay, or not a nanoalign recording)."""
    import cv2
    from rerun.chunk import RrdReader

    path = str(path)
    if not Path(path).exists():
        raise ReplayFormatError(f"{path}: no such recording")
    static: dict[str, Any] | None = None
    ticks: dict[int, dict[str, Any]] = {}
    images: dict[int, np.ndarray] = {}
    try:
        with warnings.catch_warnings(record=True) as caught:  # a file without its footer warns
            warnings.simplefilter("always")
            stream = RrdReader(path).stream()
    except Exception as exc:  # Rerun's own error for a file that is not an RRD
        raise ReplayFormatError(f"{path}: not a readable Rerun recording ({exc})") from exc
    truncated = any("footer" in str(w.message) for w in caught)
    for chunk in stream:
        entity = chunk.entity_path.lstrip("/")
        if entity not in (STATIC_PATH, TICK_PATH, FRAME_PATH) or (entity == FRAME_PATH and not frames):
            continue
        batch = chunk.to_record_batch()
        if entity == FRAME_PATH:
            images.update(_frames(batch, cv2))
            continue
        # only the text column: the time columns are not needed, and pyarrow refuses to turn a
        # nanosecond duration that is not a whole microsecond into a Python value
        names = [n for n in batch.schema.names if n.endswith(":text")]
        rows = batch.select(names).to_pylist() if names else []
        for row in rows:
            if entity == STATIC_PATH:
                text = _text(row)
                if text:
                    static = _check(json.loads(text), f"{path}: {STATIC_PATH}")
            elif entity == TICK_PATH:
                text = _text(row)
                if text:
                    doc = _check(json.loads(text), f"{path}: {TICK_PATH}")
                    ticks[int(doc["tick"])] = doc
    if static is None:
        raise ReplayFormatError(f"{path}: no {STATIC_PATH} entity: recorded by a nanoalign without replay "
                                f"data, or not a nanoalign recording")
    order = sorted(ticks)
    gaps = sorted(set(range(order[0], order[-1] + 1)) - set(order)) if order else []
    out, last = [], None
    for t in order:
        doc = ticks[t]
        if "last_result" in doc:
            last = doc["last_result"]
        else:
            doc["last_result"] = last
        out.append(doc)
    return Recording(path, static, out, images, gaps, truncated)


def vision_result(doc: dict[str, Any] | None) -> Any:
    """A recorded vision result back as a daemon.vision.FiducialResult."""
    from daemon.vision import FiducialResult

    if doc is None:
        return None
    kw = dict(doc)
    kw["center_px"] = tuple(float(v) for v in kw["center_px"])
    kw["covariance_px2"] = tuple(tuple(float(v) for v in row) for row in kw["covariance_px2"])
    names = {f.name for f in fields(FiducialResult)}
    return FiducialResult(**{k: v for k, v in kw.items() if k in names})


def finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


__all__ = ["FRAME_PATH", "Recording", "ReplayFormatError", "ReplayLog", "SCHEMA", "STATIC_PATH", "TICK_PATH",
           "VERSION", "encode_static", "encode_tick", "read_recording", "time_columns", "vision_dict", "vision_result"]
