"""ROI tracking against the full-frame search, in one process: time per frame and precision.

    .venv/bin/python bench/track.py                   # 300 frames, 5 repetitions
    .venv/bin/python bench/track.py --frames 1000 --move-um 1.4
    .venv/bin/python bench/track.py --move-um 0.5 --before 160c0b9   # and an earlier tracker

Frames from the simulated camera (default: the paper's mark, read noise 2, blur 1) with the
stage moved between frames by up to ``--move-um`` per axis (1.4 µm: the largest pulse of
Table 1); the tracker is given the previous frame's result, as in the daemon. Time per frame:
median over the frames of each repetition, then the median and range over repetitions, for
``find_fiducial`` on the whole frame and ``track_circle``, timed alternately on the same
frames (so load affects both alike); the ratio is per repetition. Precision: RMS of (centre -
truth) per axis over all frames, for both.
"""

from __future__ import annotations

import argparse
import importlib
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from daemon.sim import SimulatedStage  # noqa: E402
from daemon.vision import find_fiducial  # noqa: E402
from daemon.vision.config import VisionConfig  # noqa: E402
from daemon.vision.track import track_circle  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--move-um", type=float, default=1.4)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--before", help="also time the tracker of this git revision (interleaved, same frames)")
    args = ap.parse_args()
    before = None
    if args.before:
        import tempfile

        from vision_speed import _earlier  # bench/vision_speed.py

        tmp = tempfile.TemporaryDirectory()
        before = importlib.import_module(_earlier(args.before, Path(tmp.name)).__name__ + ".track")
    cfg = VisionConfig()
    stage = SimulatedStage.from_config(None, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    frames = []
    pos = np.zeros(2)
    for _ in range(args.frames):
        pos = np.clip(pos + rng.uniform(-args.move_um, args.move_um, 2), -3.0, 3.0)
        stage.set_true_position(*pos)
        frames.append(stage.frame())
    last0 = find_fiducial(frames[0][0], cfg)
    runs = []
    err_full, err_track, lost = [], [], 0
    t_before, r_before = [], []
    for rep in range(args.repeats):
        t_full, t_track = [], []
        last = last0
        last_b = last0
        for img, truth in frames:
            a = time.perf_counter()
            full = find_fiducial(img, cfg)
            b = time.perf_counter()
            tr = track_circle(img, last, cfg)
            c = time.perf_counter()
            t_full.append(b - a)
            t_track.append(c - b)
            if before is not None:
                d = time.perf_counter()
                tb = before.track_circle(img, last_b, before.VisionConfig())
                t_before.append(time.perf_counter() - d)
                r_before.append((c - b) / t_before[-1])
                last_b = tb if tb.found else full
            if rep == 0:
                err_full.append(np.subtract(full.center_px, truth.center_px))
                if tr.found:
                    err_track.append(np.subtract(tr.center_px, truth.center_px))
                else:
                    lost += 1
            last = tr if tr.found else full
        runs.append((statistics.median(t_full) * 1e3, statistics.median(t_track) * 1e3))
    full_ms = [r[0] for r in runs]
    track_ms = [r[1] for r in runs]
    ratio = [r[1] / r[0] for r in runs]
    ef, et = np.asarray(err_full), np.asarray(err_track)
    load = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    print(f"# ROI tracking vs full search: {args.frames} frames, moves up to ±{args.move_um} µm per axis, "
          f"{args.repeats} repetitions; load average {load}; {os.cpu_count()} CPUs")
    print(f"full-frame find_fiducial: median {statistics.median(full_ms):.3f} ms per frame "
          f"(repetitions {min(full_ms):.3f}-{max(full_ms):.3f})")
    print(f"track_circle:             median {statistics.median(track_ms):.3f} ms per frame "
          f"(repetitions {min(track_ms):.3f}-{max(track_ms):.3f})")
    print(f"ratio track / full:       median {statistics.median(ratio):.3f} (repetitions {min(ratio):.3f}-{max(ratio):.3f})")
    print(f"precision, RMS of centre - truth (x, y) px: full {np.sqrt((ef**2).mean(0)).round(4).tolist()}, "
          f"tracked {np.sqrt((et**2).mean(0)).round(4).tolist()}; tracking refused on {lost} of {args.frames} frames "
          f"(then the full search)")
    if before is not None:
        print(f"tracker of {args.before}:    median {statistics.median(t_before) * 1e3:.3f} ms per frame; this / that, "
              f"per frame: median {statistics.median(r_before):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
