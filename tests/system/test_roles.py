"""Roles over real processes, with the shipped configs/zenoh/roles files: observers read, operators
align/target/stop, engineers also home/identify/characterize/reset, and only the daemon's identity
commands the stage. A denied request gets no reply at all; the client says so."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from daemon.errors import NanoalignError
from daemon.io import messages as msg
from daemon.io.config import ZenohConfig
from daemon.io.ctl import DaemonClient
from daemon.io.keys import StationKeys
from daemon.io.processes import end_process, spawn_daemon, spawn_stage, wait_listening
from daemon.io.zenoh_session import free_port, open_session

pytestmark = pytest.mark.system
ROLES = Path(__file__).resolve().parents[2] / "configs" / "zenoh" / "roles"


def _install(tmp_path: Path) -> dict[str, Path]:
    """The shipped files, with the dictionary where this test keeps it."""
    users = tmp_path / "zenoh-users.txt"
    users.write_text((ROLES / "users.example.txt").read_text())
    out = {}
    for f in ROLES.glob("*.json5"):
        text = f.read_text().replace("/etc/nanoalign/zenoh-users.txt", str(users))
        (tmp_path / f.name).write_text(text)
        out[f.stem] = tmp_path / f.name
    return out


def _console(port: int, cfg: Path):
    return open_session(ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",), config_file=str(cfg)))


def test_each_role_may_do_what_it_is_for_and_nothing_else(tmp_path: Path) -> None:
    files = _install(tmp_path)
    (tmp_path / "sim.toml").write_text(f'[zenoh]\nconfig_file = "{files["stage"]}"\n')
    (tmp_path / "daemon.toml").write_text(f'[zenoh]\nconfig_file = "{files["daemon"]}"\n')
    sp, dp = free_port(), free_port()
    stage = spawn_stage(tmp_path / "sim.toml", sp)
    daemon = spawn_daemon(tmp_path / "daemon.toml", sp, dp, cwd=tmp_path)
    sessions = []
    try:
        wait_listening(daemon, 60.0)
        allowed = {}
        for role in ("observer", "operator", "engineer"):
            s = _console(dp, files[role])
            sessions.append(s)
            ctl = DaemonClient(s, "sim1")
            st = ctl.wait_status(lambda st: st["stage_alive"] and st["target_px"] is not None, 60.0, "the status")
            assert st["mode"] == "idle"
            allowed[role] = {}
            for op, body in (("target", {"target_px": [390.0, 250.0]}), ("home", None), ("reset", None)):
                try:
                    allowed[role][op] = ctl.request(op, body, timeout_s=2.0)["ok"]
                except NanoalignError as exc:
                    assert "no daemon answered" in str(exc) and "access denied" in str(exc)
                    allowed[role][op] = False
            ctl.wait_mode(("idle",), 30.0, after_tick=ctl.request("status")["tick"])
        assert allowed == {"observer": {"target": False, "home": False, "reset": False},
                           "operator": {"target": True, "home": False, "reset": False},
                           "engineer": {"target": True, "home": True, "reset": True}}
        # an operator who writes stage commands itself, through the daemon or to the stage: no motion
        st0 = DaemonClient(sessions[2], "sim1").request("status")
        cmd = msg.encode_command(msg.StageCommand(seq=10**15, op="jog", vx=0.8, vy=0.8, ttl_s=5.0, src="intruder"))
        direct = _console(sp, files["operator"])
        sessions.append(direct)
        for s in (sessions[1], direct):
            for _ in range(5):
                s.put(StationKeys("sim1").stage_cmd, cmd)
        ctl = DaemonClient(sessions[2], "sim1")
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:  # a second of statuses: the stage never moves
            st = ctl.wait_status(lambda s: s["tick"] > st0["tick"], 5.0, "a newer status")
            assert st["counts"] == st0["counts"], st
            st0 = st
        audit = [json.loads(x) for x in (tmp_path / "nanoalign-audit.jsonl").read_text().splitlines()]
        assert {a["op"] for a in audit if a["outcome"] == "accepted"} == {"target", "home", "reset"}
    finally:
        for s in sessions:
            s.close()
        for p in (daemon, stage):
            end_process(p)
