"""Operators' side of the daemon API: the text ``nanoalign ctl`` and ``nanoalign watch`` print,
and ``DaemonClient``, the raw-JSON client the system tests and benchmarks use.

Scripts use ``daemon.Station`` (``daemon/client.py``): typed results, progress, events.
Requests are Zenoh queries on ``nanoalign/<station>/api/<op>`` with an optional JSON body; the
daemon replies ``{"ok": true, ...}`` or an error reply with ``{"ok": false, "error": ...}``.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import zenoh

from daemon.errors import NanoalignError
from daemon.io.api import querier_identity
from daemon.io.keys import StationKeys
from daemon.io.messages import API_OPS, refusal

OPS = API_OPS  # every op a client may ask (daemon.io.messages)


class DaemonClient:
    """Send requests to a daemon and follow its status."""

    def __init__(self, session: zenoh.Session, station: str):
        self.session = session
        self.keys = StationKeys(station)
        self.status: dict[str, Any] | None = None
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(self.keys.daemon_status, self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            st = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._cond:
            self.status = st
            self._cond.notify_all()

    def close(self) -> None:
        self._sub.undeclare()

    def request(self, op: str, body: dict[str, Any] | None = None, timeout_s: float = 5.0) -> dict[str, Any]:
        """One request; raises NanoalignError with the daemon's message when refused or unanswered."""
        if op not in OPS:
            raise NanoalignError(f"unknown op {op!r}: expected one of {', '.join(OPS)}")
        payload = json.dumps(body).encode() if body else None
        key = self.keys.api(op)
        replies = self.session.get(key, payload=payload, timeout=timeout_s, **querier_identity(self.session))
        for reply in replies:
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            raise refusal(op, reply.err.payload.to_string())
        raise NanoalignError(f"no daemon answered on {key} (not running, or access denied)")

    def wait_status(self, predicate, timeout_s: float, what: str) -> dict[str, Any]:
        """Wait on the published status until ``predicate(status)`` holds; NanoalignError on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                st = self.status
                if st is not None and predicate(st):
                    return st
                left = deadline - time.monotonic()
                if left <= 0:
                    mode = st["mode"] if st else "unknown (no status received)"
                    fault = f" ({st['fault']})" if st and st.get("fault") else ""
                    raise NanoalignError(f"timed out after {timeout_s} s waiting for {what}: mode {mode}{fault}")
                self._cond.wait(left)

    def wait_result(self, request_id: int, timeout_s: float) -> dict[str, Any]:
        """Wait until the daemon reports the end of the procedure started by ``request_id``
        (``last_result.request``, success or not)."""
        return self.wait_status(lambda st: (st.get("last_result") or {}).get("request") == request_id, timeout_s,
                                f"the end of request {request_id}")

    def wait_mode(self, modes: tuple[str, ...], timeout_s: float, after_tick: int = 0) -> dict[str, Any]:
        """Wait until the published mode is one of ``modes`` at a tick after ``after_tick``."""
        return self.wait_status(lambda st: st["mode"] in modes and st["tick"] > after_tick, timeout_s,
                                f"mode {modes}")


class SilenceWatch:
    """When a daemon falls silent and when it is heard again, for ``nanoalign watch``: ``check()``
    is true once per silence (nothing heard for ``timeout_s`` since the last status), ``heard()``
    after such a silence gives how long it lasted (s). Thread-safe; the clock is injected."""

    def __init__(self, timeout_s: float, clock=time.monotonic):
        self.timeout_s, self._clock = timeout_s, clock
        self._last: float | None = None  # when the daemon was last heard (None: never)
        self.silent = False  # a silence was said and has not ended
        self._lock = threading.Lock()

    def heard(self) -> float | None:
        """The daemon was heard now: how long the silence lasted if one was said, else None."""
        with self._lock:
            now, was, last = self._clock(), self.silent, self._last
            self._last, self.silent = now, False
            return now - last if was and last is not None else None

    def check(self) -> bool:
        """True once when the daemon, heard before, has been silent for ``timeout_s``."""
        with self._lock:
            if self.silent or self._last is None or self._clock() - self._last < self.timeout_s:
                return False
            self.silent = True
            return True


# ---------------------------------------------------------------------- text for people
# What `nanoalign ctl` and `nanoalign watch` print: units on every number (nm for errors, µm
# for moves, V for voltages, px for image points), short lines, --json for scripts.


def _xy(v, fmt: str = "{:+.1f}", unit: str = "") -> str:
    if v is None:
        return "-"
    return f"({fmt.format(v[0])}, {fmt.format(v[1])})" + (f" {unit}" if unit else "")


def format_matrix(m) -> list[str]:
    """The characteristic matrix A, labelled: image px per stage µm (B = A·Z)."""
    return ["characteristic matrix A (image px per µm of stage motion; image offset = A × stage move):",
            f"    {'':10} {'stage x':>10} {'stage y':>10}",
            f"    {'image x':10} {m[0][0]:10.5f} {m[0][1]:10.5f}",
            f"    {'image y':10} {m[1][0]:10.5f} {m[1][1]:10.5f}"]


def format_result(r) -> list[str]:
    """A typed procedure result (daemon.client.Result) as lines of text."""
    from daemon.client import (
        AlignResult,
        CharacterizeResult,
        HomeResult,
        IdentifyResult,
    )

    head = f"{r.op} (request {r.request}): {'done' if r.success else 'FAILED'}"
    if r.reason and not (r.success and r.reason == "within tolerance" and isinstance(r, AlignResult)):
        head += f", {r.reason}"
    if r.pulses is not None and not (isinstance(r, HomeResult) and r.pulses == 0):  # homing sends no pulse
        head += f", {r.pulses} pulses"
    lines = [head]
    if isinstance(r, AlignResult):
        if r.iterations is not None:
            lines[0] += f", {r.iterations} measure-move iterations"
        if r.residual_nm is not None:
            lines.append(f"  residual {_xy(r.residual_nm, unit='nm')} (camera-measured, target - mark)"
                         + (f" = {_xy(r.residual_px, '{:+.3f}', 'px')}" if r.residual_px else ""))
    elif isinstance(r, IdentifyResult) and r.matrix_px_per_um:
        lines += ["  " + s for s in format_matrix(r.matrix_px_per_um)]
        extra = []
        if r.residual_rms_px is not None:
            extra.append(f"fit residual {r.residual_rms_px:.4f} px RMS")
        if r.condition_number is not None:
            extra.append(f"condition number {r.condition_number:.2f}")
        if extra:
            lines.append("  " + ", ".join(extra))
    elif isinstance(r, CharacterizeResult):
        from daemon import paper

        if r.file:
            lines.append(f"  saved {r.file}; its step models drive the controllers from now on")
        lines.append(f"  {'axis':4} {'V':>6} {'n':>5} {'mean µm':>9} {'SD µm':>7} {'stall':>6}   "
                     f"{'paper mean µm':>13} {'SD µm':>6}")
        for axis, rows in r.table.items():
            for row in rows:
                ref = paper.TABLE1.get(axis, {}).get(round(row.voltage_v, 6))
                ref_s = f"{ref[0]:+13.3f} {ref[1]:6.3f}" if ref else ""
                lines.append(f"  {axis:4} {row.voltage_v:+6.2f} {row.n:5d} {row.mean_um:+9.3f} {row.sd_um:7.3f} "
                             f"{row.stall_fraction:6.2f}   {ref_s}")
    elif isinstance(r, HomeResult) and r.counts is not None:
        lines.append(f"  at the reference mark, encoder counts {_xy(r.counts, '{:d}')}")
    return lines


def format_status(st: dict[str, Any]) -> list[str]:
    """A daemon status (raw JSON) as a short summary."""
    from daemon.client import error_nm, parse_result

    mode = st.get("mode", "?") + (f" ({st['fault']})" if st.get("fault") else "")
    lines = [f"station {st.get('station', '?')}: {mode}; stage {'up' if st.get('stage_alive') else 'GONE'}"
             f"{', homed' if st.get('homed') else ', not homed'}   [{st.get('software', '')}, tick {st.get('tick')}]"]
    if st.get("counts") is not None:
        lines.append(f"  encoder    counts {_xy(st['counts'], '{:d}')}")
    mark = st.get("mark") or {}
    t = st.get("target_px")
    if mark.get("found"):
        s = f"  mark       at {_xy(mark.get('center_px'), '{:.3f}', 'px')}"
    elif mark:
        s = f"  mark       not found ({mark.get('reason') or 'no reason given'})"
    else:
        s = "  mark       no frame yet"
    if t is not None:
        s += f"; target {_xy(t, '{:.3f}', 'px')}"
    e = error_nm(st)
    if e is not None:
        s += f"; error {_xy(e, unit='nm')}"
    lines.append(s)
    m = st.get("matrix")
    lines.append(f"  matrix     {'A = ' + str([[round(v, 5) for v in row] for row in m]) + ' px/µm' if m else 'none: run identify'}"
                 f"; step models {st.get('step_models', '?')}")
    r = parse_result(st.get("last_result"))
    if r is not None:
        lines.append("  last       " + "\n             ".join(format_result(r)))
    lat = st.get("lateness_ms") or {}
    if lat:
        lines.append(f"  loop       lateness p50 {lat.get('p50', 0):.2f} ms, p99 {lat.get('p99', 0):.2f} ms, "
                     f"{st.get('overruns', 0)} overruns")
    return lines


def format_status_line(st: dict[str, Any]) -> str:
    """A daemon status (raw JSON) in one line: mode, stage, encoder, mark, error."""
    from daemon.client import error_nm

    mode = st.get("mode", "?") + (f" ({st['fault']})" if st.get("fault") else "")
    mark = st.get("mark") or {}
    where = (f"mark {_xy(mark.get('center_px'), '{:.3f}', 'px')}" if mark.get("found")
             else f"mark not found ({mark.get('reason') or '-'})" if mark else "no frame yet")
    e = error_nm(st)
    return (f"{mode}; stage {'up' if st.get('stage_alive') else 'GONE'}; counts {_xy(st.get('counts'), '{:d}')}; "
            f"{where}" + (f"; error {_xy(e, unit='nm')}" if e is not None else ""))


def format_progress(p) -> str:
    """One line of a running procedure (daemon.client.Progress)."""
    s = f"  {p.mode:14} {p.elapsed_s:4.0f} s"
    if p.phase:
        s += f"  {p.phase}"
    if p.pulses is not None:
        s += f"  {p.pulses} pulses"
    if p.counts is not None:
        s += f"  counts {_xy(p.counts, '{:d}')}"
    if p.error_nm is not None:
        s += f"  error {_xy(p.error_nm, unit='nm')}"
    return s


class ProgressPrinter:
    """Prints progress: on a terminal one line rewritten in place, else a line each call."""

    def __init__(self, stream, tty: bool | None = None) -> None:
        self.stream = stream
        self.tty = stream.isatty() if tty is None else tty
        self._width = 0

    def __call__(self, p) -> None:
        line = format_progress(p)
        if self.tty:
            pad = max(0, self._width - len(line))
            self.stream.write("\r" + line + " " * pad)
            self._width = len(line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def end(self) -> None:
        if self.tty and self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0


def format_event(e) -> str:
    """One daemon event (daemon.client.Event)."""
    return f"[{e.level:5}] tick {e.tick}: {e.message}"
