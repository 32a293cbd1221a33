"""Benchmark of the simulated stage: frame render time, lock-step pulse throughput, and frame
delivery latency over Zenoh between two OS processes.

Each figure is the median of several repetitions, with the spread of the repetitions (the
machine's noise), and a ratio to a baseline measured in the same process:
- render: a naive OpenCV renderer of the same frame (anti-aliased cv2.circle + GaussianBlur +
  cv2.randn noise) — what "a few ms" means on this machine;
- pulses: a bare loop drawing the same random variates with numpy (the floor of any model);
- latency: the one-way latency of the small state messages from the same stage process.

    python bench/sim.py [--reps 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon.io.processes import end_process, spawn_stage  # noqa: E402
from daemon.io.config import ZenohConfig  # noqa: E402
from daemon.io.stage_client import StageClient  # noqa: E402
from daemon.io.zenoh_session import free_port, open_session  # noqa: E402
from daemon.sim import SimulatedStage  # noqa: E402
from daemon.sim.camera import Camera, CameraConfig  # noqa: E402


def _median_spread(xs: list[float]) -> tuple[float, float, float]:
    return statistics.median(xs), min(xs), max(xs)


def bench_render(reps: int, frames: int = 200) -> dict[str, tuple[float, float, float]]:
    cam = Camera(CameraConfig(), seed=1)
    rng = np.random.default_rng(0)
    ours, naive = [], []
    base = np.full((494, 768), 190, np.uint8)
    noise = np.empty((494, 768), np.float32)
    for _ in range(reps):
        t = []
        for _ in range(frames):
            c = (383.5 + rng.uniform(-5, 5), 246.5 + rng.uniform(-5, 5))
            a = time.perf_counter()
            cam.render(c)
            t.append(time.perf_counter() - a)
        ours.append(statistics.median(t))
        t = []
        for _ in range(frames):
            c = (383.5 + rng.uniform(-5, 5), 246.5 + rng.uniform(-5, 5))
            a = time.perf_counter()
            img = base.copy()
            cv2.circle(img, (int(c[0] * 256), int(c[1] * 256)), int(53.26 * 256), 40, -1, cv2.LINE_AA, 8)
            f = cv2.GaussianBlur(img, (0, 0), 1.0).astype(np.float32)
            cv2.randn(noise, 0.0, 2.0)
            cv2.add(f, noise, dtype=cv2.CV_8U)
            t.append(time.perf_counter() - a)
        naive.append(statistics.median(t))
    return {"ours_ms": _median_spread([x * 1e3 for x in ours]),
            "naive_ms": _median_spread([x * 1e3 for x in naive]),
            "ratio": _median_spread([a / b for a, b in zip(ours, naive)])}


def bench_pulses(reps: int, n: int = 20000) -> dict[str, tuple[float, float, float]]:
    ours, bare = [], []
    for r in range(reps):
        stage = SimulatedStage.from_config(None, seed=r)
        volts = np.random.default_rng(r).choice([-1.0, -0.7, -0.4, 0.4, 0.7, 1.0], size=(n, 2)).tolist()
        a = time.perf_counter()
        for vx, vy in volts:
            stage.pulse(vx, vy)
        ours.append(n / (time.perf_counter() - a))
        g = np.random.default_rng(r)
        a = time.perf_counter()
        for _ in range(n):
            for _ in range(2):
                g.random(), g.standard_normal(), g.standard_normal()
        bare.append(n / (time.perf_counter() - a))
    return {"ours_pulses_per_s": _median_spread(ours), "bare_rng_per_s": _median_spread(bare),
            "ratio": _median_spread([a / b for a, b in zip(ours, bare)])}


def bench_latency(reps: int, seconds: float = 3.0) -> dict[str, tuple[float, float, float]]:
    port = free_port()
    proc = spawn_stage(None, port, station="bench")
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    client = StageClient(session, "bench")
    state_lat: list[float] = []

    def on_state(sample):  # one-way latency of the small messages, same process pair
        from daemon.io.messages import decode_state
        st = decode_state(sample.payload.to_bytes())
        state_lat.append((time.time_ns() - st.stamp_ns) * 1e-9)

    sub = session.declare_subscriber(client.keys.stage_state, on_state)
    out: dict[str, list[float]] = {"frame_p50_ms": [], "frame_p99_ms": [], "state_p50_ms": [],
                                   "state_p99_ms": [], "fps": [], "ratio_p50": []}
    try:
        client.wait_alive(30.0)
        for _ in range(reps):
            client.frame_latency_s.clear()
            state_lat.clear()
            n0, t0 = client.frames_received, time.monotonic()
            client.wait_for(lambda c: time.monotonic() - t0 > seconds and c.frames_received > n0 + 10,
                            seconds + 10, "frames")
            fl = sorted(client.frame_latency_s)
            sl = sorted(state_lat)
            p = lambda xs, q: xs[min(len(xs) - 1, int(q * len(xs)))] * 1e3  # noqa: E731
            out["frame_p50_ms"].append(p(fl, 0.5))
            out["frame_p99_ms"].append(p(fl, 0.99))
            out["state_p50_ms"].append(p(sl, 0.5))
            out["state_p99_ms"].append(p(sl, 0.99))
            out["fps"].append((client.frames_received - n0) / (time.monotonic() - t0))
            out["ratio_p50"].append(p(fl, 0.5) / p(sl, 0.5))
        info = client.query_info()
    finally:
        sub.undeclare()
        client.close()
        session.close()
        end_process(proc)
    res = {k: _median_spread(v) for k, v in out.items()}
    tick = info["output_tick"]
    res["stage_tick_lateness_p50_ms"] = (tick["lateness_p50_ms"],) * 3
    res["stage_tick_lateness_p99_ms"] = (tick["lateness_p99_ms"],) * 3
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    for name, fn in (("render", bench_render), ("pulses", bench_pulses), ("latency", bench_latency)):
        res = fn(args.reps)
        print(f"## {name}")
        for k, (med, lo, hi) in res.items():
            print(f"  {k:30} median {med:12.4g}   (reps {lo:.4g} .. {hi:.4g})")
    print(f"total {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
