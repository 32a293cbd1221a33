"""Replay of a real run: stage and daemon as OS processes over Zenoh, the daemon recording; it is
killed with SIGKILL in the middle of an alignment (no RRD footer) and the recording still replays,
up to its last complete tick, with no divergence."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import numpy as np
import pytest

from daemon import paper
from daemon.control import identify_characteristic_matrix
from daemon.io.calibration import save_characteristic_matrix
from daemon.io.config import ZenohConfig
from daemon.io.ctl import DaemonClient
from daemon.io.processes import end_process, spawn_daemon, spawn_stage, wait_listening
from daemon.io.replay_record import read_recording
from daemon.io.zenoh_session import free_port, open_session
from daemon.replay import replay_recording

pytestmark = pytest.mark.system
A = np.asarray(paper.TABLE4_CASE_I)


def test_a_daemon_killed_mid_alignment_replays_up_to_its_last_tick(tmp_path: Path, verify_rrd) -> None:
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0], [5.0, 5.0]])
    save_characteristic_matrix(tmp_path / "nanoalign-matrix.json", identify_characteristic_matrix(moves, moves @ A.T),
                               {"station": "sim1"})
    (tmp_path / "daemon.toml").write_text("[recording]\nimage_every_n = 0\nflush_tick_s = 0.05\n")
    sp, dp = free_port(), free_port()
    stage = spawn_stage(None, sp, seed=2)
    daemon = spawn_daemon(tmp_path / "daemon.toml", sp, dp, cwd=tmp_path, record=tmp_path / "run.rrd")
    session = ctl = None
    try:
        wait_listening(daemon, 60.0)  # its session listens by then
        session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{dp}",)))
        ctl = DaemonClient(session, "sim1")
        ctl.wait_mode(("idle",), timeout_s=60.0)
        first = ctl.request("align", {"target_px": [401.25, 238.5]})
        st = ctl.wait_result(first["request"], 60.0)
        assert st["last_result"]["success"], st
        second = ctl.request("align", {"target_px": [320.0, 205.0]})  # ~20 µm away: a long alignment
        moving = ctl.wait_status(lambda s: s["mode"] == "aligning" and s["counts"] != st["counts"], 30.0, "motion")
        # the recorder writes about two flush ticks behind the loop: let it catch up past the request
        ctl.wait_status(lambda s: s["tick"] >= moving["tick"] + 20, 30.0, "20 ticks of the alignment")
        os.kill(daemon.pid, signal.SIGKILL)
        daemon.wait(10)
    finally:
        if ctl is not None:
            ctl.close()
        if session is not None:
            session.close()
        end_process(daemon)
        end_process(stage)
    with pytest.raises(AssertionError):
        verify_rrd(tmp_path / "run.rrd")  # no footer: the process never closed the file
    rec = read_recording(tmp_path / "run.rrd", frames=False)
    assert rec.ticks and not rec.gaps
    assert any(q["op"] == "align" and q["id"] == second["request"] for t in rec.ticks for q in t["requests"])
    report = replay_recording(rec)
    assert report.first is None and report.divergences == 0, report.lines()
    assert report.ticks == len(rec.ticks) and report.recorded_pulses > 10
    assert report.results[0]["recorded"] == report.results[0]["replayed"] and report.results[0]["replayed"]["success"]
