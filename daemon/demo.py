"""``nanoalign demo``: start the simulated stage as its own OS process and exercise it over Zenoh.

It shows the foundation working end to end on loopback: the stage comes up (liveliness), answers
its info query, executes pulse commands, reports encoder counts and streams camera frames. It
measures the displacement per pulse at each of the paper's Table 1 voltages over the protocol,
the frame rate and the frame latency, and prints them next to the paper's figures. The stage
process is ended by its PID (SIGTERM) and must stop at 0 V.
"""

from __future__ import annotations

import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

from daemon import paper
from daemon.errors import StageError
from daemon.io.config import ZenohConfig
from daemon.io.stage_client import StageClient
from daemon.io.zenoh_session import free_port, open_session


def spawn_stage(config_path: Path | None, port: int, station: str = "sim1", seed: int = 0,
                extra: list[str] | None = None) -> subprocess.Popen:
    """Start ``nanoalign stage`` as a child process listening on 127.0.0.1:port."""
    cmd = [sys.executable, "-m", "daemon.cli", "stage", "--station", station, "--seed", str(seed),
           "--listen", f"tcp/127.0.0.1:{port}"]
    if config_path is not None:
        cmd += ["--config", str(config_path)]
    return subprocess.Popen(cmd + (extra or []), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def end_process(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    """SIGTERM the process by its PID and wait; SIGKILL if it does not end in time."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout_s)
    return proc.returncode


def measure_steps(client: StageClient, axis: int, volts: list[float], pulses: int) -> dict[float, list[float]]:
    """Pulse each voltage ``pulses`` times (alternating with its opposite so travel is kept)
    and return the encoder-measured displacement per pulse (µm)."""
    steps: dict[float, list[float]] = {v: [] for v in volts}
    q = client.state.um_per_count if client.state else paper.ENCODER_UM_PER_COUNT
    for v in volts:
        for _ in range(pulses):
            before = client.state.counts[axis]
            vx, vy = (v, 0.0) if axis == 0 else (0.0, v)
            seq = client.pulse(vx, vy)
            st = client.wait_done(seq, timeout_s=2.0)
            steps[v].append((st.counts[axis] - before) * q)
    return steps


def run_demo(config_path: Path | None = None, pulses: int = 40) -> int:
    port = free_port()
    t_start = time.monotonic()
    proc = spawn_stage(config_path, port)
    print(f"demo: stage process PID {proc.pid} on tcp/127.0.0.1:{port}")
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    client = StageClient(session, "sim1")
    try:
        client.wait_alive(timeout_s=20.0)
        info = client.query_info()
        print(f"demo: stage up in {time.monotonic() - t_start:.2f} s — {info['kind']} stage, "
              f"{info['um_per_count'] * 1000:.0f} nm/count, camera {info['camera']['width']}x"
              f"{info['camera']['height']} @ {info['camera']['frame_rate_hz']} Hz")
        home_seq = client.send("home")
        client.wait_for(lambda c: c.state.cmd_seq >= home_seq and c.state.homed, 2.0, "homing")
        print(f"demo: homed, counts {client.state.counts}")

        print(f"demo: {pulses} pulses per voltage over Zenoh, displacement from the 20 nm scales (µm):")
        print(f"  {'axis':4} {'V':>6} {'mean':>8} {'SD':>7} {'0-count':>7}   {'paper mean':>10} {'paper SD':>8}")
        for axis, name in ((0, "x"), (1, "y")):
            volts = [v for v in sorted(paper.TABLE1[name], key=lambda v: (abs(v), v))]
            steps = measure_steps(client, axis, volts, pulses)
            for v in sorted(steps):
                d = steps[v]
                pm, ps = paper.TABLE1[name][v]
                stalls = sum(1 for s in d if s == 0.0)
                print(f"  {name:4} {v:+6.2f} {statistics.fmean(d):+8.3f} {statistics.stdev(d):7.3f} "
                      f"{stalls:7d}   {pm:+10.3f} {ps:8.3f}")

        n0, t0 = client.frames_received, time.monotonic()
        client.wait_for(lambda c: c.frames_received >= n0 + 30, 5.0, "30 frames")
        rate = (client.frames_received - n0) / (time.monotonic() - t0)
        lat = sorted(client.frame_latency_s)
        p50, p99 = lat[len(lat) // 2], lat[min(len(lat) - 1, int(0.99 * len(lat)))]
        f = client.frame
        print(f"demo: frames {f.image.shape[1]}x{f.image.shape[0]} {f.pixel_format} at {rate:.1f} Hz, "
              f"latency p50 {p50 * 1e3:.2f} ms p99 {p99 * 1e3:.2f} ms over {len(lat)} frames")

        seq = client.send("jog", 0.4, 0.0, ttl_s=0.1)
        ev = client.wait_event("deadman", timeout_s=2.0)
        print(f"demo: jog without refresh stopped by the dead-man after {ev.held_s * 1e3:.0f} ms (ttl 100 ms)")
        if client.state.output_v != (0.0, 0.0):
            raise StageError("output not at 0 V after the dead-man stop")
    finally:
        client.close()
        session.close()
        rc = end_process(proc)
        out = proc.stdout.read() if proc.stdout else ""
        last = out.strip().splitlines()[-1] if out.strip() else ""
        print(f"demo: stage process ended (exit {rc}): {last}")
    print(f"demo: done in {time.monotonic() - t_start:.1f} s")
    return 0 if rc == 0 else 1
