"""A daemon on the compiled vision kernels, end to end (the other tests' processes run vision on
numpy, see tests/conftest.py): it says which path it runs, and aligns truly within ±20 nm."""

from __future__ import annotations

import time

import numpy as np
import pytest

from daemon import paper
from daemon.control import identify_characteristic_matrix
from daemon.io.calibration import save_characteristic_matrix
from daemon.io.config import ZenohConfig
from daemon.io.ctl import DaemonClient
from daemon.io.processes import end_process, spawn_daemon
from daemon.io.stage_client import StageClient
from daemon.io.zenoh_session import free_port, open_session
from daemon.vision import _kernels

pytestmark = pytest.mark.system
A = np.asarray(paper.TABLE4_CASE_I)


@pytest.mark.skipif(not _kernels.ENABLED, reason=f"no compiled kernels here: {_kernels.WHY_NOT}")
def test_a_daemon_on_the_compiled_kernels_says_so_and_aligns(stage_proc, tmp_path) -> None:
    _, sp = stage_proc
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0], [5.0, 5.0]])
    save_characteristic_matrix(tmp_path / "nanoalign-matrix.json", identify_characteristic_matrix(moves, moves @ A.T))
    dp = free_port()
    daemon = spawn_daemon(None, sp, dp, station="t1", cwd=tmp_path, env={"NANOALIGN_NO_JIT": "0"})
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{dp}", f"tcp/127.0.0.1:{sp}")))
    ctl = DaemonClient(session, "t1")
    observer = StageClient(session, "t1", src="test-observer", subscribe_frames=False, subscribe_truth=True)
    try:
        ctl.wait_mode(("idle",), timeout_s=60.0)
        daemon.output.wait_line("vision on compiled kernels", 10.0)
        st = ctl.wait_status(lambda s: s["target_px"] is not None, 10.0, "a first frame")
        target = np.asarray(st["target_px"]) + A @ np.array([0.3, -0.2])
        st = ctl.wait_result(ctl.request("align", {"target_px": target.tolist()})["request"], 60.0)
        assert st["mode"] == "idle" and st["last_result"]["success"], (st["fault"], st["last_result"])
        truth = observer.truth_after("frame", time.time_ns(), 5.0)
        error_nm = np.linalg.solve(A, target - np.asarray(truth.mark_center_px)) * 1e3
        assert np.all(np.abs(error_nm) <= 20.0), error_nm
    finally:
        ctl.close()
        observer.close()
        session.close()
        end_process(daemon)
