"""The audit log: one JSON line for every operator request, accepted or refused, rotated by size.

Each line says when (UTC, ISO 8601 with ms), who, what (the op and a short prefix of its body)
and the outcome (accepted with the request id, or refused with the reason; an accepted stop
with the operator's ``reason`` and what of its body it ``ignored``)::

    {"t": "2026-12-15T18:02:11.512Z", "who": {"user": "alice", "host": "console-3", "pid": 4242,
     "zid": "a1b2..."}, "op": "align", "body": "{\\"target_px\\": [400, 240]}",
     "outcome": "accepted", "request": 12}

``who`` always has the four keys, null when unknown (``sender``): ``zid`` is the querier's
Zenoh session id from the query's source info, else the one its attachment claims; ``user``,
``host`` and ``pid`` are what the client claims in its attachment. Who may do what is enforced by
Zenoh's access control on authenticated user names (see ``configs/zenoh/`` and docs/security.md);
the application does not see those names, so ``who`` is a record for people, not a credential.
"""

from __future__ import annotations

import json
import logging
import logging.handlers
import threading
import time
from pathlib import Path
from typing import Any



class AuditLog:
    """Append-only JSON lines at ``path``, rotated at ``max_bytes`` keeping ``backups`` old files."""

    _count = 0

    def __init__(self, path: str | Path, max_bytes: int = 10_000_000, backups: int = 5):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        AuditLog._count += 1
        self._log = logging.getLogger(f"nanoalign.audit.{AuditLog._count}")
        self._log.propagate = False
        self._log.setLevel(logging.INFO)
        self._handler = logging.handlers.RotatingFileHandler(self.path, maxBytes=max_bytes, backupCount=backups,
                                                             encoding="utf-8")
        self._handler.setFormatter(logging.Formatter("%(message)s"))
        self._log.addHandler(self._handler)
        self._lock = threading.Lock()

    def record(self, who: dict[str, str], op: str, body: bytes, ok: bool, reply: dict[str, Any]) -> None:
        t = time.time()
        line = {"t": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t * 1000) % 1000:03d}Z",
                "who": who, "op": op[:40],
                "body": body[:200].decode("utf-8", "replace") if body else "",
                "outcome": "accepted" if ok else "refused"}
        if ok and "request" in reply:
            line["request"] = reply["request"]
        if not ok:
            line["reason"] = str(reply.get("error", ""))[:300]
        for key in ("reason", "ignored") if ok else ():  # an accepted stop's reason, what it ignored
            if reply.get(key):
                line[key] = str(reply[key])[:300]
        with self._lock:
            self._log.info(json.dumps(line, separators=(",", ":")))

    def close(self) -> None:
        self._log.removeHandler(self._handler)
        self._handler.close()


def sender(attachment: bytes | None, zid: str = "") -> dict[str, Any]:
    """Who sent a request: ``{"user", "host", "pid", "zid"}``, each null when nobody said.
    ``user``, ``host`` and ``pid`` are what the client claims in its attachment
    (``daemon.io.messages.client_attachment``); ``zid`` is the querier's Zenoh session id from
    the query's source info (``zid``, given by Zenoh when the querier set it), else the one the
    attachment claims."""
    who: dict[str, Any] = {"user": None, "host": None, "pid": None, "zid": None}
    claimed: Any = None
    if attachment:
        try:
            claimed = json.loads(attachment)
        except (ValueError, RecursionError):
            claimed = None
    if isinstance(claimed, dict):
        for key in ("user", "host", "zid"):
            if isinstance(claimed.get(key), str) and claimed[key]:
                who[key] = claimed[key][:64]
        pid = claimed.get("pid")
        if isinstance(pid, int) and not isinstance(pid, bool) and 0 < pid < 2**32:
            who["pid"] = pid
    if zid:
        who["zid"] = zid[:64]
    return who


def who_text(who: dict[str, Any]) -> str:
    """``user@host pid N (zid Z)``, what of it is known: the request's sender in the recording."""
    user, host = who.get("user") or "", who.get("host") or ""
    parts = [f"{user}@{host}" if user and host else user or host]
    if who.get("pid") is not None:
        parts.append(f"pid {who['pid']}")
    if who.get("zid"):
        parts.append(f"zid {who['zid']}")
    return " ".join(p for p in parts if p)[:200]


__all__ = ["AuditLog", "sender", "who_text"]
