"""The daemon, the stage process and an operator in three OS processes over Zenoh on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import textwrap
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from daemon import paper
from daemon.control import identify_characteristic_matrix
from daemon.io.processes import end_process, spawn_daemon, spawn_stage, wait_listening
from daemon.errors import NanoalignError
from daemon.io.calibration import save_characteristic_matrix
from daemon.io.config import ZenohConfig
from daemon.io.ctl import DaemonClient
from daemon.io.keys import StationKeys
from daemon.io.stage_client import StageClient
from daemon.io.zenoh_session import free_port, open_session

pytestmark = pytest.mark.system
A = np.asarray(paper.TABLE4_CASE_I)
CENTRE = (383.5, 246.5)


@dataclass
class Station:
    ctl: DaemonClient
    observer: StageClient
    daemon: object
    stage: object
    workdir: Path
    stage_port: int = 0
    spawned: list = field(default_factory=list)  # processes a test started: ended with the station


def _write_matrix(path: Path) -> None:
    # an identification from exact moves of the simulator's own matrix: a good calibration file
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0], [5.0, 5.0]])
    save_characteristic_matrix(path, identify_characteristic_matrix(moves, moves @ A.T))


@contextmanager
def _open_station(workdir: Path, opts: dict) -> Iterator[Station]:
    """A stage and a daemon process on free loopback ports, in ``workdir``, idle (and with a first
    frame unless ``wait_frame`` is false); ended when the block ends."""
    stage_cfg = workdir / "sim.toml"
    stage_cfg.write_text(textwrap.dedent(opts.get("stage_toml", "")))
    daemon_cfg = workdir / "daemon.toml"
    daemon_cfg.write_text(textwrap.dedent(opts.get("daemon_toml", "")))
    if opts.get("matrix", True):
        _write_matrix(workdir / "nanoalign-matrix.json")
    sp, dp = free_port(), free_port()
    stage = spawn_stage(stage_cfg, sp, seed=opts.get("seed", 1))
    daemon = spawn_daemon(daemon_cfg, sp, dp, cwd=workdir,
                          record=workdir / "run.rrd" if opts.get("record") else None)
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{dp}", f"tcp/127.0.0.1:{sp}")))
    ctl = DaemonClient(session, "sim1")
    observer = StageClient(session, "sim1", src="test-observer", subscribe_frames=False, subscribe_truth=True)
    try:
        ctl.wait_mode(("idle",), timeout_s=60.0)
        observer.wait_alive(30.0)
        if opts.get("wait_frame", True):
            ctl.wait_status(lambda s: s["target_px"] is not None, 30.0, "a first frame")
        st = Station(ctl, observer, daemon, stage, workdir, sp)
        yield st
    finally:
        ctl.close()
        observer.close()
        session.close()
        for p in (daemon, stage, *(st.spawned if "st" in locals() else ())):
            end_process(p)


@pytest.fixture()
def station(tmp_path: Path, request) -> Iterator[Station]:
    """A station of the test's own (``request.param``: its configs): for tests that fault, kill,
    restart or re-calibrate it."""
    with _open_station(tmp_path, getattr(request, "param", {})) as st:
        yield st


@pytest.fixture(scope="class")
def _class_station(tmp_path_factory) -> Iterator[Station]:
    with _open_station(tmp_path_factory.mktemp("shared-station"), {}) as st:
        yield st


@pytest.fixture()
def shared_station(_class_station: Station) -> Station:
    """The default station of a class whose tests leave it idle and calibrated: each test starts
    from the same known state (idle, no fault, both processes up, target the frame's centre)."""
    st = _class_station
    ctl = st.ctl
    for p in (st.daemon, st.stage):
        assert p.poll() is None, p.output.text()[-2000:]
    status = ctl.request("status")
    assert status["mode"] == "idle" and not status["fault"] and status["matrix"] is not None, status
    if status["target_px"] != list(CENTRE):
        ctl.request("target", {"target_px": list(CENTRE)})
    ctl.wait_status(lambda s: s["mode"] == "idle" and s["stage_alive"] and s["target_px"] == list(CENTRE), 10.0,
                    "the shared station idle at its default target")
    return st


def _true_error_nm(observer: StageClient, target_px) -> np.ndarray:
    # a frame exposed after the result: the first truth to arrive may be older than it
    t = observer.truth_after("frame", time.time_ns(), 5.0)
    return np.linalg.solve(A, np.asarray(target_px) - np.asarray(t.mark_center_px)) * 1e3


class TestOnTheSharedStation:
    """Requests that leave the station idle and calibrated: one station for them all, ended when
    the last of them is done (each starts from the same known state: see ``shared_station``)."""

    def test_align_to_targets_truly_within_20_nm(self, shared_station: Station) -> None:
        station = shared_station
        ctl = station.ctl
        st = ctl.request("status")
        assert st["mode"] == "idle" and st["matrix"] is not None and st["target_px"] == list(CENTRE)
        for target in ((400.25, 240.5), (371.0, 255.75)):
            req = ctl.request("align", {"target_px": list(target)})
            st = ctl.wait_result(req["request"], 60.0)
            assert st["mode"] == "idle", st["fault"]
            r = st["last_result"]
            assert r["op"] == "align" and r["success"] and r["pulses"] > 0
            assert np.all(np.abs(r["residual_nm"]) <= 20.0)
            assert np.all(np.abs(_true_error_nm(station.observer, target)) <= 20.0)

    @pytest.mark.parametrize(
        ("op", "body", "message"),
        # every malformed case is checked on the pure parser (tests/unit/test_loop_requests.py);
        # here: the error travels back over Zenoh, and state-dependent refusals
        [
            ("align", b'{"target_px": [NaN, 3.0]}', "target_px"),
            ("align", b'{"target_px": [5000.0, 10.0]}', "outside the 768x494 image"),
            ("fly", b"", "unknown request"),
        ],
    )
    def test_bad_requests_get_a_clear_error_and_change_nothing(self, shared_station: Station, op, body, message) -> None:
        ctl = shared_station.ctl
        before = ctl.request("status")
        replies = list(ctl.session.get(StationKeys("sim1").api(op), payload=body, timeout=5.0))
        assert len(replies) == 1 and replies[0].err is not None
        assert message in json.loads(replies[0].err.payload.to_bytes())["error"]
        after = ctl.request("status")
        assert after["mode"] == "idle" and after["target_px"] == before["target_px"]
        assert after["counts"] == before["counts"]


@pytest.mark.parametrize("station", [{"matrix": False}], indirect=True)
def test_identify_then_align(station: Station) -> None:
    ctl = station.ctl
    with pytest.raises(NanoalignError, match="no characteristic matrix"):
        ctl.request("align")
    st = ctl.request("status")
    req = ctl.request("identify")
    st = ctl.wait_result(req["request"], 120.0)
    assert st["mode"] == "idle", st["fault"]
    m = np.asarray(st["matrix"])
    assert np.max(np.abs(m - A)) / np.abs(A).max() < 1e-3  # within 0.1 % of the true matrix
    saved = json.loads((station.workdir / "nanoalign-matrix.json").read_text())
    assert saved["kind"] == "characteristic_matrix"
    req = ctl.request("align", {"target_px": [390.0, 250.0]})
    st = ctl.wait_result(req["request"], 60.0)
    assert st["mode"] == "idle" and st["last_result"]["success"], (st["fault"], st["last_result"])


def test_stage_killed_mid_alignment_faults_and_says_so(station: Station) -> None:
    ctl = station.ctl
    st = ctl.request("status")
    ctl.request("align", {"target_px": [700.0, 400.0]})  # a long move: still aligning when killed
    ctl.wait_mode(("aligning",), 10.0, after_tick=st["tick"])
    os.kill(station.stage.pid, signal.SIGKILL)
    st = ctl.wait_mode(("fault",), 10.0)
    assert "stage gone" in st["fault"]
    gone = ctl.wait_status(lambda s: not s["stage_alive"], 10.0, "the stage gone in the status")
    assert gone["counts"] is None and gone["homed"] is False  # not the dead process's last counts
    with pytest.raises(NanoalignError, match="in fault"):
        ctl.request("align")
    ctl.request("reset")
    assert ctl.wait_mode(("idle",), 10.0)["mode"] == "idle"
    # a new stage process on the same port: free (it knows no key), the daemon claims it again
    station.spawned.append(spawn_stage(station.workdir / "sim.toml", station.stage_port, seed=2))
    # at once: the daemon may still hold the dead process's last state and frame when the new token appears
    ctl.wait_status(lambda s: s["stage_alive"] and s["counts"] is not None, 60.0, "the new stage")
    st = ctl.wait_result(ctl.request("align", {"target_px": [390.0, 250.0]})["request"], 60.0)
    assert st["mode"] == "idle" and st["last_result"]["success"], (st["fault"], st["last_result"])


@pytest.mark.parametrize("station", [{"stage_toml": "[stage]\nstart_um = [300.0, 0.0]\n"}], indirect=True)
def test_mark_out_of_view_faults(station: Station) -> None:
    ctl = station.ctl
    st = ctl.request("status")
    ctl.request("align")
    st = ctl.wait_mode(("fault",), 20.0, after_tick=st["tick"])
    assert "mark not found" in st["fault"]
    station.observer.wait_event("stopped", 5.0)  # the daemon commanded 0 V


@pytest.mark.parametrize("station", [{"stage_toml": "[camera]\nframe_rate_hz = 0.5\n", "wait_frame": False}],
                         indirect=True)
def test_camera_frames_lost_faults(station: Station) -> None:
    ctl = station.ctl
    st = ctl.wait_status(lambda s: s["target_px"] is not None, 30.0, "a first frame")
    ctl.request("align")
    st = ctl.wait_mode(("fault",), 20.0, after_tick=st["tick"])
    assert "camera frames lost" in st["fault"]


@pytest.mark.parametrize("station", [{"record": True}], indirect=True)
def test_sigterm_stops_the_daemon_cleanly_and_keeps_every_tick(station: Station, verify_rrd) -> None:
    from rerun.chunk import RrdReader

    ctl = station.ctl
    st = ctl.request("status")
    ctl.request("align", {"target_px": [420.0, 230.0]})
    st = ctl.wait_mode(("aligning",), 10.0, after_tick=st["tick"])
    d = station.daemon
    os.kill(d.pid, signal.SIGTERM)  # in the middle of an alignment
    assert d.wait(timeout=20) == 0
    d.output.join()
    assert "stage commanded to 0 V" in d.output.text()
    station.observer.wait_event("stopped", 5.0)
    path = station.workdir / "run.rrd"
    verify_rrd(path)  # complete, footer included
    ticks = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path.lstrip("/") == "loop/lateness_ms":
            ticks += chunk.to_record_batch().to_pydict()["tick"]
    # every tick from the first to the last, none lost, at least up to the one we saw aligning
    assert sorted(ticks) == list(range(1, max(ticks) + 1)) and max(ticks) >= st["tick"]


def test_daemon_tells_systemd_it_is_ready_and_alive(tmp_path: Path) -> None:
    import socket

    sock_path = str(tmp_path / "notify.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind(sock_path)
        srv.settimeout(30.0)
        sp, dp = free_port(), free_port()
        stage = spawn_stage(None, sp)
        (tmp_path / "daemon.toml").write_text("")
        daemon = spawn_daemon(tmp_path / "daemon.toml", sp, dp, cwd=tmp_path,
                              env={"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "200000"})
        try:
            got = [srv.recv(1024) for _ in range(3)]
            assert got[0].startswith(b"READY=1") and got[1:] == [b"WATCHDOG=1", b"WATCHDOG=1"]
            os.kill(daemon.pid, signal.SIGTERM)
            while (msg := srv.recv(1024)) == b"WATCHDOG=1":
                pass
            assert msg == b"STOPPING=1"
            assert daemon.wait(timeout=20) == 0
        finally:
            for p in (daemon, stage):
                end_process(p)


STALLING_STAGE = """
[stage.x]
stall_probability = 1.0
stall_falloff_v = 1000.0
[stage.y]
stall_probability = 1.0
stall_falloff_v = 1000.0
"""


@pytest.mark.parametrize("station", [{"stage_toml": STALLING_STAGE, "daemon_toml": "[faults]\nstall_pulses = 6\n"}],
                         indirect=True)
def test_stalled_motors_fault(station: Station) -> None:
    ctl = station.ctl
    st = ctl.request("status")
    ctl.request("align", {"target_px": [400.0, 250.0]})
    st = ctl.wait_mode(("fault",), 30.0, after_tick=st["tick"])
    assert "stall: 6 pulses without motion" in st["fault"]
    station.observer.wait_event("stopped", 5.0)


def test_characterize_over_zenoh_then_align_with_the_measured_steps(station: Station) -> None:
    from daemon.io.calibration import load_characterization

    ctl = station.ctl
    with pytest.raises(NanoalignError, match="repetitions"):
        ctl.request("characterize", {"repetitions": 1})
    st = ctl.request("status")
    req = ctl.request("characterize", {"repetitions": 12})
    st = ctl.wait_result(req["request"], 60.0)
    assert st["mode"] == "idle", st["fault"]
    r = st["last_result"]
    assert r["op"] == "characterize" and r["success"] and r["pulses"] >= 2 * 8 * 12
    result = load_characterization(station.workdir / "nanoalign-characterization.json")
    for axis in ("x", "y"):
        for row in result.stats[axis]:
            mean, sd = paper.TABLE1[axis][round(row.voltage, 6)]
            assert row.n == 12
            assert abs(row.mean_um - mean) < 6 * sd / np.sqrt(12) + 0.02  # loose: 12 pulses a row
    req = ctl.request("align", {"target_px": [395.0, 240.0]})
    st = ctl.wait_result(req["request"], 60.0)
    assert st["mode"] == "idle" and st["last_result"]["success"], (st["fault"], st["last_result"])


def test_station_with_password_authentication(tmp_path: Path) -> None:
    from daemon.errors import ConfigError

    users = tmp_path / "users.txt"
    users.write_text("stage:s3cret\ndaemon:d3mon\noperator:op-pw\n")
    for who, pw in (("stage", "s3cret"), ("daemon", "d3mon"), ("operator", "op-pw"), ("intruder", "guess")):
        (tmp_path / f"{who}.json5").write_text(json.dumps(
            {"transport": {"auth": {"usrpwd": {"user": who, "password": pw, "dictionary_file": str(users)}}}}))
    (tmp_path / "sim.toml").write_text(f'[zenoh]\nconfig_file = "{tmp_path / "stage.json5"}"\n')
    (tmp_path / "daemon.toml").write_text(f'[zenoh]\nconfig_file = "{tmp_path / "daemon.json5"}"\n')
    sp, dp = free_port(), free_port()
    stage = spawn_stage(tmp_path / "sim.toml", sp)
    daemon = spawn_daemon(tmp_path / "daemon.toml", sp, dp, cwd=tmp_path)
    try:
        wait_listening(daemon, 60.0)  # its session listens by then
        session = open_session(ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{dp}",),
                                           config_file=str(tmp_path / "operator.json5")))
        ctl = DaemonClient(session, "sim1")
        try:
            st = ctl.wait_status(lambda s: s["stage_alive"] and s["target_px"] is not None, 60.0,
                                 "the daemon to see the stage")
            assert st["mode"] == "idle"
        finally:
            ctl.close()
            session.close()
        for bad in (tmp_path / "intruder.json5", None):
            with pytest.raises(ConfigError, match="cannot open a Zenoh session"):
                open_session(ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{dp}",),
                                         config_file=str(bad) if bad else ""))
    finally:
        for p in (daemon, stage):
            end_process(p)


def test_corrupt_calibration_file_refused_at_start(tmp_path: Path) -> None:
    (tmp_path / "nanoalign-matrix.json").write_text('{"version": 1, "kind": "characteristic_matrix"')  # truncated
    (tmp_path / "daemon.toml").write_text("")
    sp, dp = free_port(), free_port()
    daemon = spawn_daemon(tmp_path / "daemon.toml", sp, dp, cwd=tmp_path)
    try:
        assert daemon.wait(timeout=60) == 2
        daemon.output.join()
        out = daemon.output.text()
        assert "nanoalign-matrix.json" in out and "error" in out
    finally:
        end_process(daemon)


def test_operators_reach_the_daemon_over_mutual_tls(tmp_path: Path) -> None:
    from daemon.errors import ConfigError
    from tls_certs import make_certificates

    make_certificates(tmp_path)
    tls = {"root_ca_certificate": str(tmp_path / "ca.pem"), "enable_mtls": True}
    (tmp_path / "daemon.json5").write_text(json.dumps({"transport": {"link": {"tls": {
        **tls, "listen_certificate": str(tmp_path / "server.pem"), "listen_private_key": str(tmp_path / "server.key")}}}}))
    (tmp_path / "operator.json5").write_text(json.dumps({"transport": {"link": {"tls": {
        **tls, "connect_certificate": str(tmp_path / "client.pem"), "connect_private_key": str(tmp_path / "client.key")}}}}))
    (tmp_path / "daemon.toml").write_text(f'[zenoh]\nconfig_file = "{tmp_path / "daemon.json5"}"\n')
    sp, dp = free_port(), free_port()
    stage = spawn_stage(None, sp)
    # the daemon keeps plain TCP to its stage and listens for operators on TLS only
    daemon = spawn_daemon(tmp_path / "daemon.toml", sp, dp, cwd=tmp_path, listen_scheme="tls")
    try:
        wait_listening(daemon, 60.0)
        session = open_session(ZenohConfig(mode="client", connect=(f"tls/127.0.0.1:{dp}",),
                                           config_file=str(tmp_path / "operator.json5")))
        ctl = DaemonClient(session, "sim1")
        try:
            st = ctl.wait_status(lambda s: s["stage_alive"], 60.0, "the daemon to see the stage")
            assert st["mode"] == "idle"
        finally:
            ctl.close()
            session.close()
        # without a client certificate (mutual TLS), or over plain TCP: refused at open
        (tmp_path / "anon.json5").write_text(json.dumps({"transport": {"link": {"tls": {
            "root_ca_certificate": str(tmp_path / "ca.pem")}}}}))
        for endpoint, cfg in ((f"tls/127.0.0.1:{dp}", tmp_path / "anon.json5"), (f"tcp/127.0.0.1:{dp}", None)):
            with pytest.raises(ConfigError, match="cannot open a Zenoh session"):
                open_session(ZenohConfig(mode="client", connect=(endpoint,), config_file=str(cfg) if cfg else ""))
    finally:
        for p in (daemon, stage):
            end_process(p)
