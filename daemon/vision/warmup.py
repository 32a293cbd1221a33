"""Compiling the vision kernels before they are needed: ``warm()``, called by the daemon before
its loop runs (``daemon.loop.run_loop``), so that no tick pays for a compile."""

from __future__ import annotations

import time

import numpy as np

from daemon.vision import _kernels
from daemon.vision.fiducial import find_fiducial
from daemon.vision.fit import fit_circle_ransac
from daemon.vision.track import track_circle

_WARMED = False


def warm() -> float:
    """Compile (or load from the cache) every kernel of ``_kernels`` by running the circle
    pipeline and the tracker on synthetic frames of each kind (mono8, float, mono16) and the
    RANSAC seed on an arc; returns the seconds it took (0 when already done in this process,
    or on the numpy path). Should a kernel fail to compile, the numpy path is used from then
    on (``_kernels.WHY_NOT`` says why)."""
    global _WARMED
    if not _kernels.ENABLED or _WARMED:
        return 0.0
    t = time.perf_counter()
    try:
        yy, xx = np.mgrid[0:240, 0:320]
        disk = np.hypot(xx - 161.3, yy - 119.6) < 50.0
        u8 = (np.where(disk, 40, 180) + np.add.outer(np.arange(240), np.arange(320)) % 5).astype(np.uint8)
        for frame in (u8, u8.astype(np.float32) / 255.0, u8.astype(np.uint16) * 16):
            res = find_fiducial(frame)
            if res.found and frame.dtype == np.uint8:
                track_circle(frame, res)
        th = np.linspace(0.0, 5.0, 40)
        fit_circle_ransac(np.stack([10.0 * np.cos(th), 10.0 * np.sin(th)], axis=1), 1.5, (5.0, 20.0))
    except Exception as exc:  # noqa: BLE001 - a kernel that cannot compile: numpy it is
        _kernels.ENABLED = False
        _kernels.WHY_NOT = f"a kernel failed to compile ({type(exc).__name__}: {exc})"
    _WARMED = True
    return time.perf_counter() - t
