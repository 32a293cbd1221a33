"""The audit log: one JSON line for every operator request, accepted or refused, rotated by size.

Each line says when (UTC, ISO 8601 with ms), who (the user name the client gives, marked as
claimed, and its Zenoh session id), what (the op and a short prefix of its body) and the outcome
(accepted with the request id, or refused with the reason)::

    {"t": "2026-12-15T18:02:11.512Z", "who": {"user": "alice", "zid": "a1b2..."}, "op": "align",
     "body": "{\\"target_px\\": [400, 240]}", "outcome": "accepted", "request": 12}

Who may do what is enforced by Zenoh's access control on authenticated user names (see
``configs/zenoh/`` and docs/api.md); the application does not see those names, so the user in a
line is what the client says of itself — a record for people, not a credential.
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
        with self._lock:
            self._log.info(json.dumps(line, separators=(",", ":")))

    def close(self) -> None:
        self._log.removeHandler(self._handler)
        self._handler.close()


def sender(attachment: bytes | None, zid: str = "") -> dict[str, str]:
    """Who sent a request: the user the client claims in its attachment (``{"user": ...}``) and
    the Zenoh session id where the query says it."""
    who: dict[str, str] = {}
    if attachment:
        try:
            claimed = json.loads(attachment)
            if isinstance(claimed, dict) and isinstance(claimed.get("user"), str):
                who["user"] = claimed["user"][:64]
        except (ValueError, RecursionError):
            pass
    if zid:
        who["zid"] = zid
    return who


__all__ = ["AuditLog", "sender"]
