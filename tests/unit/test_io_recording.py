"""The Rerun recorder, against real .rrd files read back with rerun.chunk and `rerun rrd verify`."""

from __future__ import annotations

import dataclasses
import math
import socket
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from rerun.chunk import RrdReader

from daemon.errors import ConfigError
from daemon.io.recording import Recorder, RerunConfig, load_rerun_config, resolve_path
from daemon.records import CommandRecord, StaticRecord, TickRecord, VisionRecord

W, H = 96, 64  # a small frame keeps the files and the test fast


def read_rows(path: str | Path) -> dict[str, list[dict]]:
    """Every row of the file's recording, by entity path (no leading '/'), in tick order."""
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        for row in chunk.to_record_batch().to_pylist():
            row["static"] = chunk.is_static
            rows[chunk.entity_path.lstrip("/")].append(row)
    for r in rows.values():
        r.sort(key=lambda x: -1 if x.get("tick") is None else x["tick"])
    return rows


def scalars(rows: dict[str, list[dict]], path: str) -> list[float]:
    return [r["Scalars:scalars"][0] for r in rows[path] if "Scalars:scalars" in r]


def pairs(rows: dict[str, list[dict]], path: str) -> list[list[float]]:
    return [list(r["Scalars:scalars"]) for r in rows[path] if "Scalars:scalars" in r]


def static_record(**kw) -> StaticRecord:
    base = dict(station="t1", period_s=0.03, image_size_px=(W, H), um_per_count=0.02,
                stage_from_image=((0.28, 0.001), (-0.002, 0.27)), target_px=(47.5, 31.5), tolerance_um=0.02,
                controller="greedy", config_toml='station = "t1"\nperiod_s = 0.03\n')
    base.update(kw)
    return StaticRecord(**base)


def frame(i: int) -> np.ndarray:
    img = np.full((H, W), 180, np.uint8)
    cv2.circle(img, (40 + i % 8, 30), 12, 40, -1)
    return img


def tick_record(i: int, *, image: bool = True, found: bool = True, events: tuple[str, ...] = (),
                mode: str = "aligning") -> TickRecord:
    v = VisionRecord(frame_seq=i, found=found, reason="" if found else "no edge points",
                     center_px=(40.0 + 0.25 * i, 30.0) if found else (math.nan, math.nan), radius_px=12.0,
                     covariance_px2=((4e-4, 1e-5), (1e-5, 9e-4)), rms_residual_px=0.05, coverage=0.95,
                     n_edge_points=240, elapsed_ms=3.0)
    return TickRecord(
        tick=i, t_s=0.03 * i, stamp_ns=1_700_000_000_000_000_000 + 30_000_000 * i + 7, lateness_ms=0.01 * i,
        busy_ms=1.5, overruns=i // 10, mode=mode, counts=(i, -2 * i), position_um=(0.02 * i, -0.04 * i),
        output_v=(0.3, -0.3), state_age_ms=2.0, frame_seq=i, image=frame(i) if image else None,
        vision=v, target_px=(47.5, 31.5), error_um=(0.5 - 0.01 * i, 0.25), estimate_um=(0.02 * i, -0.04 * i),
        estimate_sd_um=(0.003, 0.004), goal_um=(0.5, 0.25), command=CommandRecord(seq=i, op="pulse", vx=0.3, vy=-0.35, on_s=0.03,
                                                             ttl_s=0.1),
        events=events)


def config(tmp_path: Path, **kw) -> RerunConfig:
    return RerunConfig(**{"path": str(tmp_path / "run.rrd"), **kw})


# ------------------------------------------------------------------ config


