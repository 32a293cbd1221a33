"""Benchmark of the Rerun recorder: what ``log_tick`` costs the control thread, how fast the
background thread writes, and what a recording running next to a 33 Hz loop does to its wake-ups.

Each figure is the median of several repetitions, with the spread of the repetitions (the
machine's noise), and a ratio to a baseline measured in the same process:
- ``log_tick`` in the calling thread (the recorder's thread running, as in the daemon) against
  ``queue.Queue.put_nowait`` of the same record, and against one ``rr.Scalars`` logged directly
  in the calling thread (what the loop would pay per value if it logged itself);
- the background thread's throughput (ticks written per second, queue pre-filled, until
  ``close()`` has flushed) with JPEG images every 10th frame and with none, against the 33 Hz
  the loop produces;
- a 33 Hz absolute-deadline loop's wake-up lateness with a recorder fed by it, against the same
  loop with no recorder (the recorder's thread shares the GIL with the loop), and ``log_tick``
  in that loop against ``queue.put_nowait`` in the same loop (after a 30 ms sleep both run on
  cold caches, so they cost more than in a tight loop).

Frames are the simulated camera's 768 x 494 mono8 frames, ticks carry every field.

    python bench/recording.py [--reps 5] [--paced-s 3]
"""

from __future__ import annotations

import argparse
import os
import queue
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import rerun as rr  # noqa: E402
from rerun.chunk import RrdReader  # noqa: E402

from daemon.io.recording import Recorder, RerunConfig  # noqa: E402
from daemon.records import CommandRecord, TickRecord, VisionRecord  # noqa: E402
from daemon.sim.camera import Camera, CameraConfig  # noqa: E402

PERIOD_S = 0.03


def _median_spread(xs: list[float]) -> tuple[float, float, float]:
    return statistics.median(xs), min(xs), max(xs)


def _frames(n: int) -> list[np.ndarray]:
    cam = Camera(CameraConfig(), seed=1)
    return [cam.render((383.5 + 0.1 * i, 246.5))[0] for i in range(n)]


def _tick(i: int, image: np.ndarray | None) -> TickRecord:
    v = VisionRecord(frame_seq=i, found=True, reason="", center_px=(383.5 + 0.1 * i, 246.5), radius_px=53.3,
                     covariance_px2=((1e-5, 0.0), (0.0, 1e-5)), rms_residual_px=0.05, coverage=1.0,
                     n_edge_points=400, elapsed_ms=12.0)
    return TickRecord(tick=i, t_s=PERIOD_S * i, stamp_ns=time.time_ns(), lateness_ms=0.1, busy_ms=13.0, overruns=0,
                      mode="aligning", counts=(i, -i), position_um=(0.02 * i, -0.02 * i), output_v=(0.3, -0.3),
                      state_age_ms=4.0, frame_seq=i, image=image, vision=v, target_px=(383.5, 246.5),
                      error_um=(0.1, -0.1), estimate_um=(0.02 * i, -0.02 * i), estimate_sd_um=(0.003, 0.003),
                      command=CommandRecord(seq=i, op="pulse", vx=0.3, vy=-0.3, on_s=0.03, ttl_s=0.1))


def _config(tmp: str, name: str, **kw) -> RerunConfig:
    return RerunConfig(path=os.path.join(tmp, name), queue_max=1_000_000, blueprint=False, **kw)


