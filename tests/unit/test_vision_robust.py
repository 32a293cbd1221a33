"""find_fiducial beyond the simulated camera: frames from the independent image model
(bench/imagemodel.py: defocus-disk blur, shot noise, vignetting), marks of any size, cut by the
frame, covered, low contrast, either polarity, and frames of any shape and dtype."""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import imagemodel as M  # noqa: E402

from daemon.vision import VisionConfig, find_fiducial  # noqa: E402

BOUND_PX = 0.05


def err(r, scene: M.Scene) -> float:  # noqa: ANN001
    return float(np.hypot(*np.subtract(r.center_px, scene.center_px)))


def shot(scene: M.Scene, seed: int) -> np.ndarray:
    return M.render(scene, np.random.default_rng(seed))


@pytest.mark.parametrize("radius", [180.0, 215.0, 245.0])
def test_large_marks(radius: float) -> None:
    # a mark up to half the frame: the coarse region only seeds the fit, the limits apply to it
    rng = np.random.default_rng(int(radius))
    s = M.Scene(center_px=(rng.uniform(370, 400), rng.uniform(240, 253)), radius_px=radius)
    r = find_fiducial(shot(s, 1))
    assert r.found, r.reason
    assert err(r, s) < BOUND_PX
    assert r.radius_px == pytest.approx(radius, abs=0.3)


def test_radius_limits_apply_to_the_fitted_circle() -> None:
    s = M.Scene(center_px=(383.2, 246.7), radius_px=120.0)
    img = shot(s, 2)
    assert find_fiducial(img, VisionConfig(max_radius_px=130.0)).found
    r = find_fiducial(img, VisionConfig(max_radius_px=100.0))
    assert not r.found and "radius 120" in r.reason


@pytest.mark.parametrize("side", ["left", "right", "top", "bottom"])
def test_mark_cut_by_each_frame_edge(side: str) -> None:
    s = M.small_scene(np.random.default_rng(3), radius_px=30.0)
    d = 30.0 * math.cos(math.pi * 0.3) - 0.5  # 30 % of the circumference outside
    w, h = s.width_px - 1, s.height_px - 1
    centre = {"left": (d, 60.3), "right": (w - d, 60.3), "top": (80.2, d), "bottom": (80.2, h - d)}[side]
    s = dataclasses.replace(s, center_px=centre)
    r = find_fiducial(shot(s, 4))
    assert r.found, r.reason
    assert err(r, s) < BOUND_PX
    assert 0.55 <= r.coverage <= 0.72


def test_mostly_outside_is_refused_with_a_reason() -> None:
    s = M.small_scene(np.random.default_rng(5), radius_px=30.0)
    s = dataclasses.replace(s, center_px=(30.0 * math.cos(math.pi * 0.65), 60.0))  # 65 % outside
    r = find_fiducial(shot(s, 6))
    assert not r.found and r.reason


@pytest.mark.parametrize("level", ["mark", "middle", "bright"])
def test_mark_covered_by_a_straight_structure(level: str) -> None:
    rng = np.random.default_rng(7)
    for k in range(2):
        s = M.Scene(center_px=(rng.uniform(150, 600), rng.uniform(120, 370)), radius_px=60.0)
        ang, dist, _, width = M.occluder_for(rng, s, 0.2)
        lv = {"mark": s.mark_level, "middle": 0.5 * (s.mark_level + s.background_level), "bright": 220.0}[level]
        s = dataclasses.replace(s, occluder=(ang, dist, lv, width))
        r = find_fiducial(shot(s, 8 + k))
        assert r.found, r.reason
        assert err(r, s) < BOUND_PX
        assert r.coverage < 0.85  # the covered fifth is not used


@pytest.mark.parametrize("polarity", ["dark", "bright"])
def test_low_contrast_either_polarity(polarity: str) -> None:
    rng = np.random.default_rng(11)
    levels = dict(background_level=120.0, mark_level=100.0) if polarity == "dark" else dict(background_level=100.0, mark_level=120.0)
    for k in range(2):
        s = M.small_scene(rng, **levels)
        r = find_fiducial(shot(s, 12 + k))
        assert r.found, r.reason
        assert r.polarity == polarity
        assert err(r, s) < 4 * BOUND_PX  # 20 grey levels: the bound itself is ~0.02 px


