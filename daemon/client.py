"""The Python client of a nanoalign station: ``from daemon import Station``.

    from daemon import Station

    with Station.connect("sim1", "tcp/127.0.0.1:7448") as station:
        print(station.status().mode)
        station.home()
        m = station.identify()                     # IdentifyResult: .matrix_px_per_um
        r = station.align((400.25, 240.5), on_progress=print)
        print(r.success, r.residual_nm)            # AlignResult: nm on both axes

Every procedure (``home``, ``characterize``, ``identify``, ``align``) sends its request, then by
default waits for *its* result (the daemon tags each result with the request's id) and returns
a typed result; ``wait=False`` returns the request id at once (``wait_result(id)`` later). A
refused request, a daemon that does not answer, or a timeout raise ``NanoalignError`` with the
daemon's own message. ``on_progress`` is called with a ``Progress`` at most once per
``progress_every_s`` while the procedure runs (from the status stream). ``events()`` iterates
over the daemon's events.

Units: errors and residuals in nm, moves and positions in µm, voltages in V, image points in px
(x = column, y = row, pixel centres at integers).

Network: a Zenoh session opened with a default ``zenoh.Config()`` is a peer that listens on
every interface and scouts by multicast. ``Station.connect`` opens a peer that listens on
127.0.0.1 only (an ephemeral port), with multicast scouting off, and connects to ``endpoint``;
``client_mode=True`` connects through a router instead and listens nowhere. A ``zenoh_config``
file (credentials, TLS) is applied first.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from daemon.errors import NanoalignError
from daemon.io.api import querier_identity
from daemon.io.messages import API_OPS, refusal
from daemon.io.stop_signals import SLICE_S

#: the operations of the daemon's API (docs/api.md)
OPS = API_OPS  # every op a client may ask (daemon.io.messages)


@dataclass(frozen=True)
class Mark:
    found: bool
    center_px: tuple[float, float] | None
    reason: str = ""


@dataclass(frozen=True)
class Result:
    """The end of a procedure: ``success``, and ``reason`` when it failed or was stopped."""

    op: str
    request: int | None
    success: bool
    reason: str = ""
    pulses: int | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)


@dataclass(frozen=True)
class HomeResult(Result):
    counts: tuple[int, int] | None = None


@dataclass(frozen=True)
class IdentifyResult(Result):
    #: the characteristic matrix: image px per stage µm, rows (x_px, y_px), columns (x_um, y_um)
    matrix_px_per_um: tuple[tuple[float, float], tuple[float, float]] | None = None
    residual_rms_px: float | None = None
    condition_number: float | None = None


@dataclass(frozen=True)
class StepRow:
    """One voltage of a characterisation: mean and SD of the step per pulse (µm)."""

    voltage_v: float
    n: int
    mean_um: float
    sd_um: float
    stall_fraction: float


@dataclass(frozen=True)
class CharacterizeResult(Result):
    file: str = ""
    table: dict[str, tuple[StepRow, ...]] = field(default_factory=dict)


@dataclass(frozen=True)
class AlignResult(Result):
    iterations: int | None = None
    #: the camera-measured remaining stage error (target - mark through the matrix), nm
    residual_nm: tuple[float, float] | None = None
    residual_px: tuple[float, float] | None = None


@dataclass(frozen=True)
class Status:
    station: str
    mode: str
    fault: str
    tick: int
    stage_alive: bool
    counts: tuple[int, int] | None
    homed: bool
    target_px: tuple[float, float] | None
    matrix_px_per_um: tuple[tuple[float, float], tuple[float, float]] | None
    step_models: str
    mark: Mark | None
    last_result: Result | None
    lateness_p50_ms: float | None
    lateness_p99_ms: float | None
    overruns: int
    software: str = ""
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def error_nm(self) -> tuple[float, float] | None:
        """target - mark through the matrix (nm), when the mark is seen and a matrix known."""
        return error_nm(self.raw)


@dataclass(frozen=True)
class Progress:
    """Where a running procedure is, from the status stream."""

    op: str
    mode: str
    elapsed_s: float
    tick: int
    counts: tuple[int, int] | None
    error_nm: tuple[float, float] | None
    pulses: int | None = None
    phase: str = ""


@dataclass(frozen=True)
class Event:
    level: str  # "info", "warn" or "error"
    message: str
    mode: str
    tick: int
    stamp_ns: int


def _pair(v: Any, cast=float) -> tuple | None:
    return (cast(v[0]), cast(v[1])) if v is not None else None


def error_nm(st: dict[str, Any]) -> tuple[float, float] | None:
    """The current error (nm) of a raw status: its ``progress.error_nm`` when the daemon sends
    one, else target - mark through the inverse of the characteristic matrix."""
    prog = st.get("progress") or {}
    if prog.get("error_nm") is not None:
        return _pair(prog["error_nm"])
    mark, a, t = st.get("mark") or {}, st.get("matrix"), st.get("target_px")
    c = mark.get("center_px")
    if not (mark.get("found") and c and a and t):
        return None
    # solve A e = (t - c) for e (µm), 2 x 2 by hand
    (p, q), (r, s) = a
    det = p * s - q * r
    if det == 0 or not math.isfinite(det):
        return None
    bx, by = t[0] - c[0], t[1] - c[1]
    return ((s * bx - q * by) / det * 1e3, (-r * bx + p * by) / det * 1e3)


def residual_nm(r: dict[str, Any]) -> tuple[float, float] | None:
    """An align result's residual (nm): ``residual_nm``, or ``residual_um`` x 1000."""
    if r.get("residual_nm") is not None:
        return _pair(r["residual_nm"])
    if r.get("residual_um") is not None:
        return (float(r["residual_um"][0]) * 1e3, float(r["residual_um"][1]) * 1e3)
    return None


