"""The operator endpoint on a real Zenoh session (loopback): every query gets a reply."""

from __future__ import annotations

import json
import time

import pytest

from daemon.errors import NanoalignError
from daemon.io.api import OperatorEndpoint
from daemon.io.audit import AuditLog
from daemon.io.config import ZenohConfig
from daemon.io.keys import StationKeys
from daemon.io.zenoh_session import free_port, open_session

pytestmark = pytest.mark.system


class Req:
    id = 41


def test_refusals_bugs_and_acceptances_all_get_a_reply_and_an_audit_line(tmp_path) -> None:
    port = free_port()
    server = open_session(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    client = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))

    def submit(op, payload, who):
        if op == "home":
            raise NanoalignError("busy aligning: send stop first")
        if op == "identify":
            raise RuntimeError("a bug")
        return Req()

    audit = AuditLog(tmp_path / "audit.jsonl")
    ep = OperatorEndpoint(server, "s1", submit=submit, status=lambda: None, audit=audit)
    keys = StationKeys("s1")
    try:
        deadline = time.monotonic() + 10.0  # until the client has learnt of the endpoint
        while not any(r.ok is not None for r in client.liveliness().get(keys.daemon_alive, timeout=0.5)):
            assert time.monotonic() < deadline, "the endpoint's token never reached the client"
        def ask(op):
            replies = list(client.get(keys.api(op), timeout=5.0, attachment=json.dumps({"user": "carol"})))
            assert len(replies) == 1
            r = replies[0]
            return (True, json.loads(r.ok.payload.to_bytes())) if r.ok is not None else \
                (False, json.loads(r.err.payload.to_bytes()))

        assert ask("align") == (True, {"ok": True, "request": 41, "op": "align"})
        assert ask("home") == (False, {"ok": False, "error": "busy aligning: send stop first"})
        ok, body = ask("identify")
        assert not ok and body["error"] == "internal error: a bug"
    finally:
        ep.close()
        client.close()
        server.close()
    lines = [json.loads(x) for x in (tmp_path / "audit.jsonl").read_text().splitlines()]
    assert [(a["op"], a["outcome"], a["who"].get("user")) for a in lines] == [
        ("align", "accepted", "carol"), ("home", "refused", "carol"), ("identify", "refused", "carol")]
