"""Interleaved timing of ``find_fiducial`` against an earlier revision of the vision code and
HOUGH_GRADIENT, in one process, one thread.

    .venv/bin/python bench/vision_speed.py --before 160c0b9 "sim:read noise 2" "model:R 53 (paper's hole)"

The earlier revision's ``daemon/vision`` is read from git (``git show REV:path``) into a
temporary package with its imports renamed, so both run side by side on the same frames
(``bench/vision.py``'s conditions and seeds, "sim:" or "model:" before the name). Per frame
and repetition: Hough, then the two versions, the order alternated from call to call (the
second call of a frame runs on warm caches; alternating per repetition only favoured one
version when the repetitions were odd in number); reported: medians of the calls, medians of the per-frame ratios, and the
fastest call of each (the closest to an idle machine), with the load average.
"""

from __future__ import annotations

import argparse
import importlib
import statistics
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import vision as bv

from daemon.vision import VisionConfig, find_fiducial


def _earlier(rev: str, where: Path):
    """``daemon.vision`` at ``rev`` as the package ``vision_before`` under ``where``."""
    names = subprocess.run(["git", "-C", str(ROOT), "ls-tree", "--name-only", f"{rev}:daemon/vision"],
                           check=True, capture_output=True, text=True).stdout.split()
    pkg = where / "vision_before"
    pkg.mkdir()
    for name in names:
        if name.endswith(".py"):
            text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:daemon/vision/{name}"],
                                  check=True, capture_output=True, text=True).stdout
            (pkg / name).write_text(text.replace("daemon.vision", "vision_before"))
    sys.path.insert(0, str(where))
    return importlib.import_module("vision_before")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("conditions", nargs="+", help='"sim:NAME" or "model:NAME" (bench/vision.py)')
    ap.add_argument("--before", required=True, help="git revision of the earlier vision code")
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        old = _earlier(args.before, Path(tmp))
        print("load average", " ".join(Path("/proc/loadavg").read_text().split()[:3]))
        for spec in args.conditions:
            model, name = spec.split(":", 1)
            seed = 1 + zlib.crc32(f"{model}/{name}".encode()) % 100_000
            if model == "sim":
                frames, _, mark = bv.sim_frames(name, args.n, seed)
            else:
                frames, _, mark = bv.model_frames(bv.MODEL_CONDITIONS[name], args.n, seed)
            cfg, old_cfg = VisionConfig(mark=mark), old.VisionConfig(mark=mark)
            t_old, t_new, t_hough, r_old, r_hough = [], [], [], [], []
            for rep in range(args.reps):
                for i, (img, _, radius) in enumerate(frames):
                    im8 = img if img.dtype == np.uint8 else (img >> 4).astype(np.uint8)
                    t = time.perf_counter()
                    bv.hough(im8, radius, cv2.HOUGH_GRADIENT)
                    h = time.perf_counter() - t
                    calls = [(old.find_fiducial, old_cfg), (find_fiducial, cfg)]
                    took = []
                    flip = (rep + i) % 2  # alternated per frame: each version first on half the calls
                    for fn, c in calls if flip else calls[::-1]:
                        t = time.perf_counter()
                        fn(img, c)
                        took.append(time.perf_counter() - t)
                    o, n = took if flip else took[::-1]
                    t_old.append(o)
                    t_new.append(n)
                    t_hough.append(h)
                    r_old.append(n / o)
                    r_hough.append(n / h)

            def ms(x: list[float]) -> float:
                return statistics.median(x) * 1e3

            print(f"{spec}: median {ms(t_new):.3f} ms (before {ms(t_old):.3f}, Hough {ms(t_hough):.3f}); per frame "
                  f"now/before {statistics.median(r_old):.2f}, now/Hough {statistics.median(r_hough):.2f}; fastest "
                  f"{min(t_new) * 1e3:.3f} ms (before {min(t_old) * 1e3:.3f}, Hough {min(t_hough) * 1e3:.3f})", flush=True)
        print("load average", " ".join(Path("/proc/loadavg").read_text().split()[:3]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