def parse_result(r: dict[str, Any] | None) -> Result | None:
    """A typed result from a status's raw ``last_result``."""
    if not r:
        return None
    base = dict(op=str(r.get("op", "")), request=r.get("request"), success=bool(r.get("success")),
                reason=str(r.get("reason", "")), pulses=r.get("pulses"), raw=r)
    op = base["op"]
    if op == "align":
        return AlignResult(**base, iterations=r.get("iterations"), residual_nm=residual_nm(r),
                           residual_px=_pair(r.get("residual_px")))
    if op == "identify":
        m = r.get("matrix")
        return IdentifyResult(**base, matrix_px_per_um=tuple(map(tuple, m)) if m else None,
                              residual_rms_px=r.get("residual_rms_px"), condition_number=r.get("condition_number"))
    if op in ("characterize", "characterizing"):
        table = {axis: tuple(StepRow(float(v), int(n), float(mu), float(sd), float(stall))
                             for v, n, mu, sd, stall in rows)
                 for axis, rows in (r.get("table") or {}).items()}
        return CharacterizeResult(**base, file=str(r.get("file", "")), table=table)
    if op in ("home", "homing"):
        return HomeResult(**base, counts=_pair(r.get("counts"), int))
    return Result(**base)


def parse_status(st: dict[str, Any]) -> Status:
    """A typed status from the daemon's JSON status."""
    mark = st.get("mark")
    lat = st.get("lateness_ms") or {}
    m = st.get("matrix")
    return Status(
        station=st.get("station", ""), mode=st.get("mode", ""), fault=st.get("fault", ""), tick=int(st.get("tick", 0)),
        stage_alive=bool(st.get("stage_alive")), counts=_pair(st.get("counts"), int), homed=bool(st.get("homed")),
        target_px=_pair(st.get("target_px")), matrix_px_per_um=tuple(map(tuple, m)) if m else None,
        step_models=str(st.get("step_models", "")),
        mark=Mark(bool(mark.get("found")), _pair(mark.get("center_px")), mark.get("reason", "")) if mark else None,
        last_result=parse_result(st.get("last_result")), lateness_p50_ms=lat.get("p50"),
        lateness_p99_ms=lat.get("p99"), overruns=int(st.get("overruns", 0)), software=st.get("software", ""), raw=st)


def parse_event(e: dict[str, Any]) -> Event:
    return Event(level=str(e.get("level", "")), message=str(e.get("message", "")), mode=str(e.get("mode", "")),
                 tick=int(e.get("tick", 0)), stamp_ns=int(e.get("stamp_ns", 0)))


def _progress(op: str, st: dict[str, Any], started: float) -> Progress:
    prog = st.get("progress") or {}
    return Progress(op=op, mode=st.get("mode", ""), elapsed_s=time.monotonic() - started, tick=int(st.get("tick", 0)),
                    counts=_pair(st.get("counts"), int), error_nm=error_nm(st), pulses=prog.get("pulses"),
                    phase=str(prog.get("phase", "")))