@pytest.mark.parametrize("mapping, key", [
    ({"image_format": "png"}, "recording.image_format"),
    ({"queue_max": 0}, "recording.queue_max"),
    ({"jpeg_quality": 101}, "recording.jpeg_quality"),
    ({"flush_tick_s": 0}, "recording.flush_tick_s"),
    ({"grpc_port": 70000}, "recording.grpc_port"),
    ({"path": "runs/{date}.rrd"}, "recording.path"),
    ({"grpc_bind": " "}, "recording.grpc_bind"),
    ({"imgae_every_n": 3}, "recording.imgae_every_n"),
])
def test_bad_config_names_the_key(mapping, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_rerun_config(mapping)


def test_config_defaults_bind_loopback():
    cfg = load_rerun_config({})
    assert cfg.grpc_bind == "127.0.0.1"
    assert cfg.path == ""


def test_resolve_path_fills_station_and_utc_time():
    assert resolve_path("runs/{station}-{time}.rrd", "s1", now_s=0.0) == "runs/s1-19700101T000000Z.rrd"


# ------------------------------------------------------------------ recordings


def test_ticks_round_trip(tmp_path, verify_rrd):
    n, every = 25, 4
    events = {3: ("warn: request align ignored: mode idle",), 7: ("error: fault: stage gone; stage commanded to 0 V",),
              8: ("something without a level",)}
    rec = Recorder(config(tmp_path, image_every_n=every, idle_image_every_n=every, jpeg_quality=90), station="t1")
    assert rec.active and rec.path == str(tmp_path / "run.rrd")
    rec.log_static(static_record())
    for i in range(n):
        assert rec.log_tick(tick_record(i, found=i % 6 != 5, events=events.get(i, ()),
                                        mode="idle" if i < 10 else "aligning"))
    assert rec.close(timeout_s=10.0)
    assert (rec.logged, rec.dropped, rec.errors) == (n, 0, 0)
    verify_rrd(rec.path)

    rows = read_rows(rec.path)
    # one row per tick, on the three timelines, values as given; loop_s counts from the first tick
    lat = [r for r in rows["loop/lateness_ms"] if "Scalars:scalars" in r]
    assert [r["tick"] for r in lat] == list(range(n))
    assert [r["time"].value for r in lat] == [1_700_000_000_000_000_000 + 30_000_000 * i + 7 for i in range(n)]
    assert [r["loop_s"].total_seconds() for r in lat] == pytest.approx([0.03 * i for i in range(n)])
    assert scalars(rows, "loop/lateness_ms") == pytest.approx([0.01 * i for i in range(n)])
    # pairs are one series of two instances (x, y), in people's units
    assert np.allclose(pairs(rows, "stage/position_um"), [[0.02 * i, -0.04 * i] for i in range(n)])
    assert pairs(rows, "control/command_v") == [[0.3, -0.35]] * n
    assert np.allclose(pairs(rows, "control/estimate_sd_nm"), [[3.0, 4.0]] * n)
    assert np.allclose(pairs(rows, "control/error_nm"), [[500.0 - 10.0 * i, 250.0] for i in range(n)])
    assert [(r["tick"], r["Scalars:scalars"][0]) for r in rows["loop/overruns"] if not r["static"]] == [
        (0, 0.0), (10, 1.0), (20, 2.0)]  # on change
    assert scalars(rows, "control/pulses") == [float(i + 1) for i in range(n)]
    # the camera's view of the position: goal - error
    assert np.allclose(pairs(rows, "control/vision_um"), [[0.01 * i, 0.0] for i in range(n)])
    # the tolerance band, and names and colours of the series, static
    assert {tuple(v) for v in pairs(rows, "control/tolerance_nm")} == {(20.0, -20.0)}
    style = [r for r in rows["control/error_nm"] if r["static"]][0]
    assert style["SeriesLines:names"] == ["x", "y"]

    # vision: found flag every frame, centre and SD only when found, reason when not
    found = [i % 6 != 5 for i in range(n)]
    assert scalars(rows, "vision/found") == [1.0 if f else 0.0 for f in found]
    assert [p[0] for p in pairs(rows, "vision/center_px")] == pytest.approx(
        [40.0 + 0.25 * i for i in range(n) if found[i]])
    assert [p[1] for p in pairs(rows, "vision/sd_px")] == pytest.approx([0.03] * sum(found))
    # the reason when it changes (here: every time the mark comes back and goes again)
    assert [r["tick"] for r in rows["vision/reason"]] == [i for i in range(n) if not found[i]]
    assert {r["TextLog:level"][0] for r in rows["vision/reason"]} == {"WARN"}

    # overlays on the image, shifted to Rerun's pixel-corner convention, only on ticks whose
    # image is recorded (an overlay of a newer frame on an older image would mislead)
    imaged = {r["tick"] for r in rows["camera/image"]}
    centres = [r for r in rows["camera/image/mark"] if "Points2D:positions" in r]
    assert [r["tick"] for r in centres] == [i for i in range(n) if found[i] and i in imaged]
    assert centres[0]["Points2D:positions"][0] == pytest.approx([40.5 + 0.25 * centres[0]["tick"], 30.5])
    cleared = [r["tick"] for r in rows["camera/image/mark"] if "Clear:is_recursive" in r]
    assert cleared == [i for i in range(n) if not found[i] and i in imaged]
    circle = [r for r in rows["camera/image/circle"] if "Ellipses2D:half_sizes" in r][0]
    assert circle["Ellipses2D:half_sizes"][0] == pytest.approx([12.0, 12.0])
    assert circle["Ellipses2D:colors"] == [0xFFC800FF]  # (255, 200, 0), opaque
    assert centres[0]["Points2D:colors"] == [0xFF4020FF]
    target = rows["camera/image/target"]
    assert len(target) == 1 and target[0]["Points2D:positions"][0] == pytest.approx([48.0, 32.0])

    # images at the configured rate, decodable JPEG of the frame's size
    images = rows["camera/image"]
    # every n-th frame; the procedure that starts at tick 10 does not restart the count, since
    # an image (tick 8) was recorded within its image period
    assert [r["tick"] for r in images] == [*range(0, n, every)], [r["tick"] for r in images]
    assert rec.images == len(images)
    jpeg = np.frombuffer(bytes(images[0]["EncodedImage:blob"][0]), np.uint8)
    decoded = cv2.imdecode(jpeg, cv2.IMREAD_GRAYSCALE)
    assert decoded.shape == (H, W)
    assert np.abs(decoded.astype(int) - frame(0).astype(int)).mean() < 3.0

    # mode changes and events with their levels
    assert [(r["tick"], r["StateChange:state"][0]) for r in rows["loop/mode"] if not r["static"]] == [
        (0, "idle"), (10, "aligning")]
    ev = [(r["tick"], r["TextLog:level"][0], r["TextLog:text"][0]) for r in rows["events"]]
    assert ev == [(3, "WARN", "request align ignored: mode idle"),
                  (7, "ERROR", "fault: stage gone; stage commanded to 0 V"),
                  (8, "INFO", "something without a level")]

    # constants, once, static
    toml = rows["config/toml"]
    assert len(toml) == 1 and toml[0]["static"]
    assert toml[0]["TextDocument:text"][0] == 'station = "t1"\nperiod_s = 0.03\n'
    assert "greedy" in rows["config/summary"][0]["TextDocument:text"][0]
    tensor = rows["calibration/stage_from_image"][0]["Tensor:data"][0]
    assert tensor["shape"] == [2, 2]
    bounds = rows["camera/image/bounds"][0]
    assert bounds["static"] and bounds["Boxes2D:half_sizes"][0] == pytest.approx([W / 2, H / 2])


def test_raw_images_and_no_images(tmp_path, verify_rrd):
    rec = Recorder(config(tmp_path, image_every_n=1, image_format="raw"))
    for i in range(3):
        rec.log_tick(tick_record(i))
    rec.close()
    verify_rrd(rec.path)
    images = read_rows(rec.path)["camera/image"]
    assert len(images) == 3
    assert "Image:buffer" in images[0] and len(images[0]["Image:buffer"][0]) == W * H

    off = Recorder(RerunConfig(path=str(tmp_path / "off.rrd"), image_every_n=0, idle_image_every_n=0))
    for i in range(3):
        off.log_tick(tick_record(i))
    off.close()
    rows = read_rows(off.path)
    assert "camera/image" not in rows and len(scalars(rows, "loop/lateness_ms")) == 3


def test_a_procedures_end_is_always_imaged_and_its_start_unless_just_imaged(tmp_path, verify_rrd):
    # idle images every 30th frame, busy every 5th; modes by tick: idle 0-1, aligning 2-3 (an
    # image at tick 0 is within 5 frames: no new one at 2), idle 4-11 (its end: imaged at 4),
    # aligning 12-13 (8 frames since the image at 4: imaged at 12), idle 14 (imaged)
    modes = ["idle"] * 2 + ["aligning"] * 2 + ["idle"] * 8 + ["aligning"] * 2 + ["idle"]
    rec = Recorder(config(tmp_path, image_every_n=5, idle_image_every_n=30))
    for i, mode in enumerate(modes):
        rec.log_tick(dataclasses.replace(tick_record(i), mode=mode))
    rec.close()
    verify_rrd(rec.path)
    assert [r["tick"] for r in read_rows(rec.path)["camera/image"]] == [0, 4, 12, 14]


def test_recorder_without_ticks_still_writes_a_valid_file(tmp_path, verify_rrd):
    rec = Recorder(config(tmp_path))
    rec.log_static(static_record(stage_from_image=None, target_px=None))
    assert rec.close()
    verify_rrd(rec.path)
    rows = read_rows(rec.path)
    assert not scalars(rows, "loop/lateness_ms") and "calibration/stage_from_image" not in rows
    assert rows["config/toml"][0]["static"]

    bare = Recorder(RerunConfig(path=str(tmp_path / "sub" / "bare.rrd")))
    bare.close()
    verify_rrd(bare.path)


def test_full_queue_drops_the_oldest_and_counts_without_blocking(tmp_path, verify_rrd):
    rec = Recorder(config(tmp_path, queue_max=5, image_every_n=0))
    # Holding the queue's lock stalls the background thread (it pops under that lock) while this
    # thread, re-entering the RLock, keeps queueing: the recorder must drop instead of waiting.
    with rec._lock:
        assert rec.log_static(static_record())
        for i in range(20):
            assert rec.log_tick(tick_record(i, image=False))
        assert rec.dropped == 15
    assert rec.close()
    verify_rrd(rec.path)
    rows = read_rows(rec.path)
    assert [r["tick"] for r in rows["loop/lateness_ms"] if not r["static"]] == list(range(15, 20))  # the newest survive
    assert rows["config/toml"][0]["static"]  # the static record is never dropped
    assert scalars(rows, "recorder/dropped")[-1] == 15.0
    assert any("15 ticks dropped" in r["TextLog:text"][0] for r in rows["events"])


def test_close_is_idempotent_and_later_ticks_are_refused(tmp_path, verify_rrd):
    rec = Recorder(config(tmp_path))
    rec.log_tick(tick_record(0, image=False))
    assert rec.close() and rec.close()
    assert rec.log_tick(tick_record(1, image=False)) is False
    verify_rrd(rec.path)
    assert len(scalars(read_rows(rec.path), "loop/lateness_ms")) == 1


def test_disabled_or_sinkless_recorder_is_inactive(tmp_path):
    for cfg in (RerunConfig(enabled=False, path=str(tmp_path / "x.rrd")), RerunConfig()):
        rec = Recorder(cfg)
        assert not rec.active
        assert rec.log_tick(tick_record(0)) is False
        assert rec.close() and rec.close()
    assert not (tmp_path / "x.rrd").exists()


def _listening_addresses(port: int) -> set[str]:
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        ip_hex, port_hex = local.split(":")
        if state == "0A" and int(port_hex, 16) == port:  # 0A = LISTEN
            out.add(socket.inet_ntoa(bytes.fromhex(ip_hex)[::-1]))
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net/tcp")
def test_grpc_server_binds_loopback_and_a_busy_port_is_a_config_error(tmp_path):
    port = _free_port()
    rec = Recorder(RerunConfig(serve_grpc=True, grpc_port=port, path=str(tmp_path / "g.rrd")))
    try:
        assert rec.grpc_uri == f"rerun+http://127.0.0.1:{port}/proxy"
        deadline = time.monotonic() + 10.0
        while not _listening_addresses(port) and time.monotonic() < deadline:
            # the server starts in its own thread: poll for the listening socket, with a deadline
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
        assert _listening_addresses(port) == {"127.0.0.1"}
        with pytest.raises(ConfigError, match=r"recording\.grpc_port"):
            Recorder(RerunConfig(serve_grpc=True, grpc_port=port))
    finally:
        rec.close()


def test_close_gives_up_on_a_stuck_writer_and_still_leaves_a_valid_file(tmp_path, verify_rrd):
    rec = Recorder(config(tmp_path, image_every_n=0))
    with rec._lock:  # the background thread cannot take a record: it is "stuck"
        for i in range(4):
            rec.log_tick(tick_record(i, image=False))
        assert rec.close(timeout_s=0.2) is False
        assert rec.dropped == 4
    verify_rrd(rec.path)
    assert not scalars(read_rows(rec.path), "loop/lateness_ms")


def test_recorder_takes_the_raw_recording_table(tmp_path, verify_rrd):
    rec = Recorder({"path": str(tmp_path / "{station}.rrd"), "image_every_n": 0}, station="s9")
    assert rec.path == str(tmp_path / "s9.rrd")
    rec.close()
    verify_rrd(rec.path)
    with pytest.raises(ConfigError, match=r"recording\.queue_max"):
        Recorder({"queue_max": -1})


def test_vision_intermediates_are_shown_with_their_image(tmp_path, verify_rrd):
    import dataclasses

    rec = Recorder(config(tmp_path, image_every_n=1, vision_binary=True))
    edges = np.array([[40.0 + 12 * math.cos(a), 30.0 + 12 * math.sin(a)] for a in np.linspace(0, 6.2, 40)])
    inliers = np.arange(40) % 10 != 3
    binary = np.zeros((16, 24), np.uint8)
    binary[5:10, 8:14] = 1
    for i in range(3):
        r = tick_record(i)
        v = dataclasses.replace(r.vision, edge_points_px=edges, edge_inliers=inliers, binary=binary, binary_factor=4)
        rec.log_tick(dataclasses.replace(r, vision=v))
    assert rec.close(timeout_s=10.0)
    verify_rrd(rec.path)
    rows = read_rows(rec.path)
    pts = [r for r in rows["camera/image/mark"] if "Points2D:positions" in r]
    assert len(pts) == 3 and len(pts[0]["Points2D:positions"]) == 41  # the centre, then the edge points
    assert pts[0]["Points2D:positions"][1] == pytest.approx([52.5, 30.5])  # pixel-corner convention
    # the centre, then fit edge points green and rejected ones red
    assert pts[0]["Points2D:colors"] == [0xFF4020FF] + [0xF03C3CFF if i % 10 == 3 else 0x3CDC5AFF for i in range(40)]
    assert len(rows["vision/binary"]) == 3


def _wait_for(predicate, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "condition not met before the deadline"
        time.sleep(0.01)  # polling a counter of the recorder's thread, with a deadline


def test_rotation_leaves_complete_files_and_keeps_the_newest(tmp_path, verify_rrd):
    # a new file after every write (any size >= 1 byte), only the newest 2 kept
    rec = Recorder(config(tmp_path, rotate_mb=1e-6, keep_files=2, flush_tick_s=0.05, image_every_n=0,
                          idle_image_every_n=0), station="t1")
    rec.log_static(static_record())
    tick = 0
    for rotations in (1, 2, 3):
        for _ in range(5):
            rec.log_tick(tick_record(tick, image=False))
            tick += 1
        _wait_for(lambda: rec.rotations >= rotations)
    assert rec.close()
    assert len(rec.paths) == 2 and all(Path(p).exists() for p in rec.paths)
    assert not (tmp_path / "run.rrd").exists()  # the oldest went
    assert sorted(p.name for p in tmp_path.glob("*.rrd")) == sorted(Path(p).name for p in rec.paths)
    seen = []
    for p in rec.paths:
        verify_rrd(p)  # each has its footer
        rows = read_rows(p)
        assert rows["config/toml"][0]["static"]  # and its static data
        assert any(r["static"] for r in rows["control/error_nm"])  # and the series' styles
        seen += [r["tick"] for r in rows.get("loop/lateness_ms", []) if not r["static"]]
    assert seen == sorted(seen) and seen[-1] == tick - 1


def test_rotation_lets_go_of_the_closed_files_stream(tmp_path):
    """Each closed file's RecordingStream (its sink, batcher and chunk manifest) is freed at the
    rotation, not kept until the recorder closes: a station rotating every 5 minutes for months
    holds one file's worth of Rerun state."""
    import gc
    import os
    import weakref

    def stream_threads() -> int:  # each native stream has a thread of this name
        return sum(Path(f"/proc/self/task/{t}/comm").read_text().strip() == "RecordingStream"
                   for t in os.listdir("/proc/self/task"))

    rec = Recorder(config(tmp_path, rotate_mb=1e-6, keep_files=0, flush_tick_s=0.05, image_every_n=0,
                          idle_image_every_n=0), station="t1")
    at_start = stream_threads()
    rec.log_static(static_record())
    streams: list[weakref.ref] = []
    tick = 0
    for rotations in (1, 2, 3):
        streams.append(weakref.ref(rec._file))
        for _ in range(5):
            rec.log_tick(tick_record(tick, image=False))
            tick += 1
        # (the stream of the next file is in place once the rotation's static data is written)
        _wait_for(lambda n=rotations: rec.rotations >= n and rec._file is not None and rec._file is not streams[-1]())
    _wait_for(lambda: rec.logged >= tick)  # the newest file has the stream that is kept
    gc.collect()
    assert [w() is None for w in streams] == [True, True, True]
    assert stream_threads() <= at_start  # the native streams went too, not only the Python objects
    assert rec.close()
    assert stream_threads() < at_start  # the file stream went (Rerun never frees a blueprint stream: one per recorder)
    assert len(rec.paths) >= 4


def test_retention_counts_the_files_of_earlier_runs_of_a_time_template(tmp_path, verify_rrd):
    import os

    template = str(tmp_path / "rec" / "{station}-{time}.rrd")
    (tmp_path / "rec").mkdir()
    older = [tmp_path / "rec" / f"t1-2026010{i}T000000Z.rrd" for i in range(1, 4)]
    for i, p in enumerate(older):
        p.write_bytes(b"x")
        os.utime(p, (1_000_000 + i, 1_000_000 + i))
    keep_me = tmp_path / "rec" / "notes.txt"
    keep_me.write_text("not a recording")
    rec = Recorder(RerunConfig(path=template, keep_files=2), station="t1")
    assert rec.close()
    verify_rrd(rec.path)
    left = sorted(p.name for p in (tmp_path / "rec").iterdir())
    assert left == sorted([older[2].name, Path(rec.path).name, "notes.txt"])
