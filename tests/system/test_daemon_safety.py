"""Safety of a station over real processes: one controller per stage, from start."""

from __future__ import annotations

import pytest

from daemon.io.config import ZenohConfig
from daemon.io.ctl import DaemonClient
from daemon.io.processes import end_process, spawn_daemon, wait_listening
from daemon.io.zenoh_session import free_port, open_session

pytestmark = pytest.mark.system


def test_a_second_daemon_on_an_owned_stage_is_refused_at_start(stage_proc, tmp_path) -> None:
    _, sp = stage_proc
    dp = free_port()
    first = spawn_daemon(None, sp, dp, station="t1", cwd=tmp_path)
    session = ctl = None
    try:
        wait_listening(first, 60.0)  # its session listens by then
        session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{dp}",)))
        ctl = DaemonClient(session, "t1")
        ctl.wait_mode(("idle",), timeout_s=60.0)
        second = spawn_daemon(None, sp, free_port(), station="t1", cwd=tmp_path)
        try:
            assert second.wait(60.0) == 2  # a clear error, not a second controller
            assert "is owned by nanoalign-daemon-t1-" in second.output.text()
        finally:
            end_process(second)
        st = ctl.request("status")  # the first one is unharmed
        assert st["mode"] == "idle" and st["stage_alive"]
    finally:
        if ctl is not None:
            ctl.close()
        if session is not None:
            session.close()
        end_process(first)