class Station:
    """One daemon, reached over Zenoh. Open with ``Station.connect``; close (or use ``with``)."""

    def __init__(self, session: Any, station: str, endpoint: str = "", owns_session: bool = False):
        from daemon.io.keys import StationKeys

        self.session = session
        self.name = station
        self.endpoint = endpoint
        self._owns = owns_session
        self.keys = StationKeys(station)
        self._status: dict[str, Any] | None = None
        self._cond = threading.Condition()
        self._event_queues: list[queue.Queue] = []
        self._subs = [session.declare_subscriber(self.keys.daemon_status, self._on_status),
                      session.declare_subscriber(self.keys.daemon_event, self._on_event)]

    @classmethod
    def connect(cls, station: str = "sim1", endpoint: str | Sequence[str] | None = "tcp/127.0.0.1:7448",
                zenoh_config: str | Path | None = None, *, client_mode: bool = False) -> Station:
        """Open a Zenoh session to the daemon at ``endpoint`` (one or several; listening on
        loopback only)."""
        from daemon.io.config import ZenohConfig
        from daemon.io.zenoh_session import open_session

        endpoints = (endpoint,) if isinstance(endpoint, str) else tuple(endpoint or ())
        session = open_session(ZenohConfig(mode="client" if client_mode else "peer",
                                           listen=() if client_mode else ("tcp/127.0.0.1:0",),
                                           connect=endpoints, config_file=str(zenoh_config or "")))
        return cls(session, station, ", ".join(endpoints), owns_session=True)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs = []
        if self._owns:
            self.session.close()
            self._owns = False

    def __enter__(self) -> Station:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ callbacks
    def _on_status(self, sample: Any) -> None:
        try:
            st = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._cond:
            self._status = st
            self._cond.notify_all()

    def _on_event(self, sample: Any) -> None:
        try:
            e = parse_event(json.loads(sample.payload.to_bytes()))
        except (ValueError, TypeError):
            return
        for q in list(self._event_queues):
            q.put(e)

    # ------------------------------------------------------------------ requests
    def _where(self) -> str:
        return f"station {self.name!r}" + (f" at {self.endpoint}" if self.endpoint else "")

    def request(self, op: str, body: dict[str, Any] | None = None, timeout_s: float = 5.0) -> dict[str, Any]:
        """One raw request; the daemon's JSON reply. NanoalignError when refused or unanswered."""
        if op not in OPS:
            raise NanoalignError(f"unknown op {op!r}: expected one of {', '.join(OPS)}")
        key = self.keys.api(op)
        payload = json.dumps(body).encode() if body else None
        deadline = time.monotonic() + timeout_s
        pause = threading.Event()
        while True:
            # A session just opened may not know the daemon's queryable yet: such a query ends at
            # once with no reply. Ask again until the deadline (a request is only ever acted on
            # once: it either got a reply or reached no daemon).
            left = deadline - time.monotonic()
            for reply in self.session.get(key, payload=payload, timeout=max(0.05, left), **querier_identity(self.session)):
                if reply.ok is not None:
                    return json.loads(reply.ok.payload.to_bytes())
                text = reply.err.payload.to_string()
                if text.strip() == "Timeout":
                    break
                raise refusal(op, text)
            if time.monotonic() + 0.1 >= deadline:
                break
            pause.wait(0.1)
        raise NanoalignError(f"no daemon answered on {self._where()} within {timeout_s:g} s "
                             f"(not running, another station name or port, or access denied)")

    def status_raw(self, timeout_s: float = 5.0) -> dict[str, Any]:
        st = self.request("status", timeout_s=timeout_s)
        with self._cond:
            if self._status is None or st.get("tick", 0) >= self._status.get("tick", 0):
                self._status = st
        return st

    def status(self, timeout_s: float = 5.0) -> Status:
        """The daemon's status, asked for now."""
        return parse_status(self.status_raw(timeout_s))

    def stop(self) -> None:
        """0 V now; any procedure ends (a fault stays latched)."""
        self.request("stop")

    def reset(self) -> None:
        """Clear a latched fault."""
        self.request("reset")

    def set_target(self, target_px: tuple[float, float]) -> None:
        self.request("target", {"target_px": [float(target_px[0]), float(target_px[1])]})

    def home(self, *, wait: bool | float = True, on_progress: Callable[[Progress], None] | None = None,
             progress_every_s: float = 1.0) -> HomeResult | int:
        return self._procedure("home", None, wait, on_progress, progress_every_s, 60.0)  # type: ignore[return-value]

    def identify(self, *, wait: bool | float = True, on_progress: Callable[[Progress], None] | None = None,
                 progress_every_s: float = 1.0) -> IdentifyResult | int:
        return self._procedure("identify", None, wait, on_progress, progress_every_s, 300.0)  # type: ignore[return-value]

    def characterize(self, repetitions: int | None = None, *, wait: bool | float = True,
                     on_progress: Callable[[Progress], None] | None = None,
                     progress_every_s: float = 1.0) -> CharacterizeResult | int:
        body = {"repetitions": int(repetitions)} if repetitions is not None else None
        return self._procedure("characterize", body, wait, on_progress, progress_every_s, 1800.0)  # type: ignore[return-value]

    def align(self, target_px: tuple[float, float] | None = None, *, wait: bool | float = True,
              on_progress: Callable[[Progress], None] | None = None,
              progress_every_s: float = 1.0) -> AlignResult | int:
        """Align the mark to ``target_px`` (image px; None: the daemon's current target)."""
        body = {"target_px": [float(target_px[0]), float(target_px[1])]} if target_px is not None else None
        return self._procedure("align", body, wait, on_progress, progress_every_s, 300.0)  # type: ignore[return-value]

    def _procedure(self, op: str, body, wait, on_progress, every_s: float, default_wait_s: float) -> Result | int:
        reply = self.request(op, body)
        request_id = int(reply["request"])
        if wait is False:
            return request_id
        timeout_s = default_wait_s if wait is True else float(wait)
        return self.wait_result(request_id, timeout_s, op=op, on_progress=on_progress, progress_every_s=every_s)

    def wait_result(self, request_id: int, timeout_s: float = 300.0, *, op: str = "",
                    on_progress: Callable[[Progress], None] | None = None, progress_every_s: float = 1.0) -> Result:
        """Wait for the end of the procedure started by ``request_id``; its typed result."""
        started = time.monotonic()
        deadline = started + timeout_s
        next_progress = started + progress_every_s
        with self._cond:
            while True:
                st = self._status
                if st is not None and (st.get("last_result") or {}).get("request") == request_id:
                    result = parse_result(st["last_result"])
                    assert result is not None
                    return result
                now = time.monotonic()
                if on_progress is not None and st is not None and now >= next_progress:
                    next_progress = now + progress_every_s
                    self._cond.release()
                    try:
                        on_progress(_progress(op, st, started))
                    finally:
                        self._cond.acquire()
                    continue
                left = deadline - now
                if left <= 0:
                    mode = st["mode"] if st else "unknown (no status received)"
                    fault = f" ({st['fault']})" if st and st.get("fault") else ""
                    raise NanoalignError(f"timed out after {timeout_s:g} s waiting for the end of {op or 'request'} "
                                         f"{request_id}: mode {mode}{fault}")
                # in slices: a Ctrl-C the kernel handed to a Zenoh thread runs once this thread
                # returns to the interpreter (daemon/io/stop_signals.py)
                self._cond.wait(min(left, SLICE_S, max(0.01, next_progress - now)) if on_progress
                                else min(left, SLICE_S))

    def wait_status(self, predicate: Callable[[Status], bool], timeout_s: float) -> Status:
        """Wait on the published status until ``predicate(status)`` holds."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._status is not None:
                    st = parse_status(self._status)
                    if predicate(st):
                        return st
                left = deadline - time.monotonic()
                if left <= 0:
                    raise NanoalignError(f"timed out after {timeout_s:g} s waiting on {self._where()}'s status")
                self._cond.wait(min(left, SLICE_S))

    def events(self, timeout_s: float | None = None) -> Iterator[Event]:
        """The daemon's events as they come; ends after ``timeout_s`` without one (None: never)."""
        q: queue.Queue = queue.Queue()
        self._event_queues.append(q)
        try:
            last = time.monotonic()
            while True:
                try:  # in slices, as above
                    ev = q.get(timeout=SLICE_S)
                except queue.Empty:
                    if timeout_s is not None and time.monotonic() - last >= timeout_s:
                        return
                    continue
                yield ev
                last = time.monotonic()
        finally:
            self._event_queues.remove(q)


__all__ = ["AlignResult", "CharacterizeResult", "Event", "HomeResult", "IdentifyResult", "Mark", "Progress",
           "Result", "Station", "Status", "StepRow", "error_nm", "parse_result", "parse_status", "residual_nm"]
