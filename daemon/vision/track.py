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
from numpy.lib.stride_tricks import as_strided

from daemon.vision import _kernels, find_fiducial
from daemon.vision._linalg import inv_spd, solve_spd
from daemon.vision.config import VisionConfig
from daemon.vision.result import FiducialResult

__all__ = ["Tracker", "track_circle"]


# The largest move between frames the spokes are sampled for (px, about 2.3 um): a pulse of
# Table 1 moves the mark up to 1.4 um per axis; a larger move leaves the window and the
# frame is searched whole.
_MAX_MOVE_PX = 8.0


@dataclass(frozen=True)
class _Spokes:
    """The tracking spokes for one count and window (cached: only the radius and the centre
    change between frames). Read-only arrays."""

    cos: np.ndarray  # (n,)
    sin: np.ndarray
    offsets: np.ndarray  # (k,) sample offsets from the radius, px
    basis: np.ndarray  # (n, 5): 1, cos, sin, cos 2θ, sin 2θ
    dx: np.ndarray  # (n, k) float32: cos θ times the offsets (the samples' x about the edge)
    dy: np.ndarray  # (n, k) float32: sin θ times the offsets
    smoother: np.ndarray  # (5, n): the least-squares solve for ``basis`` with every spoke used
    design: np.ndarray  # (n, 3): 1, cos, sin (the circle fit's)


@functools.lru_cache(maxsize=16)
def _geometry(n: int, k: int, step_px: float) -> _Spokes:
    th = (np.arange(n) + 0.5) * (2 * math.pi / n)
    c, s = np.cos(th), np.sin(th)
    basis = np.stack([np.ones(n), c, s, c * c - s * s, 2 * s * c], axis=1)
    offsets = np.arange(-k, k + 1) * step_px
    dx = np.multiply.outer(c, offsets).astype(np.float32)
    dy = np.multiply.outer(s, offsets).astype(np.float32)
    smoother = np.linalg.solve(basis.T @ basis, basis.T)
    out = _Spokes(c, s, offsets, basis, dx, dy, smoother, np.ascontiguousarray(basis[:, :3]))
    for a in (c, s, offsets, basis, dx, dy, smoother, out.design):
        a.setflags(write=False)
    return out


def _spokes(radius_px: float, cfg: VisionConfig, half_window_px: float) -> _Spokes:
    n = min(max(round(2 * math.pi * radius_px / cfg.spoke_spacing_px), cfg.min_spokes), cfg.max_spokes)
    return _geometry(n, math.ceil(half_window_px / cfg.spoke_step_px), float(cfg.spoke_step_px))


def _sample(img: np.ndarray, c: tuple[float, float], radius_px: float, sp: _Spokes) -> tuple[np.ndarray, np.ndarray]:
    """Profiles (n, k) float32 along the spokes (bilinear, exact on the float32 neighbourhood of
    the spokes: no fixed-point weights, no rounding of the samples), and which spokes lie
    wholly inside the image."""
    h, w = img.shape
    r_out = radius_px + float(sp.offsets[-1])
    # the spokes' bounding box, a pixel of margin for the interpolation
    bx0, by0 = max(int(c[0] - r_out) - 1, 0), max(int(c[1] - r_out) - 1, 0)
    bx1, by1 = min(int(c[0] + r_out) + 3, w), min(int(c[1] + r_out) + 3, h)
    if _kernels.ENABLED:
        xs, ys = _kernels.track_maps(float(c[0]), float(c[1]), float(radius_px), sp.cos, sp.sin, sp.dx, sp.dy, bx0, by0)
    else:
        x0 = (c[0] - bx0 + radius_px * sp.cos).astype(np.float32)[:, None]  # each spoke's point at the radius
        y0 = (c[1] - by0 + radius_px * sp.sin).astype(np.float32)[:, None]
        xs, ys = sp.dx + x0, sp.dy + y0
    if min(c[0] - r_out, c[1] - r_out, w - 1 - c[0] - r_out, h - 1 - c[1] - r_out) >= 0.0:
        inside = np.ones(len(sp.cos), bool)  # the window's outer circle is in the frame
    else:
        # a spoke is straight: it is inside when both its ends are
        ends_x, ends_y = xs[:, (0, -1)] + bx0, ys[:, (0, -1)] + by0
        inside = ((ends_x >= 0) & (ends_x <= w - 1) & (ends_y >= 0) & (ends_y <= h - 1)).all(axis=1)
    if bx1 <= bx0 or by1 <= by0:
        return np.zeros(xs.shape, np.float32), np.zeros(len(sp.cos), bool)
    roi = img[by0:by1, bx0:bx1].astype(np.float32)
    return cv2.remap(roi, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), inside