def bench_caller(reps: int, tmp: str, n: int = 3000) -> dict[str, tuple[float, float, float]]:
    frames = _frames(10)
    records = [_tick(i, frames[i % 10]) for i in range(n)]
    ours, ours_p99, base_q, base_rr = [], [], [], []
    for r in range(reps):
        rec = Recorder(_config(tmp, f"caller{r}.rrd", image_every_n=10))
        t = []
        for rec_i in records:
            a = time.perf_counter()
            rec.log_tick(rec_i)
            t.append(time.perf_counter() - a)
        rec.close(timeout_s=120.0)
        ours.append(statistics.median(t) * 1e6)
        ours_p99.append(float(np.percentile(t, 99)) * 1e6)
        q: queue.Queue = queue.Queue(maxsize=n + 1)
        t = []
        for rec_i in records:
            a = time.perf_counter()
            q.put_nowait(rec_i)
            t.append(time.perf_counter() - a)
        base_q.append(statistics.median(t) * 1e6)
        stream = rr.RecordingStream("bench", batcher_config=rr.ChunkBatcherConfig(flush_tick=0.05))
        stream.set_sinks(rr.FileSink(os.path.join(tmp, f"direct{r}.rrd")))
        t = []
        for i in range(n):
            a = time.perf_counter()
            stream.log("loop/lateness_ms", rr.Scalars(0.1 * i))
            t.append(time.perf_counter() - a)
        stream.flush(timeout_sec=30.0)
        stream.disconnect()
        base_rr.append(statistics.median(t) * 1e6)
    return {"log_tick_us": _median_spread(ours), "log_tick_p99_us": _median_spread(ours_p99),
            "queue_put_us": _median_spread(base_q), "rr_scalar_us": _median_spread(base_rr)}


def bench_throughput(reps: int, tmp: str, n: int = 600) -> dict[str, tuple[float, float, float]]:
    frames = _frames(10)
    out: dict[str, list[float]] = {"jpeg10": [], "none": [], "raw10": [], "mb_per_min_jpeg10": []}
    for r in range(reps):
        for key, kw in (("jpeg10", {"image_every_n": 10}), ("none", {"image_every_n": 0}),
                        ("raw10", {"image_every_n": 10, "image_format": "raw"})):
            records = [_tick(i, frames[i % 10]) for i in range(n)]
            rec = Recorder(_config(tmp, f"tp_{key}{r}.rrd", **kw))
            a = time.perf_counter()
            for x in records:
                rec.log_tick(x)
            rec.close(timeout_s=300.0)
            dt = time.perf_counter() - a
            assert rec.logged == n and rec.dropped == 0
            out[key].append(n / dt)
            if key == "jpeg10":
                size = os.path.getsize(rec.path)
                out["mb_per_min_jpeg10"].append(size / 1e6 / (n * PERIOD_S / 60.0))
    return {k: _median_spread(v) for k, v in out.items()}


def _paced_loop(seconds: float, recorder: Recorder | None, frames: list[np.ndarray]) -> tuple[list[float], list[float]]:
    """A 33 Hz loop on absolute deadlines; returns (lateness ms per tick, log_tick µs per tick)."""
    lateness, cost = [], []
    n = int(seconds / PERIOD_S)
    q: queue.Queue = queue.Queue()
    start = time.perf_counter()
    for i in range(n):
        deadline = start + (i + 1) * PERIOD_S
        now = time.perf_counter()
        if deadline > now:
            time.sleep(deadline - now)
        lateness.append((time.perf_counter() - deadline) * 1e3)
        r = _tick(i, frames[i % len(frames)])
        a = time.perf_counter()
        if recorder is not None:
            recorder.log_tick(r)
        else:
            q.put_nowait(r)  # the baseline: a plain queue, nobody reading it
        cost.append((time.perf_counter() - a) * 1e6)
    return lateness, cost


