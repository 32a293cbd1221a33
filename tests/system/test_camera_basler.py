"""The Basler driver against pylon's own camera emulator (PYLON_CAMEMU=1), frames from a folder of
PNGs rendered here with a known mark centre: the driver in-process, then behind the stage server."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

with warnings.catch_warnings():  # pypylon's SWIG modules warn while loading (see basler_camera._pylon)
    warnings.simplefilter("ignore", DeprecationWarning)
    pytest.importorskip("pypylon.pylon", reason='pypylon is not installed (pip install -e ".[basler]")')

import cv2  # noqa: E402

from daemon.io.config import ZenohConfig  # noqa: E402
from daemon.io.processes import end_process, spawn_stage, wait_listening  # noqa: E402
from daemon.io.stage_client import StageClient  # noqa: E402
from daemon.io.zenoh_session import free_port, open_session  # noqa: E402
from daemon.stage.basler_camera import BaslerCamera, BaslerOptions  # noqa: E402
from daemon.vision import find_fiducial  # noqa: E402

from test_camera_opencv import CENTER_PX, render, write_folder  # noqa: E402

pytestmark = pytest.mark.system


@pytest.fixture()
def folder(tmp_path, monkeypatch):
    monkeypatch.setenv("PYLON_CAMEMU", "1")  # pylon's emulated camera "Basler Emulation"
    return write_folder(tmp_path / "frames", render(3))


@pytest.mark.parametrize("pixel_format", ["Mono8", "Mono12"])
def test_driver_serves_the_folder_scaled_to_8_bits(folder, pixel_format) -> None:
    cam = BaslerCamera(BaslerOptions(pixel_format=pixel_format, width=768, height=494, image_folder=str(folder),
                                     exposure_us=5000.0, gain_db=1.0, frame_rate_hz=30.0))
    info = cam.open()
    try:
        assert info.model.startswith("Basler") and (info.width, info.height) == (768, 494)
        assert info.extra["serial"] and info.extra.get("ExposureTime", info.extra.get("ExposureTimeAbs")) == 5000
        cam.start()
        frames = [cam.grab(2.0) for _ in range(3)]
    finally:
        cam.close()
    files = {cv2.imread(str(p), cv2.IMREAD_GRAYSCALE).tobytes() for p in sorted(folder.iterdir())}
    for f in frames:
        assert f is not None and f.image.dtype == np.uint8 and f.image.shape == (494, 768)
        assert f.image.tobytes() in files  # Mono12 (the PNG x 16) scaled back exactly
    assert frames[-1].stamp_ns > frames[0].stamp_ns


def test_stage_with_the_emulated_basler_camera_shows_the_mark_where_it_was_rendered(folder, tmp_path) -> None:
    toml = tmp_path / "basler.toml"
    toml.write_text(f'station = "bas1"\n[motion]\ndriver = "sim"\n[camera]\ndriver = "basler"\n[camera.basler]\n'
                    f'serial = "0815-0000"\npixel_format = "Mono12"\nwidth = 768\nheight = 494\nimage_folder = "{folder}"\n')
    port = free_port()
    proc = spawn_stage(toml, port, station="bas1")
    session = client = None
    try:
        wait_listening(proc, 30.0)  # listening: the client connects at once
        session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
        client = StageClient(session, "bas1")
        client.wait_alive(timeout_s=30.0)
        info = client.query_info()
        assert info["camera"]["pixel_format"] == "mono8" and info["camera_driver"]["model"].startswith("Basler")
        f = client.wait_frame(client.wait_frame(0, 10.0).seq, 5.0)
        r = find_fiducial(f.image)
        assert r.found and r.center_px == pytest.approx(CENTER_PX, abs=0.05)
    finally:
        if client is not None:
            client.close()
        if session is not None:
            session.close()
        end_process(proc)


def test_a_serial_number_that_is_not_there_is_refused_naming_what_is(folder) -> None:
    from daemon.stage.drivers import DriverError

    with pytest.raises(DriverError, match="no Basler camera with serial 12345678 .found: .*0815-0000"):
        BaslerCamera(BaslerOptions(serial="12345678")).open()