def _smooth_over_angle(values: np.ndarray, sp: _Spokes, w: np.ndarray, all_used: bool) -> np.ndarray:
    """Least-squares fit of ``sp.basis`` (a constant and two harmonics in angle) to each column
    of ``values`` (n, c) over the spokes where ``w``, evaluated at every spoke."""
    if all_used:
        return sp.basis @ (sp.smoother @ values)
    bw = sp.basis.T * w
    coef = np.linalg.solve(bw @ sp.basis, bw @ values)
    return sp.basis @ coef


@functools.lru_cache(maxsize=16)
def _rows(n: int) -> np.ndarray:
    out = np.arange(n)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=16)
def _window_sums(h: int, g: int) -> np.ndarray:
    """(2h + 2g, 3) weights: the mean of the first ``g`` samples, of the last ``g``, and the sum
    of the ``2h`` between them. Read-only."""
    wts = np.zeros((2 * h + 2 * g, 3))
    wts[:g, 0] = wts[-g:, 1] = 1.0 / g
    wts[g:-g, 2] = 1.0
    wts.setflags(write=False)
    return wts


def _edges(prof: np.ndarray, sp: _Spokes, radius_px: float, sign: float, blur_px: float, step: float
           ) -> tuple[np.ndarray, np.ndarray, float]:
    """Edge radius per spoke (n,), which spokes gave one (n,), and the contrast |mask - mark|."""
    if _kernels.ENABLED and prof.dtype == np.float32 and prof.flags.c_contiguous:
        r, ok, contrast = _kernels.track_edges(prof, sp.offsets, float(radius_px), float(sign), float(blur_px),
                                               float(step), sp.basis, sp.smoother, 0.851)
        if contrast >= 0.0:  # else a singular smoothing: the numpy path below says so
            return r, ok, contrast
    n, k = prof.shape
    prof = prof.astype(np.float64)
    d = prof[:, 1:] - prof[:, :-1]  # > 0 going from a dark mark into the mask
    j = np.argmax(d, axis=1) if sign > 0 else np.argmin(d, axis=1)  # steepest step: between j, j + 1
    h = math.ceil((2.0 + 3.0 * blur_px) / step)
    g = 3  # level samples beyond the window
    lo = j - h + 1  # window [lo, j + h]; levels from [lo - g, lo) and (j + h, j + h + g]
    ok = (lo >= g) & (j + h + g < k)
    n_ok = int(np.count_nonzero(ok))
    if n_ok < 8:
        return np.full(n, np.nan), np.zeros(n, bool), 0.0
    if n_ok < n:
        lo = np.where(ok, lo, g)
    # one gather: each spoke's window with its level samples on both sides, (n, 2h + 2g)
    size = 2 * h + 2 * g
    step_b = prof.strides[1]
    windows = as_strided(prof, shape=(n, k - size + 1, size), strides=(prof.strides[0], step_b, step_b), writeable=False)
    win = windows[_rows(n), lo - g]
    sums = win @ _window_sums(h, g)  # inner level, outer level, the window's sum
    # the mark's level and the mask's, smoothed over angle
    a, b = _smooth_over_angle(sums[:, :2], sp, ok, n_ok == n).T
    ab = b - a
    ab[np.abs(ab) <= 1e-6] = 1e-6
    # the area between the levels: exact for any symmetric edge profile
    r_lo = radius_px + sp.offsets[lo]
    r = r_lo + step * ((2 * h) * b - sums[:, 2]) / ab - 0.5 * step
    # then a Gauss-Newton step of a blurred step edge, samples weighted by the edge's slope. The
    # edge is the logistic approximation of the Gaussian-blurred step, (1 + tanh(0.851 u)) / 2
    # (within 0.01 of it): symmetric like the true edge, so the step stays unbiased
    s = max(blur_px, 0.3)
    u = np.add.outer((r_lo - r) * (0.851 / s), np.arange(2 * h) * (0.851 * step / s))
    th = np.tanh(u)
    pw = win[:, g:g + 2 * h]
    # residual of the model a + ab (1 + tanh) / 2; the slope (1 - tanh^2), up to 0.851 ab / 2s
    resid = pw - (a + 0.5 * ab)[:, None] - (0.5 * ab)[:, None] * th
    slope = 1.0 - th * th
    r = r - np.einsum("ij,ij->i", slope, resid) / (np.einsum("ij,ij->i", slope, slope) * ab * (0.5 * 0.851 / s))
    contrast = float(np.abs(ab[ok]).sum()) / n_ok
    return r, ok & np.isfinite(r), contrast