def test_back_lit_mark() -> None:
    rng = np.random.default_rng(13)
    s = M.small_scene(rng, background_level=40.0, mark_level=200.0)
    r = find_fiducial(shot(s, 14))
    assert r.found and r.polarity == "bright" and err(r, s) < BOUND_PX


def test_coverage_and_covariance_grow_with_a_shorter_arc() -> None:
    # the same mark ever further out of the frame: less of it used, a larger covariance, and
    # the covariance still honest against the scatter over noise draws
    base = M.small_scene(np.random.default_rng(15), radius_px=30.0)
    covs, cover, nees = [], [], []
    for out in (0.0, 0.2, 0.4):
        x = 80.0 if out == 0.0 else 30.0 * math.cos(math.pi * out) - 0.5
        s = dataclasses.replace(base, center_px=(x, 60.4))
        mu = M.expected(s)
        rng = np.random.default_rng(16)
        rs = [find_fiducial(M.render(s, rng, mu)) for _ in range(12)]
        assert all(r.found for r in rs), [r.reason for r in rs if not r.found]
        covs.append(np.mean([np.trace(r.covariance) for r in rs]))
        cover.append(np.mean([r.coverage for r in rs]))
        for r in rs:
            e = np.subtract(r.center_px, s.center_px)
            nees.append(float(e @ np.linalg.solve(r.covariance, e)))
    assert cover[0] > cover[1] > cover[2]
    assert covs[0] < covs[1] < covs[2]
    assert 1.0 <= np.mean(nees) <= 3.2  # chi-square(2) mean over 36 draws: 2 +- 0.5


def test_other_dtypes_give_the_same_centre() -> None:
    s = M.small_scene(np.random.default_rng(17))
    img8 = shot(s, 18)
    ref = find_fiducial(img8)
    assert ref.found, ref.reason
    s12 = dataclasses.replace(s, bits=12)
    img12 = shot(s12, 18)
    assert img12.dtype == np.uint16
    variants = {
        "uint16, 12 bit": img12,
        "float 0-1": img8.astype(np.float64) / 255.0,
        "float grey levels": img8.astype(np.float32),
        "BGR": np.repeat(img8[:, :, None], 3, axis=2),
        "one channel": img8[:, :, None],
    }
    for name, img in variants.items():
        r = find_fiducial(img)
        assert r.found, (name, r.reason)
        assert err(r, s) < BOUND_PX, name
    for name in ("float 0-1", "float grey levels", "BGR", "one channel"):
        assert find_fiducial(variants[name]).center_px == pytest.approx(ref.center_px, abs=1e-4), name


def test_nan_pixels_are_left_out() -> None:
    s = M.small_scene(np.random.default_rng(19))
    img = shot(s, 20).astype(np.float32)
    cx, cy = s.center_px
    img[int(cy) - 2 : int(cy) + 3, int(cx + s.radius_px) - 2 : int(cx + s.radius_px) + 3] = np.nan
    r = find_fiducial(img)
    assert r.found, r.reason
    assert err(r, s) < BOUND_PX


