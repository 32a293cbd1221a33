"""The simulated camera: ground truth, polarity, crosses, partial marks, noise, reproducibility."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.sim.camera import Camera, CameraConfig, edge_profile

CLEAN = CameraConfig(read_noise=0.0, shot_noise_gain=0.0, illumination_falloff=0.0)


def _centroid(img: np.ndarray, background: float) -> tuple[float, float, float]:
    w = np.abs(background - img.astype(float))
    ys, xs = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    return (w * xs).sum() / w.sum(), (w * ys).sum() / w.sum(), w.sum()


@settings(max_examples=25, deadline=None)
@given(st.floats(150, 600), st.floats(100, 390), st.sampled_from(["dark", "bright"]),
       st.sampled_from([0.0, 0.7, 2.0]))
def test_rendered_centroid_is_the_truth(x: float, y: float, polarity: str, blur: float) -> None:
    cam = Camera(dataclasses.replace(CLEAN, polarity=polarity, blur_sigma_px=blur), seed=0)
    img, truth = cam.render((x, y))
    bg = 190.0 if polarity == "dark" else 40.0
    cx, cy, mass = _centroid(img, bg)
    assert truth.center_px == (x, y)
    cov, (rows, cols) = cam.coverage((x, y))
    ys, xs = np.mgrid[rows, cols]
    # exact pixel-area coverage: only the edge curvature is neglected
    assert (cov * xs).sum() / cov.sum() == pytest.approx(x, abs=3e-4)
    assert (cov * ys).sum() / cov.sum() == pytest.approx(y, abs=3e-4)
    assert cx == pytest.approx(x, abs=5e-3) and cy == pytest.approx(y, abs=5e-3)
    assert mass / 150.0 == pytest.approx(np.pi * truth.radius_px**2, rel=3e-3)


def test_cross_centroid_and_area() -> None:
    cfg = dataclasses.replace(CLEAN, mark="cross")
    cam = Camera(cfg, seed=0)
    cov, (rows, cols) = cam.coverage((301.25, 222.75))
    ys, xs = np.mgrid[rows, cols]
    # the coverage (before 8-bit rounding) is exact for the axis-aligned cross
    assert (cov * xs).sum() / cov.sum() == pytest.approx(301.25, abs=1e-8)
    assert (cov * ys).sum() / cov.sum() == pytest.approx(222.75, abs=1e-8)
    img, truth = cam.render((301.25, 222.75))
    cx, cy, mass = _centroid(img, 190.0)
    # noise-free 8-bit rounding is coherent along the bars: a few thousandths of a pixel
    assert (cx, cy) == pytest.approx((301.25, 222.75), abs=6e-3)
    s = cfg.optics_um_per_px
    arm, width = cfg.cross_arm_um / s, cfg.cross_width_um / s
    assert mass / 150.0 == pytest.approx(2 * arm * width - width**2, rel=2e-3)


def test_edge_profile_is_a_smooth_symmetric_step() -> None:
    u = np.linspace(-15, 15, 601)
    for sigma in (0.0, 0.5, 2.0):
        p = edge_profile(u, sigma)
        assert p[0] == pytest.approx(0.0, abs=1e-6) and p[-1] == pytest.approx(1.0, abs=1e-6)
        assert np.all(np.diff(p) >= -1e-12)
        np.testing.assert_allclose(p + p[::-1], 1.0, atol=1e-6)


def test_partial_mark_is_clipped_by_the_frame() -> None:
    cam = Camera(CLEAN, seed=0)
    img, truth = cam.render((10.0, 246.5))  # most of the disk left of the frame
    assert img.shape == (494, 768)
    dark = img < 115
    assert dark[:, 0].any() and not dark[:, 80:].any()
    img, _ = cam.render((-500.0, -500.0))  # entirely outside: a blank frame
    assert img.min() == img.max() == 190


def test_noise_levels_and_bit_for_bit_reproducibility() -> None:
    cfg = CameraConfig(read_noise=5.0, shot_noise_gain=0.0, illumination_falloff=0.0)
    a = Camera(cfg, seed=9).render((383.5, 246.5))[0]
    b = Camera(cfg, seed=9).render((383.5, 246.5))[0]
    c = Camera(cfg, seed=10).render((383.5, 246.5))[0]
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    patch = a[:100, :100].astype(float)  # far from the mark: background + read noise
    assert patch.mean() == pytest.approx(190.0, abs=0.3)
    assert patch.std() == pytest.approx(5.0, rel=0.05)


def test_dust_changes_the_edge_and_vibration_moves_the_truth() -> None:
    clean = Camera(CLEAN, seed=1).render((383.5, 246.5))[0]
    dusty = Camera(dataclasses.replace(CLEAN, dust_count=4), seed=1).render((383.5, 246.5))[0]
    assert (clean != dusty).sum() > 20
    cam = Camera(dataclasses.replace(CLEAN, vibration_sd_px=0.5), seed=2)
    centres = np.array([cam.render((383.5, 246.5))[1].center_px for _ in range(200)])
    assert centres.std(axis=0) == pytest.approx([0.5, 0.5], rel=0.2)


def test_illumination_falloff_darkens_the_corners() -> None:
    img = Camera(dataclasses.replace(CLEAN, illumination_falloff=0.3), seed=0).render((-999.0, -999.0))[0]
    assert img[0, 0] == pytest.approx(190 * 0.7, abs=1.0)
    assert img[247, 384] == pytest.approx(190, abs=1.0)
