"""The OpenCV camera driver behind the stage server: a video file and an image folder written here,
frames lost and back, and vision finding the mark where it was rendered."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from daemon.io.config import ZenohConfig
from daemon.io.processes import end_process, spawn_stage, wait_listening
from daemon.io.stage_client import StageClient
from daemon.io.zenoh_session import free_port, open_session
from daemon.sim.camera import Camera, CameraConfig
from daemon.vision import find_fiducial

pytestmark = pytest.mark.system

CENTER_PX = (400.25, 240.75)


def render(n: int, center_px=CENTER_PX) -> list[np.ndarray]:
    cam = Camera(CameraConfig(), seed=1)
    return [cam.render(center_px)[0] for _ in range(n)]


def write_video(path: Path, frames: list[np.ndarray]) -> Path:
    h, w = frames[0].shape
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (w, h), False)  # lossless
    assert out.isOpened()
    for f in frames:
        out.write(f)
    out.release()
    return path


def write_folder(path: Path, frames: list[np.ndarray]) -> Path:
    path.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(path / f"frame_{i:04d}.png"), f)
    return path


def station_toml(tmp_path: Path, source: Path, extra: str = "") -> Path:
    p = tmp_path / "station.toml"
    p.write_text(f'station = "cam1"\n[motion]\ndriver = "sim"\n[camera]\ndriver = "opencv"\n'
                 f'[camera.opencv]\nsource = "{source}"\nframe_rate_hz = 30.0\nreconnect_s = 0.2\n{extra}')
    return p


@pytest.fixture()
def opencv_stage(request, tmp_path):
    """A stage process (sim motion, opencv camera on ``request.param``: "video" or "folder")."""
    frames = render(6)
    source = (write_video(tmp_path / "mark.avi", frames) if request.param == "video"
              else write_folder(tmp_path / "frames", frames))
    port = free_port()
    proc = spawn_stage(station_toml(tmp_path, source), port, station="cam1")
    session = client = None
    try:
        wait_listening(proc, 30.0)  # listening: the client connects at once
        session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
        client = StageClient(session, "cam1")
        client.wait_alive(timeout_s=30.0)
        yield client, source
    finally:
        if client is not None:
            client.close()
        if session is not None:
            session.close()
        end_process(proc)


@pytest.mark.parametrize("opencv_stage", ["video", "folder"], indirect=True)
def test_frames_from_a_file_or_folder_show_the_mark_where_it_was_rendered(opencv_stage) -> None:
    client, source = opencv_stage
    info = client.query_info()
    assert info["kind"] == "hardware" and info["camera"]["width"] == 768 and info["camera"]["height"] == 494
    assert info["camera_driver"]["source_kind"] == ("file" if source.suffix == ".avi" else "folder")
    f0 = client.wait_frame(0, timeout_s=10.0)
    frames = [client.wait_frame(f0.seq + i, timeout_s=5.0) for i in range(8)]  # past the end: it loops
    for f in frames:
        assert f.image.shape == (494, 768) and f.image.dtype == np.uint8
    assert frames[-1].stamp_ns > frames[0].stamp_ns
    r = find_fiducial(frames[-1].image)
    assert r.found and r.center_px == pytest.approx(CENTER_PX, abs=0.05)
    # simulated motion behind a real camera: commands still run
    assert client.wait_done(client.pulse(0.5, 0.0), timeout_s=5.0).pulses == 1


@pytest.mark.parametrize("opencv_stage", ["folder"], indirect=True)
def test_frames_lost_then_back_when_the_source_returns(opencv_stage, tmp_path) -> None:
    client, source = opencv_stage
    f = client.wait_frame(0, timeout_s=10.0)
    away = source.rename(tmp_path / "away")  # the "camera" is unplugged
    lost = client.wait_event("camera", 10.0)
    assert "no camera frame" in lost.message
    before = client.frame.seq
    away.rename(source)  # plugged in again: the driver reconnects by itself
    back = client.wait_event("camera", 10.0, after_seq=lost.seq)
    assert "back" in back.message
    assert client.wait_frame(before, timeout_s=5.0).seq > f.seq


def test_daemon_faults_when_frames_stop_and_recovers_after_reset(tmp_path) -> None:
    from daemon.io.ctl import DaemonClient
    from daemon.io.processes import spawn_daemon

    source = write_folder(tmp_path / "frames", render(6))
    sp, dp = free_port(), free_port()
    stage = spawn_stage(station_toml(tmp_path, source), sp, station="cam1")
    daemon = spawn_daemon(None, sp, dp, station="cam1", cwd=tmp_path)
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{dp}", f"tcp/127.0.0.1:{sp}")))
    ctl = DaemonClient(session, "cam1")
    camera = StageClient(session, "cam1", src="test-camera-watch")
    try:
        st = ctl.wait_status(lambda s: (s.get("mark") or {}).get("found"), 60.0, "the mark found")
        assert st["mark"]["center_px"] == pytest.approx(CENTER_PX, abs=0.05)
        ctl.request("identify")
        away = source.rename(tmp_path / "away")  # the camera goes
        st = ctl.wait_status(lambda s: s["mode"] == "fault", 30.0, "a fault")
        assert "camera frames lost" in st["fault"]
        seen = camera.wait_frame(0, 5.0).seq
        away.rename(source)  # it comes back; once frames flow again the operator resets the fault
        camera.wait_frame(camera.frame.seq, 10.0)
        assert camera.frame.seq > seen
        ctl.request("reset")
        st = ctl.wait_status(lambda s: s["mode"] == "idle", 30.0, "idle after reset")
        assert st["fault"] == ""
        # the camera is needed again: with frames back, no "frames lost" for well past its timeout (0.5 s)
        ctl.request("identify")
        t = ctl.wait_status(lambda s: s["mode"] == "identifying", 10.0, "identifying again")["tick"]
        st = ctl.wait_status(lambda s: s["tick"] > t + 50 or s["mode"] == "fault", 30.0, "1.5 s of identifying")
        assert "camera frames lost" not in st["fault"]
        assert st["mark"]["found"] and st["mark"]["center_px"] == pytest.approx(CENTER_PX, abs=0.05)
        ctl.request("stop")
    finally:
        camera.close()
        ctl.close()
        session.close()
        for p in (daemon, stage):
            end_process(p)
