"""Tracking the mark between frames: measure it around its last fit, search the frame only when
that fails.

Once ``find_fiducial`` has found the circle, the next frame's mark is within a pulse's move of
it (a few px). :func:`track_circle` then measures it on spokes around the last circle only,
with no coarse search:

1. spokes every ``spoke_spacing_px`` of arc (the pipeline's count: ``min_spokes`` ..
   ``max_spokes``), sampled every ``spoke_step_px`` over ±``edge_window_px`` +
   ``edge_window_sigmas`` × blur about the last radius (one bilinear ``cv2.remap``);
2. per spoke, the edge is first placed at its steepest step of the mark's polarity, then measured
   by the area under the profile between the mask and mark levels over ±(2 + 3 × blur) px of it
   (unbiased for any symmetric blur) and refined by a Gauss-Newton step of a blurred step
   edge (its logistic approximation) (samples weighted by the edge's slope, as an optimal estimator weighs them); the two
   levels per spoke are taken just outside that window and smoothed over angle (two harmonics:
   illumination is smooth, noise is not);
3. the centre and radius are the least-squares circle through the edge points, linearised about
   the spokes' centre (exact to first order in the offset, and the offset's even harmonics do
   not enter the first-harmonic fit), outliers beyond ``outlier_sd`` robust SDs left out; after
   a move of more than 3.5 px (1 µm) the spokes are re-centred on the result and steps 1-3 run once more.

The result is a ``FiducialResult`` in full-frame coordinates with the same covariance model as
the full search (residual variance through the fit). It is refused — and the caller falls back
to ``find_fiducial`` on the whole frame — when coverage, edge points, contrast, RMS residual or
radius are outside the config's limits, or the radius jumped. :class:`Tracker` holds the last
result and does the fallback. Pure: arrays in, results out.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from daemon.vision import find_fiducial
from daemon.vision.config import VisionConfig
from daemon.vision.result import FiducialResult

__all__ = ["Tracker", "track_circle"]


@dataclass(frozen=True)
class _Spokes:
    cos: np.ndarray  # (n,)
    sin: np.ndarray
    radii: np.ndarray  # (k,) sample radii, px
    basis: np.ndarray  # (n, 5): 1, cos, sin, cos 2θ, sin 2θ


@functools.lru_cache(maxsize=16)
def _angles(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    th = (np.arange(n) + 0.5) * (2 * math.pi / n)
    c, s = np.cos(th), np.sin(th)
    return c, s, np.stack([np.ones(n), c, s, c * c - s * s, 2 * s * c], axis=1)


def _spokes(radius_px: float, cfg: VisionConfig, half_window_px: float) -> _Spokes:
    n = int(np.clip(round(2 * math.pi * radius_px / cfg.spoke_spacing_px), cfg.min_spokes, cfg.max_spokes))
    k = int(math.ceil(half_window_px / cfg.spoke_step_px))
    c, s, basis = _angles(n)
    return _Spokes(c, s, radius_px + np.arange(-k, k + 1) * cfg.spoke_step_px, basis)


def _sample(img: np.ndarray, c: tuple[float, float], sp: _Spokes) -> tuple[np.ndarray, np.ndarray]:
    """Profiles (n, k) along the spokes (bilinear), and which spokes lie wholly inside the image."""
    radii = sp.radii.astype(np.float32)
    cos, sin = sp.cos.astype(np.float32)[:, None], sp.sin.astype(np.float32)[:, None]
    xs = np.float32(c[0]) + cos * radii
    ys = np.float32(c[1]) + sin * radii
    h, w = img.shape
    # a spoke is straight: it is inside when both its ends are
    ends_x, ends_y = xs[:, (0, -1)], ys[:, (0, -1)]
    inside = ((ends_x >= 0) & (ends_x <= w - 1) & (ends_y >= 0) & (ends_y <= h - 1)).all(axis=1)
    prof = cv2.remap(img, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return prof.astype(np.float64), inside


def _smooth_over_angle(values: np.ndarray, basis: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted least-squares fit of ``basis`` (n, m) (a constant and two harmonics in angle) to
    each column of ``values`` (n, c) with weights ``w`` (0 or 1), evaluated at every spoke."""
    bw = (basis * w[:, None]).T
    coef = np.linalg.solve(bw @ basis, bw @ np.where(w[:, None] > 0, values, 0.0))
    return basis @ coef


