"""The compiled kernels (numba) against the numpy path on the same frames: the same answers.

The pipeline picks its path once, at import (``daemon.vision._kernels.ENABLED``); here both run
in one process by switching that flag, with the caches that hold computed tables cleared in
between so that each path builds its own.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from daemon.sim.camera import Camera, CameraConfig
from daemon.vision import VisionConfig, _kernels, find_fiducial, noise
from daemon.vision.track import track_circle

pytestmark = pytest.mark.skipif(not _kernels.ENABLED, reason=f"compiled kernels off: {_kernels.WHY_NOT}")

ROOT = Path(__file__).resolve().parents[2]


def _frames() -> list[tuple[str, np.ndarray]]:
    """Frames that take every branch the kernels cover: both polarities, dust, a mark cut by
    the frame, a strip over the mark (RANSAC seed), uneven light, a large and a small mark,
    and the frame kinds (mono8, mono16, float, colour)."""
    out = []
    cases = {
        "dark": ({}, None),
        "bright": (dict(polarity="bright"), None),
        "noise 10, blur 3": (dict(read_noise=10.0, blur_sigma_px=3.0), None),
        "dust": (dict(dust_count=8), None),
        "uneven light": (dict(illumination_falloff=0.5, illumination_tilt=(0.4, -0.3)), None),
        "cut by the frame": ({}, (30.0, 240.0)),
        "large": (dict(mark_diameter_um=60.0), None),
        "small": (dict(mark_diameter_um=6.0), None),
    }
    for name, (overrides, where) in cases.items():
        cfg = dataclasses.replace(CameraConfig(), **overrides)
        cam = Camera(cfg, 11)
        rng = np.random.default_rng(len(name))
        for _ in range(3):
            c = where or (rng.uniform(200.0, 560.0), rng.uniform(150.0, 340.0))
            img, _ = cam.render((c[0] + rng.uniform(-1, 1), c[1] + rng.uniform(-1, 1)))
            out.append((name, img))
    img = out[0][1]
    covered = img.copy()
    covered[:, 370:392] = 200  # a bright strip across the mark: the outline is no circle
    out += [("covered", covered), ("mono16", img.astype(np.uint16) * 16), ("float", img.astype(np.float32) / 255.0),
            ("colour", np.repeat(img[:, :, None], 3, axis=2))]
    return out


FRAMES = _frames()


def _both(fn, monkeypatch: pytest.MonkeyPatch):  # noqa: ANN001, ANN202
    """``fn()`` with the kernels, then with numpy (each with the tables rebuilt)."""
    noise.spoke_window_kernels.cache_clear()
    compiled = fn()
    monkeypatch.setattr(_kernels, "ENABLED", False)
    noise.spoke_window_kernels.cache_clear()
    try:
        plain = fn()
    finally:
        monkeypatch.setattr(_kernels, "ENABLED", True)
        noise.spoke_window_kernels.cache_clear()
    return compiled, plain


def _same(a, b) -> None:  # noqa: ANN001
    assert a.found == b.found and a.reason == b.reason
    if a.found:
        assert np.abs(np.subtract(a.center_px, b.center_px)).max() <= 1e-6
        assert abs(a.radius_px - b.radius_px) <= 1e-6
        # relative to the covariance's scale (an off-diagonal term may be a rounding of zero)
        assert np.abs(a.covariance - b.covariance).max() <= 1e-5 * np.abs(b.covariance).max()
        assert a.n_edge_points == b.n_edge_points
        assert a.blur_sigma_px == pytest.approx(b.blur_sigma_px, rel=1e-9)


@pytest.mark.parametrize("k", range(len(FRAMES)), ids=[f"{n}-{i}" for i, (n, _) in enumerate(FRAMES)])
def test_compiled_and_numpy_paths_agree(k: int, monkeypatch: pytest.MonkeyPatch) -> None:
    img = FRAMES[k][1]
    a, b = _both(lambda: find_fiducial(img, VisionConfig()), monkeypatch)
    assert a.found, a.reason
    _same(a, b)


def test_compiled_and_numpy_trackers_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    cam = Camera(CameraConfig(), 5)
    rng = np.random.default_rng(5)
    c = np.array([384.0, 247.0])
    last = find_fiducial(cam.render(tuple(c))[0])
    for _ in range(12):
        c += rng.uniform(-5.0, 5.0, 2)  # some moves need the re-centred second pass
        img = cam.render(tuple(c))[0]
        a, b = _both(lambda: track_circle(img, last), monkeypatch)
        assert a.found, a.reason
        _same(a, b)
        last = a


def test_refusals_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    for img in (np.full((120, 160), 77, np.uint8), np.zeros((494, 768), np.float32),
                np.random.default_rng(1).integers(0, 256, (200, 300)).astype(np.uint8)):
        a, b = _both(lambda: find_fiducial(img), monkeypatch)
        assert a.found == b.found and a.reason == b.reason


def test_environment_variable_forces_numpy() -> None:
    env = {**os.environ, "NANOALIGN_NO_JIT": "1", "PYTHONPATH": str(ROOT)}
    code = "from daemon.vision import _kernels, find_fiducial; import numpy as np; " \
           "r = find_fiducial(np.zeros((100, 100), np.uint8)); print(_kernels.ENABLED, _kernels.WHY_NOT)"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False NANOALIGN_NO_JIT is set"
