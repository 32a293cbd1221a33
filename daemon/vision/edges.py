"""Spoke edge detection (paper Section 5, step 6) to a fraction of a pixel.

A *spoke* is a ray from a centre guess at angle theta (radians, measured from +x towards +y,
i.e. clockwise on screen since y grows downwards). Its intensity profile is sampled at radii
``radii_px`` with bilinear interpolation (one ``cv2.remap`` call for all spokes; on float32
images OpenCV's bilinear remap is exact to float precision, with no fixed-point rounding of the
sample positions). Each spoke gives one edge point: the radius where its profile crosses the
mark's edge. Because every edge point lies *on the ray*, a centre guess that is off by a pixel
only tilts the rays slightly; the points are still points of the edge.

Two edge estimators: ``edges_by_area`` (area balance between the window's end levels; needs no
blur width; the first pass) and ``edges_linearised`` (a per-spoke edge model linearised about the
predicted edge, one design for all spokes). docs/vision.md derives both.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from daemon.vision import _kernels
from daemon.vision._linalg import inv_spd
from daemon.vision._records import quick_init
from daemon.vision.robust import median

_F32 = np.dtype(np.float32)
_LINEAR, _REPLICATE = cv2.INTER_LINEAR, cv2.BORDER_REPLICATE

# S(u) = (1 + tanh(K u)) / 2 matches the Gaussian CDF Phi(u) to within 0.01 for K = 0.851
# (the logistic approximation Phi(u) ~ 1 / (1 + exp(-1.702 u))); tanh is much cheaper than erf.
_K = 0.851


@quick_init
@dataclass(frozen=True, eq=False)
class Spokes:
    """Intensity profiles along rays from ``center_px``.

    ``angles_rad`` (n,); ``radii_px`` (m,) sample radii shared by all spokes; ``profiles``
    (n, m) float32 grey levels; ``inside`` (n,) True where every sample of the spoke lies inside
    the frame (a spoke that leaves the frame is not used: its profile would be made up).
    """

    center_px: tuple[float, float]
    angles_rad: np.ndarray
    radii_px: np.ndarray
    profiles: np.ndarray
    inside: np.ndarray
    #: cos and sin of ``angles_rad`` (n,), computed once (None: computed on demand)
    cos: np.ndarray | None = None
    sin: np.ndarray | None = None

    def cos_sin(self) -> tuple[np.ndarray, np.ndarray]:
        """cos and sin of the spokes' angles (n,) each."""
        if self.cos is None or self.sin is None:
            return np.cos(self.angles_rad), np.sin(self.angles_rad)
        return self.cos, self.sin


def spoke_angles(n: int) -> np.ndarray:
    """``n`` equally spaced angles (rad) in [0, 2 pi)."""
    return np.arange(n, dtype=np.float64) * (2.0 * np.pi / n)


