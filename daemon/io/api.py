"""The daemon's operator endpoint: requests in (``api/<op>`` queries), status and events out.

``OperatorEndpoint`` is the Zenoh face: one queryable on ``nanoalign/<station>/api/*``, the
status and event publishers and the daemon's liveliness token, all declared once at start. Its
query callback only hands the request to ``handle(op, payload)`` and sends the reply: it never
raises, so every request gets a reply (an unexpected error becomes an error reply).

``LocalEndpoint`` is the same port without a network, for lock-step runs, replays and tests: it
keeps the newest status and the recent events in memory.
"""

from __future__ import annotations

import collections
import json
from collections.abc import Callable
from typing import Any, Protocol

import zenoh

from daemon.io import qos
from daemon.io.keys import StationKeys
from daemon.errors import NanoalignError
from daemon.io.audit import AuditLog, sender, who_text
from daemon.io.messages import Status, client_attachment, encode_reply, encode_status

#: queue a request (op, payload, sender) -> the accepted request (its ``.id``), or raise NanoalignError
Submit = Callable[[str, bytes, str], Any]


class Endpoint(Protocol):
    """What the loop needs of its operator endpoint."""

    def publish_status(self, payload: bytes) -> None: ...

    def publish_event(self, payload: bytes) -> None: ...

    def close(self) -> None: ...


class OperatorEndpoint:
    """The daemon on a Zenoh session: each query on ``api/<op>`` is answered at once, with the
    status (``api/status``), the accepted request's id, or the reason it was refused."""

    def __init__(self, session: zenoh.Session, station: str, submit: Submit, status: Callable[[], Status],
                 refused: Callable[[], None] = lambda: None, audit: AuditLog | None = None):
        self._submit, self._status, self._refused, self._audit = submit, status, refused, audit
        keys = StationKeys(station)
        self._pub_status = session.declare_publisher(keys.daemon_status, **qos.STATUS)
        self._pub_event = session.declare_publisher(keys.daemon_event, **qos.EVENT)
        self._queryable = session.declare_queryable(keys.api("*"), self._on_query)
        self._token = session.liveliness().declare_token(keys.daemon_alive)

    def _on_query(self, query: zenoh.Query) -> None:
        op = str(query.key_expr).rsplit("/", 1)[-1]
        with query:
            payload, who = b"", sender(None)
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                who = _sender(query)
                ok, body = self._handle(op, payload, who_text(who))
            except NanoalignError as exc:
                self._refused()
                ok, body = False, encode_reply(False, error=str(exc))
            except Exception as exc:  # never leave a query without a reply
                ok, body = False, encode_reply(False, error=f"internal error: {str(exc)[:120]}")
            if ok:
                query.reply(query.key_expr, body)
            else:
                query.reply_err(body)
            if self._audit is not None and op != "status":
                try:
                    self._audit.record(who, op, payload, ok, json.loads(body))
                except Exception:  # a full disk must not cost the operator its reply
                    pass

    def _handle(self, op: str, payload: bytes, who: str) -> tuple[bool, bytes]:
        if op == "status":
            return True, encode_status(self._status())
        req = self._submit(op, payload, who)
        said = {k: v for k in ("reason", "ignored") if (v := getattr(req, k, ""))}  # a stop's
        return True, encode_reply(True, request=req.id, op=op, **said)

    def publish_status(self, payload: bytes) -> None:
        self._pub_status.put(payload)

    def publish_event(self, payload: bytes) -> None:
        self._pub_event.put(payload)

    def close(self) -> None:
        for thing in (self._token, self._queryable, self._pub_event, self._pub_status):
            try:
                thing.undeclare()
            except Exception:  # the session may already be closed
                pass
        if self._audit is not None:
            self._audit.close()


def _sender(query: zenoh.Query) -> dict[str, Any]:
    """Who sent the query: what its attachment claims (user, host, pid, session id) and the
    session id Zenoh's source info carries, when the querier set it (``nanoalign ctl`` and
    ``daemon.Station`` do; a plain ``session.get`` does not)."""
    info = query.source_info
    zid = str(info.source_id.zid) if info is not None else ""
    attachment = query.attachment.to_bytes() if query.attachment is not None else None
    return sender(attachment, zid)


def querier_identity(session: zenoh.Session) -> dict[str, Any]:
    """The ``get`` arguments by which a console says who it is: the attachment (user, host, pid,
    session id) and Zenoh's source info (this session's id), for the audit log's "who"."""
    global _query_sn
    _query_sn += 1
    zid = str(session.zid())
    try:
        info: zenoh.SourceInfo | None = zenoh.SourceInfo(session.id, _query_sn)
    except (AttributeError, TypeError, zenoh.ZError):  # an unstable part of Zenoh's API: the attachment still says it
        info = None
    return {"attachment": client_attachment(zid=zid), "source_info": info}


_query_sn = 0


class LocalEndpoint:
    """An in-process endpoint: the newest status and the last ``keep`` events, no network."""

    def __init__(self, keep: int = 1000):
        self.status: bytes | None = None
        self.events: collections.deque[bytes] = collections.deque(maxlen=keep)

    def publish_status(self, payload: bytes) -> None:
        self.status = payload

    def publish_event(self, payload: bytes) -> None:
        self.events.append(payload)

    def close(self) -> None:
        pass


__all__ = ["Endpoint", "LocalEndpoint", "OperatorEndpoint", "Submit", "querier_identity"]
