"""Circle fits: exact circles recovered exactly, invariance, ill-posed inputs rejected."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.errors import FitError
from daemon.vision import METHODS, fit_circle, fit_circle_geometric, fit_circle_kasa, fit_circle_robust


def circle_points(cx: float, cy: float, r: float, n: int = 40, arc: float = 2 * math.pi, start: float = 0.0) -> np.ndarray:
    th = start + np.linspace(0.0, arc, n, endpoint=arc < 2 * math.pi)
    return np.column_stack([cx + r * np.cos(th), cy + r * np.sin(th)])


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(
    "circle", [(300.3, 200.7, 53.26), (0.0, 0.0, 1.0), (-1500.25, 800.5, 7.5), (383.5, 246.5, 250.0)]
)
def test_exact_circle_recovered(method: str, circle: tuple[float, float, float]) -> None:
    cx, cy, r = circle
    got = fit_circle(circle_points(cx, cy, r), method=method)
    assert got == pytest.approx((cx, cy, r), abs=1e-7 * max(1.0, r))


@pytest.mark.parametrize("method", METHODS)
def test_exact_short_arc_recovered(method: str) -> None:
    # a quarter of the circumference: the algebraic fits still pass exactly through exact points
    got = fit_circle(circle_points(10.0, -4.0, 30.0, n=12, arc=math.pi / 2), method=method)
    assert got == pytest.approx((10.0, -4.0, 30.0), abs=1e-6)


def test_kasa_is_the_paper_fit_and_returns_a_named_triple() -> None:
    cx, cy, r = fit_circle_kasa(circle_points(1.0, 2.0, 3.0))
    assert (cx, cy, r) == pytest.approx((1.0, 2.0, 3.0))
    c = fit_circle_kasa(circle_points(1.0, 2.0, 3.0))
    assert (c.x_px, c.y_px, c.radius_px) == pytest.approx((1.0, 2.0, 3.0))


def test_three_points_define_the_circle() -> None:
    pts = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    for method in METHODS:
        assert fit_circle(pts, method=method) == pytest.approx((0.0, 0.0, 1.0), abs=1e-9)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((0, 2)), "at least 3"),
        (np.array([[0.0, 0.0], [1.0, 1.0]]), "at least 3"),
        (np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]), "collinear"),
        (np.array([[5.0, 5.0]] * 4), "collinear"),
        (np.array([[0.0, 0.0], [1.0, 0.0], [np.nan, 1.0]]), "NaN"),
        (np.array([[0.0, 0.0], [1.0, 0.0], [np.inf, 1.0]]), "NaN"),
        (np.zeros((5, 3)), "(N, 2)"),
        (np.zeros(6), "(N, 2)"),
    ],
)
def test_ill_posed_inputs_rejected(method: str, points: np.ndarray, message: str) -> None:
    with pytest.raises(FitError, match=re.escape(message)):
        fit_circle(points, method=method)


def test_unknown_method_named() -> None:
    with pytest.raises(FitError, match="method = 'ransac'"):
        fit_circle(circle_points(0, 0, 1), method="ransac")


def test_geometric_fit_covariance_matches_scatter() -> None:
    rng = np.random.default_rng(3)
    sd = 0.05
    errs = []
    covs = []
    for _ in range(200):
        pts = circle_points(100.0, 50.0, 40.0, n=100) + rng.normal(0.0, sd, (100, 2))
        fit = fit_circle_geometric(pts)
        errs.append(np.array(fit.circle[:2]) - (100.0, 50.0))
        covs.append(fit.covariance_px2[:2, :2])
    errs = np.array(errs)
    # isotropic point noise of SD s moves each point radially by s: centre variance ~ 2 s^2 / n
    assert np.var(errs[:, 0]) == pytest.approx(np.mean([c[0, 0] for c in covs]), rel=0.3)
    assert np.mean([c[0, 0] for c in covs]) == pytest.approx(2 * sd**2 / 100, rel=0.2)


def test_robust_fit_rejects_outliers() -> None:
    rng = np.random.default_rng(4)
    pts = circle_points(20.0, 30.0, 15.0, n=120) + rng.normal(0.0, 0.01, (120, 2))
    bad = rng.choice(120, 15, replace=False)
    pts[bad] += rng.normal(0.0, 3.0, (15, 2))
    fit, inliers = fit_circle_robust(pts)
    assert not inliers[bad].any() or inliers[bad].sum() <= 2
    assert fit.circle == pytest.approx((20.0, 30.0, 15.0), abs=0.01)


finite = st.floats(min_value=-2000.0, max_value=2000.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    cx=finite,
    cy=finite,
    r=st.floats(min_value=2.0, max_value=500.0),
    dx=finite,
    dy=finite,
    angle=st.floats(min_value=-math.pi, max_value=math.pi),
    method=st.sampled_from(METHODS),
)
def test_translation_and_rotation_invariance(
    cx: float, cy: float, r: float, dx: float, dy: float, angle: float, method: str
) -> None:
    # noisy points on an arc: the fitted circle must move exactly with the points
    rng = np.random.default_rng(5)
    pts = circle_points(cx, cy, r, n=30, arc=4.0) + rng.normal(0.0, 0.02 * r, (30, 2))
    c0 = fit_circle(pts, method=method)
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    moved = pts @ rot.T + (dx, dy)
    c1 = fit_circle(moved, method=method)
    expected = rot @ np.array(c0[:2]) + (dx, dy)
    scale = max(1.0, r, abs(cx), abs(cy), abs(dx), abs(dy))
    assert np.allclose(c1[:2], expected, atol=1e-6 * scale)
    assert c1.radius_px == pytest.approx(c0.radius_px, abs=1e-6 * scale)
