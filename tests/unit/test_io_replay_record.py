"""The replay record: encoded and decoded in one place, every value back exactly."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import rerun as rr

from daemon.io.replay_record import (
    ReplayFormatError,
    encode_frame_png,
    encode_tick,
    read_recording,
    vision_dict,
    vision_result,
)
from daemon.records import CommandRecord, RequestRecord, StageEventRecord, StateRecord, TickRecord
from daemon.vision import FiducialResult


def _tick(vision: FiducialResult) -> TickRecord:
    return TickRecord(
        tick=7, t_s=0.21000000000000002, stamp_ns=1_800_000_000_210_000_001, lateness_ms=0.125, busy_ms=1.0,
        overruns=0, mode="aligning", counts=(3, -2), position_um=(0.06, -0.04), output_v=(0.0, 0.0),
        state_age_ms=0.5, frame_seq=6, command=CommandRecord(9, "pulse", 0.35, -1.0, 0.01, 0.1),
        events=("info: mode aligning: to target (1.0, 2.0) px",),
        state=StateRecord(seq=12, stamp_ns=1_800_000_000_200_000_000, t_s=0.2, counts=(3, -2), um_per_count=0.02,
                          at_min=(False, False), at_max=(False, True), homed=True, output_v=(0.0, 0.0), cmd_seq=8,
                          pulses=8, fault="", owner="d-1"),
        stage_alive=True, frame_stamp_ns=1_800_000_000_205_000_000, frame_size_px=(768, 494), vision_result=vision,
        requests=(RequestRecord("align", 2, (401.25, 238.5), None, "zid"),),
        stage_events=(StageEventRecord(4, 5, "expired", "late", 7, "d-1", "expired"),),
        last_result={"op": "align", "success": False, "residual_nm": [math.nan, 1.5]})


@pytest.mark.parametrize("vision", [
    FiducialResult(found=True, center_px=(383.50000000000006, 246.1), radius_px=53.2,
                   covariance_px2=((1e-5, -2e-7), (-2e-7, 3e-5)), n_edge_points=240, rms_residual_px=0.05,
                   coverage=0.97, polarity="dark", contrast=-150.0, blur_sigma_px=1.1),
    FiducialResult(found=False, reason="no edge points"),
])
def test_a_tick_round_trips_exactly(vision) -> None:
    doc = json.loads(encode_tick(_tick(vision)))
    back = vision_result(doc["vision"])
    assert vision_dict(back) == vision_dict(vision) or (not vision.found and back.reason == vision.reason
                                                         and math.isnan(back.center_px[0]))
    assert back.center_px == vision.center_px or not vision.found
    assert doc["state"]["at_max"] == [False, True] and doc["state"]["owner"] == "d-1"
    assert doc["t_s"] == 0.21000000000000002 and doc["stamp_ns"] == 1_800_000_000_210_000_001
    assert doc["requests"] == [{"op": "align", "id": 2, "target_px": [401.25, 238.5], "repetitions": None,
                                "who": "zid"}]
    assert doc["command"]["vx"] == 0.35 and math.isnan(doc["last_result"]["residual_nm"][0])
    assert "last_result" not in json.loads(encode_tick(_tick(vision), last_result=False))


def test_decision_frames_are_lossless_at_their_bit_depth() -> None:
    import cv2

    rng = np.random.default_rng(1)
    for img in (rng.integers(0, 256, (48, 64), dtype=np.uint8), rng.integers(0, 4096, (48, 64), dtype=np.uint16)):
        back = cv2.imdecode(np.frombuffer(encode_frame_png(img), np.uint8), cv2.IMREAD_UNCHANGED)
        assert back.dtype == img.dtype and np.array_equal(back, img)


def test_a_recording_without_replay_data_is_refused_clearly(tmp_path) -> None:
    rec = rr.RecordingStream("other", recording_id="x")
    rec.save(tmp_path / "other.rrd")
    rec.log("something", rr.Scalars(1.0))
    rec.flush(timeout_sec=5.0)
    rec.disconnect()
    with pytest.raises(ReplayFormatError, match="no replay/static entity"):
        read_recording(tmp_path / "other.rrd")
    with pytest.raises(ReplayFormatError, match="no such recording"):
        read_recording(tmp_path / "missing.rrd")


def test_ticks_at_any_time_of_the_run_are_read_back(tmp_path) -> None:
    # loop times that are not whole microseconds (a real-time run's): the reader must not turn the
    # recording's time columns into Python values (pyarrow refuses such a nanosecond duration)
    from dataclasses import replace

    from daemon.io.recording import Recorder, RerunConfig
    from daemon.records import StaticRecord

    path = tmp_path / "run.rrd"
    rec = Recorder(RerunConfig(path=str(path), image_every_n=0, idle_image_every_n=0))
    rec.log_static(StaticRecord(station="t1", period_s=0.03, image_size_px=(768, 494), um_per_count=0.02,
                                tolerance_um=0.02, controller="greedy", target_px=None, stage_from_image=None,
                                config_toml=""))
    base = _tick(FiducialResult(found=False, reason="no edge points"))
    for i in range(5):
        rec.log_tick(replace(base, tick=i, t_s=1.0 + 0.0300001234567 * i, stamp_ns=base.stamp_ns + 30_000_123 * i,
                             frame_seq=None, image=None, vision=None))
    rec.close()
    got = read_recording(path)
    assert [d["tick"] for d in got.ticks] == [0, 1, 2, 3, 4] and not got.gaps
    # and where pandas is not installed (the plain install): pyarrow then has no type for them
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys; sys.modules['pandas'] = None\n"
            "from daemon.io.replay_record import read_recording\n"
            f"print([d['tick'] for d in read_recording({str(path)!r}).ticks])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 0 and out.stdout.strip() == "[0, 1, 2, 3, 4]", out.stderr[-2000:]