@lru_cache(maxsize=256)
def _spoke_trig(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angles, cos and sin of ``spoke_angles(n)`` (read-only; they depend only on n)."""
    th = spoke_angles(n)
    out = (th, np.cos(th), np.sin(th))
    for a in out:
        a.setflags(write=False)
    return out


def sample_spokes(
    image: np.ndarray, center_px: tuple[float, float], angles_rad: np.ndarray | int, radii_px: np.ndarray
) -> Spokes:
    """Sample ``image`` (rows, cols; uint8 or float32) along rays from ``center_px`` (x, y).

    ``angles_rad`` (n,) in rad, or an int n for ``spoke_angles(n)`` (whose cos and sin are
    then computed once per n). Only the bounding box of the spokes is converted to float32,
    which keeps the cost independent of the frame size.
    """
    if isinstance(angles_rad, (int, np.integer)):
        angles, cos, sin = _spoke_trig(int(angles_rad))
    else:
        angles = np.asarray(angles_rad, dtype=np.float64)
        cos, sin = np.cos(angles), np.sin(angles)
    radii = np.asarray(radii_px, dtype=np.float64)
    cx, cy = float(center_px[0]), float(center_px[1])
    h, w = image.shape[:2]
    r_max = float(np.max(np.abs(radii)))
    # the spokes' bounding box, one pixel of margin for the interpolation
    x0, y0 = max(int(cx - r_max) - 1, 0), max(int(cy - r_max) - 1, 0)
    x1, y1 = min(int(cx + r_max) + 3, w), min(int(cy + r_max) + 3, h)
    if x1 <= x0 or y1 <= y0:
        profiles = np.zeros((len(angles), len(radii)), np.float32)
        return Spokes((cx, cy), angles, radii, profiles, np.zeros(len(angles), bool), cos, sin)
    # sample positions in the box's coordinates, float32 as cv2.remap wants them
    r32 = radii.astype(np.float32)
    xs = np.multiply.outer(cos.astype(np.float32), r32)
    xs += np.float32(cx - x0)
    ys = np.multiply.outer(sin.astype(np.float32), r32)
    ys += np.float32(cy - y0)
    # a spoke is a segment: its extreme coordinates are at its two ends
    ends = np.stack([xs[:, 0], xs[:, -1], ys[:, 0], ys[:, -1]])
    lo = np.array([-x0, -x0, -y0, -y0], np.float32)[:, None]
    hi = np.array([w - 1 - x0, w - 1 - x0, h - 1 - y0, h - 1 - y0], np.float32)[:, None]
    inside = np.all((ends >= lo) & (ends <= hi), axis=0)
    roi = image[y0:y1, x0:x1].astype(np.float32)
    profiles = cv2.remap(roi, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return Spokes((cx, cy), angles, radii, profiles, inside, cos, sin)


@lru_cache(maxsize=128)
def _window_geometry(n: int, first_px: float, step_px: float, m: int) -> tuple[np.ndarray, np.ndarray]:
    """For ``n`` spokes (``spoke_angles(n)``) and radial offsets first + step * (0..m-1): the
    offsets (m,) and the (2n, 3) matrix whose rows (cos, 1, 0) and (sin, 0, 1) turn the
    (3, k) matrix of radii and centre x, y into the spokes' x (first n rows) and y.
    Read-only; depends only on the arguments."""
    _, cos, sin = _spoke_trig(n)
    offsets = first_px + step_px * np.arange(m, dtype=np.float64)
    u = np.zeros((2 * n, 3))
    u[:n, 0], u[n:, 0] = cos, sin
    u[:n, 1] = u[n:, 2] = 1.0
    for a in (offsets, u):
        a.setflags(write=False)
    return offsets, u


@lru_cache(maxsize=128)
def _window_offsets(first_px: float, step_px: float, m: int) -> np.ndarray:
    """first + step * (0..m-1), as ``_window_geometry`` has them (read-only)."""
    offsets = first_px + step_px * np.arange(m, dtype=np.float64)
    offsets.setflags(write=False)
    return offsets


@lru_cache(maxsize=16)
def _frame_bounds(n: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest sample coordinate inside an (h, w) frame for the (2n, 2) matrix of
    spoke ends (x rows, then y rows). Read-only."""
    lo = np.zeros((2 * n, 2))
    hi = np.empty((2 * n, 2))
    hi[:n], hi[n:] = w - 1.0, h - 1.0
    for a in (lo, hi):
        a.setflags(write=False)
    return lo, hi


def sample_spoke_window(
    image: np.ndarray, center_px: tuple[float, float], n: int, radius_px: float, first_px: float, step_px: float, m: int
) -> Spokes:
    """``sample_spokes(image, center_px, n, radius_px + first_px + step_px * arange(m))`` with
    the per-spoke geometry cached: the sample positions are one matrix product, the profiles
    one ``cv2.remap``. The radii must be positive (the spokes' ends are then their extremes)."""
    n, m = int(n), int(m)
    jit = _kernels.ENABLED
    if jit:
        u = None
        offsets = _window_offsets(float(first_px), float(step_px), m)
    else:
        offsets, u = _window_geometry(n, float(first_px), float(step_px), m)
    angles, cos, sin = _spoke_trig(n)
    radii = radius_px + offsets
    cx, cy = float(center_px[0]), float(center_px[1])
    h, w = image.shape[:2]
    r_first, r_last = radii[0].item(), radii[-1].item()
    r_max = max(abs(r_first), abs(r_last))
    x0, y0 = max(int(cx - r_max) - 1, 0), max(int(cy - r_max) - 1, 0)
    x1, y1 = min(int(cx + r_max) + 3, w), min(int(cy + r_max) + 3, h)
    if x1 <= x0 or y1 <= y0:
        profiles = np.zeros((n, m), np.float32)
        return Spokes((cx, cy), angles, radii, profiles, np.zeros(n, bool), cos, sin)
    if jit:
        xs, ys, inside = _kernels.spoke_maps(cx, cy, cos, sin, radii, x0, y0, x1, y1, w, h)
        roi = image[y0:y1, x0:x1]
        if roi.dtype != _F32:  # a float32 frame is remapped in place (a view)
            roi = roi.astype(_F32)
        return Spokes((cx, cy), angles, radii, cv2.remap(roi, xs, ys, _LINEAR, borderMode=_REPLICATE), inside, cos, sin)
    # rows: radii, then the centre in the box's coordinates (constant along the spoke)
    v = np.empty((3, m))
    v[0] = radii
    v[1] = cx - x0
    v[2] = cy - y0
    xy = (u @ v).astype(np.float32)  # (2n, m): x of every sample, then y
    lo, hi = _frame_bounds(n, h, w)
    ends = u @ np.array([[r_first, r_last], [cx, cx], [cy, cy]])
    ok = cv2.inRange(ends, lo, hi)
    inside = ok.reshape(2, n, 2).min(axis=(0, 2)) != 0
    roi = image[y0:y1, x0:x1].astype(np.float32)
    profiles = cv2.remap(roi, xy[:n], xy[n:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return Spokes((cx, cy), angles, radii, profiles, inside, cos, sin)


@quick_init
@dataclass(frozen=True, eq=False)
class EdgeEstimates:
    """One edge per spoke: ``radius_px`` (n,) along the spoke, ``contrast`` (n,) outer minus
    inner level (grey levels; its sign is the polarity), ``sigma_px`` (n,) the fitted edge width,
    ``misfit`` (n,) RMS of the profile's residual from the model (grey levels), ``ok`` (n,)
    where the estimate is usable."""

    radius_px: np.ndarray
    contrast: np.ndarray
    sigma_px: np.ndarray
    misfit: np.ndarray
    ok: np.ndarray
    #: the inner end level (n,) (grey levels), when the estimator has one
    inner: np.ndarray | None = None


def edges_by_area(spokes: Spokes, end_samples: int = 3) -> EdgeEstimates:
    """Edge radius per spoke by area balance between the window's end levels.

    With q(t) the profile scaled so the inner end is 0 and the outer end 1, an ideal step at t0
    has sum(q) dt = t_end - t0 (+ dt / 2); any blur symmetric about t0 leaves this unchanged.
    The edge width ``sigma_px`` is half the length of the profile between q = 0.16 and 0.84
    (the Gaussian's +-1 sigma): coarse, but enough to size the next pass's windows. (A
    continuous sqrt(pi) sum q (1 - q) dt is biased low by the noise at low contrast, -var(q)
    per sample: 0.4 px at contrast 20, which the model pass's width correction did not undo.)
    Samples must be equally spaced.
    """
    p = spokes.profiles
    r = spokes.radii_px
    m = p.shape[1]
    dt = float(r[1] - r[0])
    if _kernels.ENABLED and p.dtype == np.float32 and p.flags.c_contiguous and m >= end_samples:
        radius, contrast, sigma, ok, inner = _kernels.edges_area(
            p, float(r[0]), float(r[-1]), dt, int(end_samples), np.ascontiguousarray(spokes.inside))
        return EdgeEstimates(radius, contrast, sigma, np.zeros(len(p)), ok, inner)
    # the inner and outer end levels and the profile's sum, all from one product
    sums = p @ _end_weights(m, end_samples)
    inner, outer, total = sums.T
    contrast = outer - inner
    with np.errstate(divide="ignore", invalid="ignore"):
        # a flat profile (outside the frame: replicated border) has no contrast and no edge;
        # its radius is NaN or infinite, and no sample counts for its width
        radius = (float(r[-1]) + 0.5 * dt) - (total - m * inner) * dt / contrast
    mid = (inner + 0.5 * contrast).astype(np.float32)
    half = (0.34 * np.abs(contrast)).astype(np.float32)
    # samples with |q - 0.5| < 0.34, q the profile scaled from 0 (inner) to 1 (outer)
    near = np.abs(p - mid[:, None]) < half[:, None]
    sigma = (0.5 * dt) * np.count_nonzero(near, axis=1)
    ok = spokes.inside & (radius > r[0]) & (radius < r[-1])  # NaN compares False
    return EdgeEstimates(radius, contrast, sigma, np.zeros(len(p)), ok, inner)


@lru_cache(maxsize=16)
def _end_weights(m: int, end_samples: int) -> np.ndarray:
    """(m, 3) weights: the mean of the first and of the last ``end_samples``, and the sum."""
    wts = np.zeros((m, 3))
    wts[:end_samples, 0] = wts[m - end_samples :, 1] = 1.0 / end_samples
    wts[:, 2] = 1.0
    wts.setflags(write=False)
    return wts


@quick_init
@dataclass(frozen=True, eq=False)
class EdgeModel:
    """Per-spoke edge model ``y(t) = alpha + beta t (1 + k S) + gamma S((t - t0) / s)``.

    ``t`` is the radius minus ``radius_ref_px`` (px); alpha, gamma in grey levels, beta in grey
    levels per px; S the logistic step of width ``sigma_px``; ``k`` the relative step
    (outer / inner level - 1) shared by all spokes, so that an illumination gradient scales
    the outer level's slope with the level, as a multiplicative field does. Arrays (n,), one
    entry per spoke. ``misfit`` is the profile's RMS residual from the model (grey levels).
    """

    radius_ref_px: float
    alpha: np.ndarray
    beta: np.ndarray
    gamma: np.ndarray
    t0_px: np.ndarray
    sigma_px: float
    misfit: np.ndarray
    #: the final linearised design's columns as rows (5, m) and the inverse of its normal
    #: matrix (5, 5), shared by all spokes (None when not kept): they give each edge's
    #: sensitivity to the samples, for the noise propagation
    design_rows: np.ndarray | None = None
    normal_inv: np.ndarray | None = None

    @property
    def radius_px(self) -> np.ndarray:
        return self.radius_ref_px + self.t0_px

    @property
    def contrast(self) -> np.ndarray:
        """Outer minus inner level at the edge (grey levels; its sign is the polarity)."""
        return self.gamma


def edges_linearised(
    spokes: Spokes, sigma_px: float, relative_step: float = 0.0, *, width_iterations: int = 2
) -> EdgeModel:
    """Edge model of every spoke by linear least squares, the edge near t = 0.

    The spokes' sample radii must be centred on the predicted edge radius. Linearised about
    t0 = 0 and the width, one design matrix serves all spokes; the width (from ``sigma_px``) is
    first corrected ``width_iterations`` times by the spokes' median; ``relative_step`` is k.
    Derivation: docs/vision.md ("Edge model along a spoke").
    """
    r = spokes.radii_px
    r_ref = 0.5 * float(r[0] + r[-1])
    t = r - r_ref
    m = len(t)
    s = float(sigma_px)
    k = float(relative_step)
    if _kernels.ENABLED and spokes.profiles.dtype == np.float32 and spokes.profiles.flags.c_contiguous:
        coef, t0, s_out, misfit, rows, inv, ok = _kernels.edges_lin(
            spokes.profiles, np.ascontiguousarray(t, dtype=np.float64), s, k, np.ascontiguousarray(spokes.inside),
            int(width_iterations), _K)
        if ok:  # else a singular design: the numpy path below says so as it always did
            return EdgeModel(r_ref, coef[0], coef[1], coef[2], t0, float(s_out), misfit, rows, inv)
    p = spokes.profiles.astype(np.float64)  # (n, m)
    rows = np.empty((5, m))  # the design's columns as rows: 1, t (1 + k S), S, S', S' t / s
    rows[0] = 1.0
    inside = spokes.inside
    with np.errstate(divide="ignore", invalid="ignore"):
        for it in range(width_iterations + 1):
            th = np.tanh(t * (_K / s))
            step, dstep = rows[2], rows[3]
            np.multiply(th, 0.5, out=step)
            step += 0.5
            np.multiply(th, th, out=dstep)
            dstep *= -0.5 * _K
            dstep += 0.5 * _K
            np.multiply(step, k, out=rows[1])
            rows[1] += 1.0
            rows[1] *= t
            np.multiply(dstep, t, out=rows[4])
            rows[4] *= 1.0 / s
            inv = inv_spd(rows @ rows.T)
            if it == width_iterations:
                # all spokes at once: coef = (P D) (D^T D)^-1, (n, 5)
                pd = p @ rows.T
                coef = pd @ inv
                # the model's d/dt0 is -gamma S' / s and its d/ds is -gamma S' u / s
                t0 = coef[:, 3] * (-s / coef[:, 2])
                break
            # only (gamma, eps, zeta) for the width: t0 / s = -eps / gamma, ds / s = -zeta / gamma
            g = p @ (rows.T @ inv[:, 2:])
            ratio = g[:, 1:] / g[:, :1]
            good = inside & (np.abs(ratio[:, 0]) < 1.0) & np.isfinite(ratio[:, 1])
            if not good.any():
                pd = p @ rows.T
                coef = pd @ inv
                t0 = coef[:, 3] * (-s / coef[:, 2])
                break
            s = min(max(s + s * median(-ratio[good, 1]), 0.7 * s), 1.5 * s)
    # residual sum of squares of a least-squares fit: |p|^2 - coef . (P D)
    rss = np.einsum("ij,ij->i", p, p) - np.einsum("ij,ij->i", coef, pd)
    misfit = np.sqrt(np.maximum(rss, 0.0) / m)
    coef_t = coef.T
    t0 = np.where(np.isfinite(t0), t0, np.nan)
    return EdgeModel(r_ref, coef_t[0], coef_t[1], coef_t[2], t0, s, misfit, rows, inv)
