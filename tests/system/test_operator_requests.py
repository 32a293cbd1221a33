"""What an operator or a script sees of requests, from outside the daemon: a real stage and
daemon process on free loopback ports, plain Zenoh sessions and the `nanoalign` command line.

A stop acts whatever its body; refusals arrive on Zenoh's error-reply channel and
`ctl --json` prints them; the audit log names the querier's session, console and process;
`nanoalign watch` says when the daemon is lost and when it is back. The watch test ends the
module's daemon and starts it again, so it runs last.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from daemon import paper
from daemon.control import identify_characteristic_matrix
from daemon.errors import RequestRefused
from daemon.io.calibration import save_characteristic_matrix
from daemon.io.config import ZenohConfig
from daemon.io.ctl import DaemonClient
from daemon.io.keys import StationKeys
from daemon.io.processes import OutputDrain, end_process, spawn_daemon, spawn_stage, wait_listening
from daemon.io.zenoh_session import free_port, open_session

pytestmark = pytest.mark.system
STATION = "fleet-op1"
DOCS = Path(__file__).resolve().parents[2] / "docs"
FAR = ([600.0, 320.0], [180.0, 170.0])  # alignments long enough to be stopped mid-way


@dataclass
class Op:
    ctl: DaemonClient
    session: object
    endpoint: str
    stage_port: int
    port: int
    workdir: Path
    daemon: subprocess.Popen

    def spawn_daemon(self) -> None:
        self.daemon = spawn_daemon(None, self.stage_port, self.port, station=STATION, cwd=self.workdir)

    def audit(self) -> list[dict]:
        path = self.workdir / "nanoalign-audit.jsonl"
        return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


@pytest.fixture(scope="module")
def op(tmp_path_factory) -> Iterator[Op]:
    work = tmp_path_factory.mktemp("operator-requests")
    a = np.asarray(paper.TABLE4_CASE_I)
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0], [5.0, 5.0]])
    save_characteristic_matrix(work / "nanoalign-matrix.json", identify_characteristic_matrix(moves, moves @ a.T))
    sp, dp = free_port(), free_port()
    stage = spawn_stage(None, sp, station=STATION, seed=4)
    o = Op(None, None, f"tcp/127.0.0.1:{dp}", sp, dp, work, None)  # type: ignore[arg-type]
    o.spawn_daemon()
    session = None
    try:
        wait_listening(o.daemon, 60.0)  # its session listens by then
        session = open_session(ZenohConfig(connect=(o.endpoint,)))
        o.session, o.ctl = session, DaemonClient(session, STATION)
        o.ctl.wait_status(lambda s: s["mode"] == "idle" and s["target_px"] is not None, 60.0, "an idle daemon")
        yield o
    finally:
        if o.ctl is not None:
            o.ctl.close()
        if session is not None:
            session.close()
        for p in (o.daemon, stage):
            end_process(p)


def _raw(session, op: str, payload: bytes | None) -> tuple[str, dict]:
    """One query as a plain Zenoh client sends it (no attachment, no source info)."""
    replies = list(session.get(StationKeys(STATION).api(op), payload=payload, timeout=5.0))
    assert len(replies) == 1, replies
    r = replies[0]
    return ("ok", json.loads(r.ok.payload.to_bytes())) if r.ok is not None else \
        ("err", json.loads(r.err.payload.to_bytes()))


def nanoalign(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "daemon.cli", *args], capture_output=True, text=True,
                          timeout=timeout_s, check=False)


def test_a_stop_stops_an_alignment_whatever_its_body(op: Op) -> None:
    bodies = [(b'{"reason": "E-stop"}', "E-stop", ""), (b'{"x": 1}', "", 'unknown field "x"'),
              (b"null", "", ""), (b"not json", "", "not a JSON object")]
    for k, (body, reason, ignored) in enumerate(bodies):
        st = op.ctl.request("status")
        rid = op.ctl.request("align", {"target_px": FAR[k % 2]})["request"]
        op.ctl.wait_status(lambda s, t0=st["tick"]: s["mode"] == "aligning" and s["tick"] > t0
                           and (s["progress"] or {}).get("pulses", 0) >= 1, 20.0, "an alignment under way")
        channel, reply = _raw(op.session, "stop", body)
        assert channel == "ok" and reply["ok"] is True and reply["op"] == "stop", (body, reply)
        assert reply.get("reason", "") == reason and ignored in reply.get("ignored", ""), (body, reply)
        if not ignored:
            assert "ignored" not in reply
        st = op.ctl.wait_result(rid, 10.0)
        assert st["mode"] == "idle"
        assert st["last_result"]["reason"] == "stopped by the operator" + (f": {reason}" if reason else "")
        # a failed align has the keys of a successful one
        assert {"pulses", "iterations", "residual_nm", "residual_px"} <= set(st["last_result"])
    stops = [a for a in op.audit() if a["op"] == "stop"]
    assert [(a["outcome"], a.get("reason"), "ignored" in a) for a in stops[-4:]] == [
        ("accepted", "E-stop", False), ("accepted", None, True), ("accepted", None, False), ("accepted", None, True)]


def test_the_audit_log_names_the_querier_session_console_and_process(op: Op) -> None:
    op.ctl.request("target", {"target_px": [383.5, 246.5]})
    with pytest.raises(RequestRefused) as refused:
        op.ctl.request("align", {"target_px": [True, False]})
    assert refused.value.reply == {"ok": False, "error": refused.value.reply["error"]}
    assert "[true, false]" in refused.value.reply["error"]  # quoted as JSON, not Python
    _raw(op.session, "target", b'{"target_px": [383.5, 246.5]}')  # a plain client: nothing said
    out = nanoalign("ctl", "reset", "--station", STATION, "--connect", op.endpoint)
    assert out.returncode == 0, out.stderr
    lines = op.audit()
    mine = [a for a in lines if a["who"]["pid"] == os.getpid()]
    assert [a["op"] for a in mine[-2:]] == ["target", "align"] and mine[-1]["outcome"] == "refused"
    # the session id travels as Zenoh's source info of the query, across processes
    assert all(a["who"]["zid"] == str(op.session.zid()) and a["who"]["user"] and a["who"]["host"] for a in mine[-2:])
    plain = [a for a in lines if a["op"] == "target" and a["who"]["pid"] is None][-1]
    assert plain["who"] == {"user": None, "host": None, "pid": None, "zid": None}
    ctl = [a for a in lines if a["op"] == "reset"][-1]  # `nanoalign ctl`: its own process and session
    assert ctl["who"]["pid"] not in (None, os.getpid()) and ctl["who"]["zid"] not in (None, str(op.session.zid()))
    assert ctl["who"]["user"] and ctl["outcome"] == "accepted"


def test_ctl_stop_gives_its_reason(op: Op) -> None:
    out = nanoalign("ctl", "stop", "--reason", "end of shift", "--station", STATION, "--connect", op.endpoint)
    assert out.returncode == 0, out.stderr
    assert "stopped: 0 V (end of shift)" in out.stdout
    line = [a for a in op.audit() if a["op"] == "stop"][-1]
    assert (line["outcome"], line["reason"], line["body"]) == ("accepted", "end of shift", '{"reason": "end of shift"}')


def test_ctl_json_prints_a_refusal_on_stdout(op: Op) -> None:
    out = nanoalign("ctl", "align", "--json", "--target", "5000", "10", "--station", STATION, "--connect", op.endpoint)
    assert out.returncode == 2
    reply = json.loads(out.stdout)
    assert reply["ok"] is False and "outside the 768x494 image" in reply["error"]
    assert "align refused" in out.stderr


def test_the_documented_two_channel_client_runs(op: Op, tmp_path: Path) -> None:
    text = (DOCS / "api.md").read_text()
    m = re.search(r"<!-- example: replies -->\s*```python\n(.*?)```", text, re.DOTALL)
    assert m, "docs/api.md has no example reading both reply channels"
    code = m.group(1).replace("tcp/127.0.0.1:7448", op.endpoint).replace('"sim1"', f'"{STATION}"')
    script = tmp_path / "replies.py"
    script.write_text(code)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "mode: idle" in out.stdout and "refused: target_px = [5000.0, 10.0]: outside" in out.stdout


def test_watch_says_once_that_the_daemon_is_lost_and_then_that_it_is_back(op: Op, tmp_path: Path) -> None:
    # Zenoh retries a lost endpoint every 1 s, backing off to 4 s: retry faster here, so that the
    # test waits for the daemon's start rather than for the back-off
    retry = tmp_path / "retry.json5"
    retry.write_text('{connect: {retry: {period_init_ms: 100, period_max_ms: 300, period_increase_factor: 1.5}}}')
    watch = subprocess.Popen([sys.executable, "-m", "daemon.cli", "watch", "--station", STATION, "--connect",
                              op.endpoint, "--zenoh-config", str(retry), "--timeout", "1", "--every", "0.5"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = OutputDrain(watch.stdout)
    try:
        out.wait_line("idle; stage up", 30.0)
        os.kill(op.daemon.pid, signal.SIGTERM)
        assert op.daemon.wait(20) == 0
        lost = out.wait_line("no daemon on station", 20.0)
        assert STATION in lost and "still watching" in lost
        op.spawn_daemon()
        back = out.wait_line("is back", 60.0)
        assert re.search(r"is back \(silent for \d+ s\)", back)
        assert watch.poll() is None  # still watching
    finally:
        code = end_process(watch)
        out.join()
    text = out.text()
    assert code == 0
    assert text.count("no daemon on station") == 1  # said once for the silence, not once a second
