"""Operators' and scripts' side of the daemon API: ``nanoalign ctl`` and a Python client.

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
from daemon.io.keys import StationKeys

OPS = ("status", "align", "identify", "characterize", "home", "stop", "reset", "target")


class DaemonClient:
    """Send requests to a daemon and follow its status."""

    def __init__(self, session: zenoh.Session, station: str):
        self.session = session
        self.keys = StationKeys(station)
        self.status: dict[str, Any] | None = None
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(f"{self.keys.root}/daemon/status", self._on_status)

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
        key = f"{self.keys.root}/api/{op}"
        replies = self.session.get(key, payload=payload, timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            text = reply.err.payload.to_string()
            try:
                text = json.loads(text).get("error", text)
            except (ValueError, AttributeError):
                pass
            raise NanoalignError(f"{op} refused: {text}")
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
