"""The audit log: a JSON line per request, the claimed user and session id, rotation by size."""

from __future__ import annotations

import json

from daemon.io.audit import AuditLog, sender


def test_each_request_is_one_json_line_with_who_what_and_outcome(tmp_path) -> None:
    log = AuditLog(tmp_path / "a" / "audit.jsonl")
    log.record(sender(b'{"user": "alice"}', "zid1"), "align", b'{"target_px": [1, 2]}', True, {"request": 7})
    log.record(sender(b"not json", ""), "home", b"", False, {"error": "busy aligning: send stop first"})
    log.close()
    lines = [json.loads(x) for x in (tmp_path / "a" / "audit.jsonl").read_text().splitlines()]
    assert lines[0]["who"] == {"user": "alice", "zid": "zid1"} and lines[0]["outcome"] == "accepted"
    assert lines[0]["request"] == 7 and lines[0]["op"] == "align" and lines[0]["t"].endswith("Z")
    assert lines[1] == {**lines[1], "who": {}, "outcome": "refused", "reason": "busy aligning: send stop first"}


def test_the_log_rotates_and_keeps_its_backups(tmp_path) -> None:
    log = AuditLog(tmp_path / "audit.jsonl", max_bytes=10_000, backups=2)
    for i in range(500):
        log.record({"user": "bob"}, "target", b'{"target_px": [1, 2]}', True, {"request": i})
    log.close()
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["audit.jsonl", "audit.jsonl.1", "audit.jsonl.2"]
    assert all(p.stat().st_size <= 10_000 for p in tmp_path.iterdir())
    last = json.loads((tmp_path / "audit.jsonl").read_text().splitlines()[-1])
    assert last["request"] == 499