_DTYPES = st.sampled_from([np.uint8, np.uint16, np.int16, np.int32, np.float32, np.float64, np.bool_])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    hnp.arrays(
        dtype=_DTYPES,
        shape=st.one_of(
            hnp.array_shapes(min_dims=2, max_dims=2, min_side=0, max_side=70),
            hnp.array_shapes(min_dims=3, max_dims=3, min_side=1, max_side=40),
            hnp.array_shapes(min_dims=1, max_dims=4, min_side=0, max_side=6),
        ),
    ),
    st.sampled_from(["circle", "cross"]),
)
def test_any_array_gives_a_result_never_an_exception(image: np.ndarray, mark: str) -> None:
    r = find_fiducial(image, VisionConfig(mark=mark))
    assert r.found or r.reason
    assert "internal error" not in r.reason
    if r.found:
        assert np.all(np.isfinite(r.center_px)) and np.all(np.isfinite(r.covariance))


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((494, 768), np.uint8),
        np.full((494, 768), 255, np.uint8),
        np.full((494, 768), 65535, np.uint16),
        np.full((200, 300), np.inf),
        np.zeros((16, 16), np.float32),
        np.random.default_rng(0).integers(0, 256, (120, 160)).astype(np.uint8),
    ],
)
def test_constant_and_noise_frames_are_refused(image: np.ndarray) -> None:
    for mark in ("circle", "cross"):
        r = find_fiducial(image, VisionConfig(mark=mark))
        assert not r.found and r.reason and "internal error" not in r.reason


def _cross(rng: np.random.Generator, centre: tuple[float, float], **kw: object) -> M.Scene:
    return M.Scene(center_px=centre, mark="cross", radius_px=51.7, cross_angle_rad=float(rng.uniform(-0.04, 0.04)), **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("centre, angle", [((741.13, 280.09), 0.0021), ((25.92, 146.73), 0.0108),
                                           ((26.04, 289.43), 0.0086)])
def test_cross_with_a_bar_along_the_frame_edge(centre: tuple[float, float], angle: float) -> None:
    # half an arm outside: the other bar runs along the frame's edge, nearer to it than the
    # profiles' windows reach; they are narrowed rather than the bar lost ("bar 1: its profiles
    # leave the frame" on these scenes of bench/vision.py before)
    s = M.Scene(center_px=centre, mark="cross", radius_px=51.7, cross_angle_rad=angle)
    for seed in range(3):
        r = find_fiducial(shot(s, 60 + seed), VisionConfig(mark="cross"))
        assert r.found, r.reason
        assert err(r, s) < BOUND_PX


@pytest.mark.parametrize("side", ["left", "right", "top", "bottom"])
def test_cross_cut_by_the_frame(side: str) -> None:
    rng = np.random.default_rng(21)
    d = 51.7 * 0.65  # 35 % of one arm outside
    centre = {"left": (d, 247.2), "right": (767.0 - d, 247.2), "top": (383.3, d), "bottom": (383.3, 493.0 - d)}[side]
    s = _cross(rng, centre)
    r = find_fiducial(shot(s, 22), VisionConfig(mark="cross"))
    assert r.found, r.reason
    assert err(r, s) < BOUND_PX
    assert r.coverage < 0.95  # the cut arm's missing profiles


def test_cross_with_a_cover_near_the_crossing() -> None:
    # the cover's edge runs 9.8 px beyond the other bar's edge, through that bar's windows and
    # parallel to it: the windows stop short of it, and the covered bar's profiles are
    # linearised about their own line (0.13-0.15 px off before, on two of these four)
    rng = np.random.default_rng(31)
    for k in range(4):
        s = _cross(rng, (rng.uniform(150, 600), rng.uniform(120, 370)))
        arm = float(k) * 0.5 * math.pi + s.cross_angle_rad
        s = dataclasses.replace(s, occluder=(arm, 0.36 * 51.7, 230.0, 13.0))
        r = find_fiducial(shot(s, 40 + k), VisionConfig(mark="cross"))
        assert r.found, r.reason
        assert err(r, s) < 0.02


def test_cross_with_an_arm_covered() -> None:
    rng = np.random.default_rng(23)
    for k in range(3):
        s = _cross(rng, (rng.uniform(150, 600), rng.uniform(120, 370)))
        arm = float(k) * 0.5 * math.pi + s.cross_angle_rad
        s = dataclasses.replace(s, occluder=(arm, 0.6 * 51.7, 230.0, 15.0))
        r = find_fiducial(shot(s, 24 + k), VisionConfig(mark="cross"))
        assert r.found, r.reason
        assert err(r, s) < BOUND_PX