def _edges(prof: np.ndarray, sp: _Spokes, sign: float, blur_px: float, step: float
           ) -> tuple[np.ndarray, np.ndarray, float]:
    """Edge radius per spoke (n,), which spokes gave one (n,), and the contrast |mask - mark|."""
    n, k = prof.shape
    d = np.diff(prof, axis=1) * sign  # > 0 going from the mark into the mask
    j = np.argmax(d, axis=1)  # steepest step: between samples j and j + 1
    h = int(math.ceil((2.0 + 3.0 * blur_px) / step))
    g = 3  # level samples beyond the window
    lo = j - h + 1  # window [lo, j + h]; levels from [lo - g, lo) and (j + h, j + h + g]
    ok = (lo - g >= 0) & (j + h + g < k)
    if ok.sum() < 8:
        return np.full(n, np.nan), np.zeros(n, bool), 0.0
    lo = np.where(ok, lo, g)
    # one gather: each spoke's window with its level samples on both sides, (n, 2h + 2g)
    win = np.take_along_axis(prof, (lo - g)[:, None] + np.arange(2 * h + 2 * g), axis=1)
    levels = np.stack([win[:, :g].sum(axis=1), win[:, -g:].sum(axis=1)], axis=1) / g
    a, b = _smooth_over_angle(levels, sp.basis, ok.astype(float)).T  # the mark's level, the mask's
    pw = win[:, g:g + 2 * h]
    ab = b - a
    ab = np.where(np.abs(ab) > 1e-6, ab, 1e-6)
    # the area between the levels: exact for any symmetric edge profile
    r_lo = sp.radii[lo]
    r = r_lo - step / 2 + step * (b[:, None] - pw).sum(axis=1) / ab
    # then a Gauss-Newton step of a blurred step edge, samples weighted by the edge's slope. The
    # edge is the logistic approximation of the Gaussian-blurred step (1 / (1 + exp(-1.702 u)),
    # within 0.01 of it): symmetric like the true edge, so the step stays unbiased
    s = max(blur_px, 0.3)
    u = (r_lo - r)[:, None] / s + np.arange(2 * h) * (step / s)
    e = np.exp(-1.702 * np.clip(u, -30.0, 30.0))
    q = 1.0 / (1.0 + e)
    resid = pw - a[:, None] - ab[:, None] * q
    slope = e * q * q  # d q / d u / 1.702: the edge's slope, up to the factor -1.702 ab / s
    r = r - (slope * resid).sum(axis=1) / ((slope * slope).sum(axis=1) * ab * (1.702 / s))
    contrast = float(np.mean(np.abs(ab[ok])))
    return r, ok & np.isfinite(r), contrast


