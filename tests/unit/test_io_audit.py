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
    assert lines[0]["who"] == {"user": "alice", "host": None, "pid": None, "zid": "zid1"}
    assert lines[0]["outcome"] == "accepted"
    assert lines[0]["request"] == 7 and lines[0]["op"] == "align" and lines[0]["t"].endswith("Z")
    nobody = {"user": None, "host": None, "pid": None, "zid": None}  # the same keys, null: nobody said
    assert lines[1] == {**lines[1], "who": nobody, "outcome": "refused", "reason": "busy aligning: send stop first"}


def test_who_is_what_the_console_says_and_the_session_zenoh_names() -> None:
    import os

    from daemon.io.audit import who_text
    from daemon.io.messages import client_attachment

    who = sender(client_attachment("carol", zid="c1a1m"), "")
    assert who["user"] == "carol" and who["pid"] == os.getpid() and who["host"] and who["zid"] == "c1a1m"
    assert sender(client_attachment("carol", zid="c1a1m"), "50urce")["zid"] == "50urce"  # Zenoh's source info wins
    assert sender(b'{"user": 7, "pid": true, "host": ""}', "")["user"] is None
    assert sender(b'{"pid": 99999999999}', "")["pid"] is None
    assert who_text(who).startswith("carol@") and f"pid {os.getpid()}" in who_text(who)


def test_an_accepted_stop_keeps_its_reason_and_what_it_ignored(tmp_path) -> None:
    log = AuditLog(tmp_path / "audit.jsonl")
    log.record(sender(None), "stop", b'{"reason": "E-stop", "x": 1}', True,
               {"ok": True, "request": 3, "op": "stop", "reason": "E-stop", "ignored": 'unknown field "x"'})
    log.close()
    line = json.loads((tmp_path / "audit.jsonl").read_text())
    assert (line["outcome"], line["request"], line["reason"], line["ignored"]) == (
        "accepted", 3, "E-stop", 'unknown field "x"')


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
