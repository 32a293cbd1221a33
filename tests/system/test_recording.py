"""A process that records ticks and is sent SIGTERM leaves a complete, verifying recording."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from rerun.chunk import RrdReader

pytestmark = pytest.mark.system


# Logs a tick every 5 ms (with a small frame every tick, every 3rd recorded) until SIGTERM,
# whose handler closes the recorder itself, as the daemon's shutdown path does.
SCRIPT = textwrap.dedent('''
    import json, signal, sys, time
    import numpy as np
    from daemon.io.recording import Recorder, RerunConfig
    from daemon.records import StaticRecord, TickRecord

    rec = Recorder(RerunConfig(path=sys.argv[1], image_every_n=3, idle_image_every_n=3, queue_max=100_000),
                   station="sig")
    rec.log_static(StaticRecord(station="sig", period_s=0.005, image_size_px=(64, 48), um_per_count=0.02,
                                stage_from_image=None, target_px=None, tolerance_um=0.02,
                                controller="paper", config_toml="x = 1\\n"))
    stop = False
    closed = None

    def on_term(signum, frame):
        global stop, closed
        stop = True
        closed = rec.close(timeout_s=10.0)

    signal.signal(signal.SIGTERM, on_term)
    given = 0
    img = np.zeros((48, 64), np.uint8)
    i = 0
    while not stop:
        r = TickRecord(tick=i, t_s=0.005 * i, stamp_ns=time.time_ns(), lateness_ms=float(i), busy_ms=0.1,
                       overruns=0, mode="idle", counts=(i, i), position_um=(0.02 * i, 0.02 * i),
                       output_v=(0.0, 0.0), state_age_ms=1.0, frame_seq=i, image=img)
        if rec.log_tick(r):
            given += 1
        i += 1
        if i == 20:
            print("ready", flush=True)
        time.sleep(0.005)  # pacing the producer, not waiting for anything
    print(json.dumps({"given": given, "logged": rec.logged, "images": rec.images,
                      "dropped": rec.dropped, "closed": closed}), flush=True)
''')


def _readline(proc: subprocess.Popen, deadline: float) -> str:
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], max(0.0, deadline - time.monotonic()))
        if ready:
            return proc.stdout.readline()
    raise AssertionError("no line from the recording process before the deadline")


def test_sigterm_leaves_a_verifying_file_with_every_tick(tmp_path, verify_rrd):
    path = tmp_path / "sig.rrd"
    script = tmp_path / "record.py"
    script.write_text(SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30.0
        assert _readline(proc, deadline).strip() == "ready"
        os.kill(proc.pid, signal.SIGTERM)
        summary = json.loads(_readline(proc, deadline))
        assert proc.wait(timeout=max(1.0, deadline - time.monotonic())) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout:
            proc.stdout.close()

    assert summary["closed"] is True and summary["dropped"] == 0
    assert summary["given"] >= 20 and summary["logged"] == summary["given"]

    verify_rrd(path)

    ticks, images = [], 0
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch().to_pydict()
        if chunk.entity_path == "/loop/lateness_ms":
            ticks += batch["tick"]
        elif chunk.entity_path == "/camera/image":
            images += chunk.num_rows
    assert sorted(ticks) == list(range(summary["given"]))
    assert images == summary["images"] == (summary["given"] + 2) // 3