def _fit(r: np.ndarray, sp: _Spokes, use: np.ndarray, outlier_sd: float
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """r ≈ R + dx·cos + dy·sin by least squares with outliers left out: ((R, dx, dy), 3x3
    covariance, inlier mask, RMS residual of the inliers)."""
    J = sp.basis[:, :3]
    keep = use
    for _ in range(2):
        Jk = J * keep[:, None]
        A = Jk.T @ J
        p = np.linalg.solve(A, Jk.T @ np.where(keep, r, 0.0))
        res = r - J @ p
        rk = np.abs(res[keep])  # the least-squares residuals have mean 0: their median |r| is the MAD
        mad = 1.4826 * float(np.partition(rk, rk.size // 2)[rk.size // 2])
        new = use & (np.abs(res) <= outlier_sd * max(mad, 1e-3))
        if np.array_equal(new, keep):
            break
        keep = new
    rk = res[keep]
    dof = max(int(keep.sum()) - 3, 1)
    cov = float(rk @ rk) / dof * np.linalg.inv(A)
    return p, cov, keep, math.sqrt(float(np.mean(rk**2)))


def track_circle(image: np.ndarray, last: FiducialResult, config: VisionConfig | None = None
                 ) -> FiducialResult:
    """Measure the circle near ``last`` (a found result on the previous frame) in a uint8 grey
    ``image``; a result with ``found=False`` and a reason when it cannot be trusted (then
    search the whole frame)."""
    cfg = config or VisionConfig()
    if image.ndim != 2 or image.dtype != np.uint8:
        return FiducialResult(False, "tracking needs a mono8 frame")
    if not (last.found and last.mark == "circle" and math.isfinite(last.radius_px)):
        return FiducialResult(False, "nothing to track")
    blur = last.blur_sigma_px if math.isfinite(last.blur_sigma_px) else 1.0
    sign = 1.0 if last.polarity != "bright" else -1.0  # dark mark: the profile rises outward
    c = (float(last.center_px[0]), float(last.center_px[1]))
    radius = float(last.radius_px)
    half = cfg.edge_window_px + cfg.edge_window_sigmas * blur
    for _ in range(2):  # a second pass, re-centred, only after a move of more than 3.5 px
        sp = _spokes(radius, cfg, half)
        prof, inside = _sample(image, c, sp)
        with np.errstate(divide="ignore", invalid="ignore"):  # a flat spoke gives NaN: left out
            r, ok, contrast = _edges(prof, sp, sign, blur, cfg.spoke_step_px)
        use = ok & inside
        n = len(sp.cos)
        if use.sum() < max(cfg.min_edge_points, 8):
            return FiducialResult(False, f"tracking: {int(use.sum())} edge points")
        p, cov, keep, rms = _fit(r, sp, use, cfg.outlier_sd)
        moved = math.hypot(p[1], p[2])
        if not (math.isfinite(moved) and moved < half and abs(p[0] - last.radius_px) <= 2.0):
            return FiducialResult(False, "tracking refused: the mark left the tracking window")
        c, radius = (c[0] + float(p[1]), c[1] + float(p[2])), float(p[0])
        if moved <= 3.5:
            break
    coverage = float(inside.sum()) / n
    outliers = 1.0 - keep.sum() / max(use.sum(), 1)
    why = ("coverage" if coverage < cfg.min_coverage else
           "contrast" if contrast < cfg.min_contrast else
           "edge points" if keep.sum() < cfg.min_edge_points else
           "outliers" if outliers > cfg.max_outlier_fraction else
           "residual" if rms > cfg.max_rms_residual_px else
           "radius" if not (cfg.min_radius_px <= radius <= cfg.max_radius_px) or abs(radius - last.radius_px) > 2.0
           else "")
    if why:
        return FiducialResult(False, f"tracking refused: {why}")
    cc = cov[1:, 1:]
    return FiducialResult(
        found=True, reason="", center_px=c, radius_px=radius,
        covariance_px2=((float(cc[0, 0]), float(cc[0, 1])), (float(cc[1, 0]), float(cc[1, 1]))),
        n_edge_points=int(keep.sum()), rms_residual_px=rms, coverage=coverage, mark="circle",
        polarity=last.polarity, contrast=contrast, blur_sigma_px=last.blur_sigma_px)


class Tracker:
    """The mark found once, then tracked: ``find(image)`` measures around the last result
    (:func:`track_circle`) and searches the whole frame (``find_fiducial``) only when that
    fails; ``seen(result)`` tells it of a full search done elsewhere. ``tracked`` / ``searched``
    count the two kinds of frames."""

    def __init__(self, config: VisionConfig | None = None,
                 search: Callable[[np.ndarray, VisionConfig], FiducialResult] | None = None):
        """``search(image, config)``: the full-frame search (default ``find_fiducial``)."""
        self.config = config or VisionConfig()
        self.search = search or (lambda image, cfg: find_fiducial(image, cfg))
        self.last: FiducialResult | None = None
        self.tracked = 0
        self.searched = 0

    def seen(self, result: FiducialResult) -> None:
        self.last = result if result.found and result.mark == "circle" else None

    def find(self, image: np.ndarray) -> FiducialResult:
        if self.last is not None:
            out = track_circle(image, self.last, self.config)
            if out.found:
                self.tracked += 1
                self.last = out
                return out
        self.searched += 1
        out = self.search(image, self.config)
        self.seen(out)
        return out