def bench_paced(reps: int, tmp: str, seconds: float) -> dict[str, tuple[float, float, float]]:
    frames = _frames(10)
    out: dict[str, list[float]] = {"late_p50_rec": [], "late_p99_rec": [], "late_p50_none": [],
                                   "late_p99_none": [], "log_tick_us": [], "log_tick_p99_us": [], "put_us": [],
                                   "mb_per_min": [], "chunks_per_s": []}
    for r in range(reps):
        lat, cost = _paced_loop(seconds, None, frames)
        out["put_us"].append(float(np.percentile(cost, 50)))
        out["late_p50_none"].append(float(np.percentile(lat, 50)))
        out["late_p99_none"].append(float(np.percentile(lat, 99)))
        rec = Recorder(_config(tmp, f"paced{r}.rrd", image_every_n=10))
        lat, cost = _paced_loop(seconds, rec, frames)
        rec.close(timeout_s=60.0)
        assert rec.dropped == 0
        out["late_p50_rec"].append(float(np.percentile(lat, 50)))
        out["late_p99_rec"].append(float(np.percentile(lat, 99)))
        out["log_tick_us"].append(float(np.percentile(cost, 50)))
        out["log_tick_p99_us"].append(float(np.percentile(cost, 99)))
        out["mb_per_min"].append(os.path.getsize(rec.path) / 1e6 / (seconds / 60.0))
        out["chunks_per_s"].append(sum(1 for _ in RrdReader(rec.path).stream()) / seconds)
    return {k: _median_spread(v) for k, v in out.items()}


def _fmt(v: tuple[float, float, float], digits: int = 2) -> str:
    return f"{v[0]:.{digits}f} ({v[1]:.{digits}f}–{v[2]:.{digits}f})"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--paced-s", type=float, default=3.0, help="seconds of 33 Hz loop per repetition")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="nanoalign-bench-rec-") as tmp:
        c = bench_caller(args.reps, tmp)
        print("calling thread, tight loop of 3000 ticks (recorder thread running, JPEG every 10th frame):")
        print(f"  log_tick            p50 {_fmt(c['log_tick_us'])} µs, p99 {_fmt(c['log_tick_p99_us'])} µs")
        print(f"  queue.put_nowait    p50 {_fmt(c['queue_put_us'])} µs   ratio {c['log_tick_us'][0] / c['queue_put_us'][0]:.1f}x")
        print(f"  rr.Scalars direct   p50 {_fmt(c['rr_scalar_us'])} µs   ratio {c['log_tick_us'][0] / c['rr_scalar_us'][0]:.2f}x")
        t = bench_throughput(args.reps, tmp)
        print("background thread throughput (600 queued ticks until close() has flushed):")
        for k, label in (("none", "no images"), ("jpeg10", "JPEG every 10th frame"),
                         ("raw10", "raw every 10th frame")):
            print(f"  {label:26s} {_fmt(t[k], 0)} ticks/s = {t[k][0] * PERIOD_S:.1f}x the 33 Hz loop, "
                  f"{1e3 / t[k][0]:.2f} ms per tick")
        print(f"  size, JPEG every 10th frame, written as fast as possible: {_fmt(t['mb_per_min_jpeg10'], 1)} MB "
              "per minute of 33 Hz ticks (fewer, larger chunks than in real time)")
        p = bench_paced(args.reps, tmp, args.paced_s)
        print(f"33 Hz absolute-deadline loop, {args.paced_s:g} s per repetition:")
        print(f"  wake-up lateness without recorder  p50 {_fmt(p['late_p50_none'], 3)} ms, p99 {_fmt(p['late_p99_none'], 3)} ms")
        print(f"  wake-up lateness with recorder     p50 {_fmt(p['late_p50_rec'], 3)} ms, p99 {_fmt(p['late_p99_rec'], 3)} ms")
        print(f"  log_tick at 33 Hz                  p50 {_fmt(p['log_tick_us'])} µs, p99 {_fmt(p['log_tick_p99_us'])} µs")
        print(f"  recording size in real time, JPEG every 10th frame: {_fmt(p['mb_per_min'], 1)} MB per minute, "
              f"{_fmt(p['chunks_per_s'], 0)} chunks per second")
        print(f"  queue.put_nowait at 33 Hz          p50 {_fmt(p['put_us'])} µs   ratio {p['log_tick_us'][0] / p['put_us'][0]:.1f}x")


if __name__ == "__main__":
    main()
