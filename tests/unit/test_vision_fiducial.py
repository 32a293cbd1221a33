"""find_fiducial on simulated frames (loose bounds; the tight figures are bench/vision.py's)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from daemon.errors import ConfigError
from daemon.sim.camera import Camera, CameraConfig
from daemon.vision import TargetPoint, VisionConfig, find_fiducial, teach_target

BOUND_PX = 0.05


def frames(n: int, seed: int = 0, **overrides: object) -> list:
    cfg = dataclasses.replace(CameraConfig(), **overrides)
    cam = Camera(cfg, seed)
    rng = np.random.default_rng(seed + 7)
    m = 80.0
    return [cam.render((rng.uniform(m, cfg.width_px - 1 - m), rng.uniform(m, cfg.height_px - 1 - m))) for _ in range(n)]


CONDITIONS = {
    "default (dark)": {},
    "bright": dict(polarity="bright"),
    "noise 10": dict(read_noise=10.0),
    "blur 3": dict(blur_sigma_px=3.0),
    "dust": dict(dust_count=8),
    "uneven light": dict(illumination_falloff=0.5, illumination_tilt=(0.4, -0.3)),
}


@pytest.mark.parametrize("name", list(CONDITIONS))
def test_centre_within_loose_bound(name: str) -> None:
    for img, truth in frames(4, seed=len(name), **CONDITIONS[name]):
        r = find_fiducial(img)
        assert r.found, r.reason
        assert np.hypot(*np.subtract(r.center_px, truth.center_px)) < BOUND_PX
        assert r.radius_px == pytest.approx(truth.radius_px, abs=0.2)
        assert r.polarity == CONDITIONS[name].get("polarity", "dark")
        cov = r.covariance
        assert cov.shape == (2, 2) and np.all(np.linalg.eigvalsh(cov) > 0)
        assert r.n_edge_points > 100 and 0 < r.rms_residual_px < 0.5
        # the visible, used fraction of the circumference: all of it but a speck's spokes
        assert 0.75 <= r.coverage <= 1.0


@pytest.mark.parametrize("overrides", [dict(read_noise=5.0), dict(blur_sigma_px=2.0, read_noise=3.0)])
def test_covariance_is_calibrated(overrides: dict) -> None:
    # e' Sigma^-1 e is chi-square with 2 degrees of freedom when the covariance is honest: its
    # mean over 60 frames is 2 +- 0.26; an optimistic or pessimistic covariance by ~1.4x fails
    nees = []
    for img, truth in frames(60, seed=21, **overrides):
        r = find_fiducial(img)
        assert r.found, r.reason
        e = np.subtract(r.center_px, truth.center_px)
        nees.append(float(e @ np.linalg.solve(r.covariance, e)))
    assert 1.4 <= np.mean(nees) <= 2.8


def test_polarity_can_be_forced() -> None:
    img, truth = frames(1, seed=3)[0]
    r = find_fiducial(img, VisionConfig(polarity="dark"))
    assert r.found and np.hypot(*np.subtract(r.center_px, truth.center_px)) < BOUND_PX
    assert not find_fiducial(img, VisionConfig(polarity="bright")).found


@pytest.mark.parametrize("side", ["left", "right", "top", "bottom"])
def test_partial_mark(side: str) -> None:
    cam = Camera(CameraConfig(), 11)
    r0 = cam.radius_px
    d = r0 * np.cos(np.pi * 0.35) - 0.5  # 35 % of the edge outside the frame
    w, h = 767.0, 493.0
    centre = {"left": (d, 240.3), "right": (w - d, 240.3), "top": (383.2, d), "bottom": (383.2, h - d)}[side]
    img, truth = cam.render(centre)
    r = find_fiducial(img)
    assert r.found, r.reason
    assert np.hypot(*np.subtract(r.center_px, truth.center_px)) < BOUND_PX
    assert r.coverage == pytest.approx(0.63, abs=0.05)


def test_cross() -> None:
    for img, truth in frames(3, seed=5, mark="cross"):
        r = find_fiducial(img, VisionConfig(mark="cross"))
        assert r.found, r.reason
        assert r.mark == "cross"
        assert np.hypot(*np.subtract(r.center_px, truth.center_px)) < BOUND_PX
        assert np.all(np.linalg.eigvalsh(r.covariance) > 0)


def rotated_cross(centre: tuple[float, float], angle_rad: float, rng: np.random.Generator, blur_px: float = 1.0) -> np.ndarray:
    """A dark cross (bars 17.2 x 103.4 px) rotated by ``angle_rad``: the Gaussian-blurred union of
    the bars, integrated over each pixel by 4 x 4 sub-samples, read noise 2, 8 bit."""
    from scipy.special import ndtr

    cx, cy = centre
    x0, y0 = int(cx) - 70, int(cy) - 70
    ys, xs = np.mgrid[y0 : y0 + 140, x0 : x0 + 140].astype(float)
    c, s = np.cos(angle_rad), np.sin(angle_rad)

    def band(t: np.ndarray, half: float) -> np.ndarray:
        return ndtr((t + half) / blur_px) - ndtr((t - half) / blur_px)

    cover = np.zeros_like(xs)
    for dy in (np.arange(4) + 0.5) / 4 - 0.5:
        for dx in (np.arange(4) + 0.5) / 4 - 0.5:
            x, y = xs + dx - cx, ys + dy - cy
            along, across = x * c + y * s, -x * s + y * c
            cover += band(across, 8.6) * band(along, 51.7) + band(along, 8.6) * band(across, 51.7)
            cover -= band(across, 8.6) * band(along, 8.6)
    img = np.full((494, 768), 190.0)
    img[y0 : y0 + 140, x0 : x0 + 140] -= 150.0 * cover / 16.0
    img += rng.normal(0.0, 2.0, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("degrees", [0.0, 2.0, 10.0, 30.0, 44.0, -25.0])
def test_rotated_cross(degrees: float) -> None:
    rng = np.random.default_rng(int(degrees) + 50)
    for _ in range(2):
        centre = (rng.uniform(150, 600), rng.uniform(150, 340))
        r = find_fiducial(rotated_cross(centre, np.radians(degrees), rng), VisionConfig(mark="cross"))
        assert r.found, r.reason
        assert np.hypot(*np.subtract(r.center_px, centre)) < BOUND_PX
        assert np.all(np.linalg.eigvalsh(r.covariance) > 0)


def test_sharp_cross() -> None:
    # edges sharper than a pixel: the model integrates each pixel's box
    for img, truth in frames(3, seed=6, mark="cross", blur_sigma_px=0.2):
        r = find_fiducial(img, VisionConfig(mark="cross"))
        assert r.found, r.reason
        assert np.hypot(*np.subtract(r.center_px, truth.center_px)) < 0.02
        assert 0.1 < r.blur_sigma_px < 0.4


def test_cross_with_dust_on_its_edges() -> None:
    import cv2

    rng = np.random.default_rng(9)
    for img, truth in frames(3, seed=8, mark="cross"):
        img = img.copy()
        cx, cy = truth.center_px
        for _ in range(4):  # dark and bright specks on the arms' long edges
            s, side = rng.uniform(14, 48) * rng.choice([-1, 1]), rng.choice([-1, 1]) * 8.6
            x, y = (cx + s, cy + side) if rng.random() < 0.5 else (cx + side, cy + s)
            cv2.circle(img, (int(round(x)), int(round(y))), 2, int(rng.choice([40, 190])), -1)
        r = find_fiducial(img, VisionConfig(mark="cross"))
        assert r.found, r.reason
        assert np.hypot(*np.subtract(r.center_px, truth.center_px)) < BOUND_PX


def test_intermediates_are_kept_on_request() -> None:
    img, _ = frames(1, seed=2)[0]
    plain = find_fiducial(img)
    r = find_fiducial(img, keep_intermediates=True)
    assert plain.intermediates is None
    it = r.intermediates
    assert it is not None and r.center_px == plain.center_px
    small = it.coarse.decimated.shape
    for im in (it.coarse.stretched, it.coarse.binary, it.coarse.cleaned, it.coarse.flattened):
        assert im.shape == small
    assert len(it.passes) == 1 + VisionConfig().refinements
    assert it.passes[-1].inliers.sum() == r.n_edge_points


def _blank() -> np.ndarray:
    cam = Camera(dataclasses.replace(CameraConfig(), mark_diameter_um=1e-3), 1)
    return cam.render((-500.0, -500.0))[0]


def test_blank_frame_not_found() -> None:
    r = find_fiducial(_blank())
    assert not r.found and "no mark" in r.reason
    assert np.isnan(r.center_px[0])


def test_two_marks_not_found() -> None:
    cam = Camera(CameraConfig(), 2)
    a, _ = cam.render((200.0, 240.0))
    b, _ = cam.render((560.0, 240.0))
    r = find_fiducial(np.minimum(a, b))
    assert not r.found and "2 mark-like regions" in r.reason


def test_mark_mostly_outside_not_found() -> None:
    cam = Camera(CameraConfig(), 3)
    d = cam.radius_px * np.cos(np.pi * 0.7)  # 70 % of the edge outside
    img, _ = cam.render((d, 240.0))
    r = find_fiducial(img)
    assert not r.found and r.reason


def test_wrong_shape_not_found_as_a_circle() -> None:
    img, _ = frames(1, seed=4, mark="cross")[0]
    r = find_fiducial(img)  # configured for circles
    assert not r.found and r.reason


def test_frames_that_cannot_be_used_are_refused_with_a_reason() -> None:
    for bad, words in [
        (np.zeros((10, 10), np.uint8), "too small"),
        (np.zeros((100, 100, 2), np.uint8), "shape"),
        (np.zeros((0, 0), np.uint8), "too small"),
        (np.full((100, 100), np.nan, np.float32), "no finite pixel"),
        (np.zeros((100, 100), np.complex64), "numbers"),
        (np.zeros((4, 100, 100)), "shape"),
    ]:
        r = find_fiducial(bad)
        assert not r.found and words in r.reason, (bad.shape, bad.dtype, r.reason)


def test_config_errors_name_the_field() -> None:
    with pytest.raises(ConfigError, match="vision.polarity"):
        VisionConfig(polarity="grey")
    with pytest.raises(ConfigError, match="vision.decimation"):
        VisionConfig(decimation=0)
    with pytest.raises(ConfigError, match="max_radius_px"):
        VisionConfig(min_radius_px=50.0, max_radius_px=40.0)


def test_teach_target_from_reference_images() -> None:
    cam = Camera(CameraConfig(), 9)
    shots = [cam.render((400.25, 250.75)) for _ in range(3)]
    taught = teach_target([img for img, _ in shots])
    assert taught.target is not None, taught.reason
    assert taught.target.center_px == pytest.approx((400.25, 250.75), abs=0.02)
    assert taught.target.n_images == 3
    assert 0 < taught.target.covariance_px2[0][0] < 1e-3
    single = teach_target(shots[0][0])
    assert single.target is not None and single.target.n_images == 1
    failed = teach_target([shots[0][0], _blank()])
    assert failed.target is None and "reference image 1" in failed.reason


def test_configured_target() -> None:
    t = TargetPoint((383.5, 246.5))
    assert t.n_images == 0 and t.covariance_px2 == ((0.0, 0.0), (0.0, 0.0))
    with pytest.raises(ValueError, match="center_px"):
        TargetPoint((float("nan"), 1.0))
