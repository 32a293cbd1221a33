"""The paper's steps one by one, on small hand-made images, and the spokes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from daemon.vision import pipeline as P
from daemon.vision.edges import edges_by_area, edges_linearised, sample_spoke_window, sample_spokes, spoke_angles


def disk(h: int, w: int, cx: float, cy: float, r: float, inside: float, outside: float) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return np.where((xx - cx) ** 2 + (yy - cy) ** 2 <= r * r, inside, outside).astype(np.uint8)


def test_stretch_contrast_maps_levels_linearly() -> None:
    img = np.array([[10, 20, 30, 40]], np.uint8)
    out = P.stretch_contrast(img, 20, 40)
    assert out.tolist() == [[0, 0, 128, 255]]
    inverted = P.stretch_contrast(img, 40, 20)
    assert inverted.tolist() == [[255, 255, 128, 0]]
    with pytest.raises(ValueError, match="low = high"):
        P.stretch_contrast(img, 5, 5)


def test_threshold_and_invert() -> None:
    img = np.array([[0, 127, 128, 255]], np.uint8)
    b = P.threshold(img)
    assert b.tolist() == [[0, 0, 1, 1]]
    assert P.invert(b).tolist() == [[1, 1, 0, 0]]


def test_morphology_removes_specks_and_fills_holes() -> None:
    b = np.zeros((20, 20), np.uint8)
    b[5:15, 5:15] = 1
    b[9, 9] = 0  # a hole
    b[1, 1] = 1  # a speck
    out = P.morphology(b, 1)
    assert out[9, 9] == 1 and out[1, 1] == 0
    assert out[7, 7] == 1
    assert np.array_equal(P.morphology(b, 0), b)


def test_decimate_averages_blocks_and_maps_coordinates() -> None:
    img = np.zeros((8, 8), np.uint8)
    img[:4, :4] = 200
    small = P.decimate(img, 4)
    assert small.shape == (2, 2)
    assert small[0, 0] == pytest.approx(200.0) and small[1, 1] == 0.0
    # the shrunk pixel (0, 0) covers full pixels 0..3: its centre is at 1.5
    assert P.small_to_full_px(np.array([0.0, 0.0]), 4).tolist() == [1.5, 1.5]


def test_background_fit_recovers_a_quadratic_under_a_mark() -> None:
    h, w = 60, 90
    yy, xx = np.mgrid[0:h, 0:w]
    light = 150.0 + 0.3 * xx - 0.2 * yy - 0.004 * (xx - 45.0) ** 2
    img = light.copy()
    img[(xx - 30) ** 2 + (yy - 30) ** 2 < 100] = 20.0  # the mark
    bg = P.estimate_background(img.astype(np.float32), cell_px=3)
    far = (xx - 30) ** 2 + (yy - 30) ** 2 > 400
    assert np.max(np.abs(bg.surface - light)[far]) < 1.0


def test_find_regions_sizes_and_border() -> None:
    b = np.zeros((40, 60), np.uint8)
    b[5:15, 5:15] = 1  # 100 px
    b[20:40, 40:50] = 1  # touches the bottom border
    b[30, 5] = 1  # a speck
    regions = P.find_regions(b, 10)
    assert len(regions) == 2
    assert regions[0].area_px == pytest.approx(200, rel=0.05) and regions[0].touches_border
    assert regions[1].area_px == pytest.approx(100, rel=0.05) and not regions[1].touches_border
    assert regions[1].centroid_px == pytest.approx((9.5, 9.5), abs=0.3)
    inner = P.region_outline(regions[0], b.shape)
    assert len(inner) < len(regions[0].outline_px)  # the border part is dropped
    assert np.all(inner[:, 1] < 39)


def test_coarse_search_finds_a_dark_disk_and_its_polarity() -> None:
    img = disk(120, 160, 70.3, 60.6, 20.0, 40, 190)
    found = P.coarse_search(
        img, factor=2, polarity="auto", min_contrast=8.0, min_contrast_sd=6.0, min_area_px=10,
        morphology_radius_px=1, second_area_fraction=0.2,
    )
    assert found.region is not None and found.polarity == "dark"
    assert found.contrast == pytest.approx(-150.0, abs=5.0)
    assert P.small_to_full_px(np.array(found.region.centroid_px), 2) == pytest.approx((70.3, 60.6), abs=1.0)


def test_coarse_search_reports_two_marks() -> None:
    img = disk(120, 200, 50.0, 60.0, 20.0, 40, 190)
    img = np.minimum(img, disk(120, 200, 150.0, 60.0, 20.0, 40, 190))
    found = P.coarse_search(
        img, factor=2, polarity="auto", min_contrast=8.0, min_contrast_sd=6.0, min_area_px=10,
        morphology_radius_px=1, second_area_fraction=0.2,
    )
    assert found.region is None and "2 mark-like regions" in found.reason


def test_spokes_find_a_blurred_edge_sub_pixel() -> None:
    # an ideal blurred disk edge (erf profile in the distance from the centre)
    h, w, cx, cy, r, s = 100, 100, 49.37, 50.81, 30.0, 1.2
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    d = np.hypot(xx - cx, yy - cy)
    erf = np.vectorize(math.erf)
    img = 40.0 + 150.0 * 0.5 * (1.0 + erf((d - r) / (s * math.sqrt(2.0))))
    img = img.astype(np.float32)
    spokes = sample_spokes(img, (cx + 0.3, cy - 0.2), spoke_angles(90), r + np.arange(-8.0, 8.5, 1.0))
    assert spokes.inside.all() and spokes.profiles.shape == (90, 17)
    area = edges_by_area(spokes)
    rho_true = _ray_circle(spokes.center_px, spokes.angles_rad, (cx, cy), r)
    assert np.max(np.abs(area.radius_px - rho_true)) < 0.15
    # centred on the predicted edge, the linearised model is far more precise
    spokes2 = sample_spokes(img, (cx, cy), spoke_angles(90), r + np.arange(-10.0, 10.5, 1.0))
    model = edges_linearised(spokes2, 1.0)
    assert np.max(np.abs(model.radius_px - r)) < 0.02
    assert model.sigma_px == pytest.approx(math.hypot(s, 0.45), rel=0.2)
    assert np.all(model.contrast > 0)  # outer minus inner: a dark disk


def test_spokes_outside_the_frame_are_flagged() -> None:
    img = np.zeros((50, 50), np.float32)
    spokes = sample_spokes(img, (5.0, 25.0), np.array([0.0, math.pi]), np.arange(2.0, 12.0))
    assert spokes.inside.tolist() == [True, False]


def _ray_circle(c: tuple[float, float], th: np.ndarray, centre: tuple[float, float], r: float) -> np.ndarray:
    dx, dy = c[0] - centre[0], c[1] - centre[1]
    b = dx * np.cos(th) + dy * np.sin(th)
    return -b + np.sqrt(b * b - (dx * dx + dy * dy - r * r))


def test_spoke_window_matches_the_general_sampler() -> None:
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (60, 80)).astype(np.uint8)
    # spokes near the border: some leave the frame
    for center, radius in (((40.3, 30.6), 12.2), ((8.7, 30.1), 10.4), ((70.2, 50.5), 7.9)):
        win = sample_spoke_window(img, center, 48, radius, -4.0, 0.5, 17)
        ref = sample_spokes(img, center, 48, radius + (-4.0 + 0.5 * np.arange(17)))
        assert np.array_equal(win.inside, ref.inside)
        assert np.allclose(win.radii_px, ref.radii_px)
        assert np.allclose(win.profiles[win.inside], ref.profiles[ref.inside], atol=2e-3)


def test_noise_sd_histogram_matches_the_sort() -> None:
    rng = np.random.default_rng(4)
    img = np.clip(rng.normal(100.0, 3.0, (40, 60)), 0, 255).astype(np.uint8)
    assert P.noise_sd(img) == pytest.approx(P.noise_sd(img.astype(np.float32)))


@pytest.mark.parametrize("polarity", ["dark", "bright"])
def test_coarse_search_without_intermediates_finds_the_same_region(polarity: str) -> None:
    inside, outside = (40, 190) if polarity == "dark" else (190, 40)
    img = disk(120, 160, 70.3, 60.6, 20.0, inside, outside)
    img = np.clip(img + np.random.default_rng(5).normal(0.0, 3.0, img.shape), 0, 255).astype(np.uint8)
    kw = dict(factor=2, polarity="auto", min_contrast=8.0, min_contrast_sd=6.0, min_area_px=10,
              morphology_radius_px=1, second_area_fraction=0.2)
    full = P.coarse_search(img, **kw)
    lean = P.coarse_search(img, intermediates=False, **kw)
    assert lean.stretched is None and lean.binary is None
    assert full.polarity == lean.polarity == polarity
    assert np.array_equal(full.cleaned, lean.cleaned)
    assert full.region is not None and lean.region is not None
    assert full.region.centroid_px == lean.region.centroid_px


def test_first_object_code_agrees_with_the_stretch_table() -> None:
    rng = np.random.default_rng(6)
    for _ in range(2000):
        low = float(rng.uniform(-40.0, 280.0))
        high = low + float(rng.uniform(0.01, 300.0))
        obj = P.stretch_contrast(np.arange(256, dtype=np.uint8)[None, :], low, high)[0] > 127
        assert np.array_equal(obj, np.arange(256) >= P._first_object_code(low, high))
