"""Frames of the simulated camera written to disk: a dry-run source for a real camera driver.

    python -m daemon.sim.frames --out mark.avi --center 400.25 240.75 --count 30   # lossless FFV1 video
    python -m daemon.sim.frames --out frames/ --center 400.25 240.75 --count 10    # a folder of PNGs

The mark is rendered by ``daemon.sim.camera`` (the simulator's camera config: configs/sim.toml's
``[camera]``) at a known centre, so what vision then measures can be compared with it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from daemon.sim.camera import Camera, CameraConfig
from daemon.sim.stage import load_sim_config


def render_frames(count: int, center_px: tuple[float, float], config: CameraConfig | None = None,
                  seed: int = 1) -> list[np.ndarray]:
    cam = Camera(config or CameraConfig(), seed=seed)
    return [cam.render(center_px)[0] for _ in range(count)]


def write_frames(out: Path, frames: list[np.ndarray], fps: float = 30.0) -> Path:
    """A folder of PNGs when ``out`` has no suffix (or ends in /), else a lossless FFV1 video."""
    if out.suffix == "" or str(out).endswith("/"):
        out.mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(frames):
            cv2.imwrite(str(out / f"frame_{i:04d}.png"), f)
        return out
    h, w = frames[0].shape
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"FFV1"), fps, (w, h), False)
    if not writer.isOpened():
        raise SystemExit(f"cannot write {out} with FFV1 (try an .avi file)")
    for f in frames:
        writer.write(f)
    writer.release()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m daemon.sim.frames", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="a folder (PNG frames) or a video file (.avi, FFV1)")
    p.add_argument("--center", type=float, nargs=2, default=(400.25, 240.75), metavar=("X_PX", "Y_PX"))
    p.add_argument("--count", type=int, default=30)
    p.add_argument("--config", type=Path, help="simulation TOML whose [camera] renders the frames")
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args(argv)
    cfg = load_sim_config(a.config).camera if a.config else None
    out = write_frames(a.out, render_frames(a.count, tuple(a.center), cfg, a.seed))
    print(f"wrote {a.count} frames of the mark at {tuple(a.center)} px to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