def _fit(r: np.ndarray, sp: _Spokes, use: np.ndarray, outlier_sd: float
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """r ≈ R + dx·cos + dy·sin by least squares with outliers left out: ((R, dx, dy), 3x3
    covariance, inlier mask, RMS residual of the inliers)."""
    if _kernels.ENABLED:
        p, cov, keep, rms, ok = _kernels.track_fit(np.ascontiguousarray(r, dtype=np.float64), sp.design,
                                                   np.ascontiguousarray(use), float(outlier_sd))
        if ok:  # else a singular system: the numpy path below says so
            return p, cov, keep, rms
    J = sp.design
    keep = use
    rz = np.where(use, r, 0.0)  # NaN where not used: never multiplied in
    for _ in range(2):
        Jk = J.T * keep
        A = Jk @ J
        p = solve_spd(A, Jk @ rz)
        res = r - J @ p
        rk = np.abs(res[keep])  # the least-squares residuals have mean 0: their median |r| is the MAD
        mad = 1.4826 * float(np.partition(rk, rk.size // 2)[rk.size // 2])
        new = use & (np.abs(res) <= outlier_sd * max(mad, 1e-3))
        if not (new ^ keep).any():
            break
        keep = new
        rz = np.where(keep, r, 0.0)
    rk = res[keep]
    dof = max(int(np.count_nonzero(keep)) - 3, 1)
    cov = float(rk @ rk) / dof * inv_spd(A)
    return p, cov, keep, math.sqrt(float(rk @ rk) / max(rk.size, 1))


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
    # the samples reach the edge's own window (2 + 3 blur px, plus 3 level samples) beyond a
    # move of up to _MAX_MOVE_PX, and no further than the full search's window
    half = min(cfg.edge_window_px + cfg.edge_window_sigmas * blur, 2.0 + 3.0 * blur + 3.0 * cfg.spoke_step_px + _MAX_MOVE_PX)
    with np.errstate(divide="ignore", invalid="ignore"):  # a flat spoke gives NaN: left out
        for _ in range(2):  # a second pass, re-centred, only after a move of more than 3.5 px
            sp = _spokes(radius, cfg, half)
            prof, inside = _sample(image, c, radius, sp)
            r, ok, contrast = _edges(prof, sp, radius, sign, blur, cfg.spoke_step_px)
            use = ok & inside
            n_use = int(np.count_nonzero(use))
            if n_use < max(cfg.min_edge_points, 8):
                return FiducialResult(False, f"tracking: {n_use} edge points")
            p, cov, keep, rms = _fit(r, sp, use, cfg.outlier_sd)
            r_fit, dx, dy = (float(v) for v in p)
            moved = math.hypot(dx, dy)
            if not (math.isfinite(moved) and moved < half and abs(r_fit - last.radius_px) <= 2.0):
                return FiducialResult(False, "tracking refused: the mark left the tracking window")
            c, radius = (c[0] + dx, c[1] + dy), r_fit
            if moved <= 3.5:
                break
    n = len(sp.cos)
    n_keep = int(np.count_nonzero(keep))
    coverage = float(np.count_nonzero(inside)) / n
    outliers = 1.0 - n_keep / max(n_use, 1)
    why = ("coverage" if coverage < cfg.min_coverage else
           "contrast" if contrast < cfg.min_contrast else
           "edge points" if n_keep < cfg.min_edge_points else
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
        n_edge_points=n_keep, rms_residual_px=rms, coverage=coverage, mark="circle",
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
