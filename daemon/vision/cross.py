"""The centre of a cross-shaped mark: the intersection of its two bars' centre lines.

A cross is two bars of width ``2 hw`` and length ``2 L`` crossing at their middles. Each bar is
measured away from the crossing, on its two arms: profiles are sampled *across* the arm (one
``cv2.remap`` for all of them) and each profile's centre is found as the centroid of its
background-subtracted intensity, which is exact for any profile symmetric about the bar's
centre line (blur of any symmetric shape included). The midpoint of a chord across a strip lies
on the strip's centre line whatever the chord's direction, so an orientation guess that is a
few degrees off does not bias the centre points. A straight line fitted through each bar's centre
points (both arms together, outliers rejected) gives its centre line; the centre is where the
two lines cross, and its covariance follows from the two line fits.

Coordinates: (x = column, y = row) px, pixel centres at integers.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import cv2
import numpy as np

from daemon.vision.config import VisionConfig
from daemon.vision.pipeline import Region, region_outline, small_to_full_px

if TYPE_CHECKING:
    from daemon.vision.fiducial import FiducialResult

# Profiles across an arm stop this far (px, plus 3 edge widths) from the crossing and the tip.
_ARM_MARGIN_PX = 2.0
# Edge width assumed when placing the profiles (px); the centroid itself needs none.
_PLACEMENT_SIGMA_PX = 3.0


def cross_orientation(outline_px: np.ndarray) -> float:
    """Orientation (rad, in [-pi/4, pi/4)) of a cross from its outline's edge directions.

    A cross's edges run along two perpendicular directions psi and psi + pi/2, so the steps
    between consecutive outline points have angles that agree modulo pi/2: the argument of
    sum |step|^2 exp(4 i phi) / 4 is psi. Rough (the outline is pixelated); that is enough.
    """
    # chords over 3 outline pixels average the pixel staircase
    chords = np.roll(outline_px, -3, axis=0) - outline_px
    phi = np.arctan2(chords[:, 1], chords[:, 0])
    weight = np.hypot(chords[:, 0], chords[:, 1]) ** 2
    z = np.sum(weight * np.exp(4j * phi))
    return float(np.angle(z) / 4.0)


def _line_fit(s: np.ndarray, t: np.ndarray, outlier_sd: float) -> tuple[float, float, np.ndarray, float, np.ndarray]:
    """Robust line t = a + b s; returns a, b, the 2x2 covariance of (a, b), residual RMS, inliers."""
    keep = np.ones(len(s), bool)
    a = b = 0.0
    design = np.column_stack([np.ones_like(s), s])
    for _ in range(6):
        d = design[keep]
        coef = np.linalg.solve(d.T @ d, d.T @ t[keep])
        a, b = float(coef[0]), float(coef[1])
        res = t - design @ coef
        med = float(np.median(res[keep]))
        scale = max(1.4826 * float(np.median(np.abs(res[keep] - med))), 1e-4)
        new = np.abs(res - med) <= outlier_sd * scale
        if new.sum() < 4 or np.array_equal(new, keep):
            break
        keep = new
    d = design[keep]
    res = t[keep] - d @ np.array([a, b])
    sigma2 = float(res @ res) / max(len(res) - 2, 1)
    cov = sigma2 * np.linalg.inv(d.T @ d)
    return a, b, cov, math.sqrt(float(np.mean(res * res))), keep


def _measure_bar(
    roi: np.ndarray,
    c0: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    s_all: np.ndarray,
    across: np.ndarray,
    a: float,
    b: float,
    sign: float,
    hw: float,
    outlier_sd: float,
) -> str | tuple[float, float, np.ndarray, float, int]:
    """Centre line t = a + b s of one bar (s along ``u``, t along ``v`` from ``c0``, px).

    Profiles across the bar at positions ``s_all``, each centred on the previous line (a, b),
    sampled at offsets ``across``. Each profile is divided by a straight line through its two
    ends (the illumination there: it multiplies the bar's level too, so dividing keeps the
    profile symmetric); the centroid of what stands out is the bar's centre on that profile.
    Returns (a, b, cov(a, b) 2x2, residual RMS, points used) or a reason.
    """
    h, w = roi.shape
    t_shift = a + b * s_all
    base = c0[None, :] + s_all[:, None] * u[None, :] + t_shift[:, None] * v[None, :]
    xs = base[:, 0:1] + across[None, :] * v[0]
    ys = base[:, 1:2] + across[None, :] * v[1]
    inside = (np.minimum(xs[:, 0], xs[:, -1]) >= 0) & (np.maximum(xs[:, 0], xs[:, -1]) <= w - 1)
    inside &= (np.minimum(ys[:, 0], ys[:, -1]) >= 0) & (np.maximum(ys[:, 0], ys[:, -1]) <= h - 1)
    prof = cv2.remap(roi, xs.astype(np.float32), ys.astype(np.float32), cv2.INTER_LINEAR).astype(np.float64)
    k = max(3, len(across) // 6)
    ends_t = np.concatenate([across[:k], across[-k:]])
    t_mean = float(ends_t.mean())
    et = ends_t - t_mean
    ends_y = np.concatenate([prof[:, :k], prof[:, -k:]], axis=1)
    level = ends_y.mean(axis=1)
    slope = (ends_y - level[:, None]) @ et / float(et @ et)
    background = level[:, None] + slope[:, None] * (across[None, :] - t_mean)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = sign * (prof / background - 1.0)
        mass = q.sum(axis=1)
        t_c = (q @ across) / mass
    ok = inside & np.isfinite(t_c) & (mass > 0) & (np.abs(t_c) < hw)
    if ok.sum() < 8:
        return f"only {int(ok.sum())} usable profiles across it"
    s_ok = s_all[ok]
    da, db, cov_ab, r_rms, keep = _line_fit(s_ok, t_c[ok], outlier_sd)
    # neighbouring profiles share pixels: inflate by their residual correlation
    res = (t_c[ok] - (da + db * s_ok))[keep]
    cov_ab = cov_ab * _correlation_factor(res)
    # back from the profile-centred offsets to offsets from the guess line
    return a + da, b + db, cov_ab, r_rms, int(keep.sum())


def _correlation_factor(res: np.ndarray, lags: int = 3) -> float:
    """1 + 2 sum_k rho_k over the first ``lags`` lags of a residual sequence (>= 1)."""
    r = res - res.mean()
    var = float(r @ r) / max(len(r), 1)
    if not var > 0 or len(r) < 10:
        return 1.0
    f = 1.0
    for k in range(1, lags + 1):
        f += 2.0 * float(r[k:] @ r[:-k]) / (len(r) - k) / var
    return max(f, 1.0)


def find_cross(image: np.ndarray, cfg: VisionConfig, *, keep_intermediates: bool = False) -> "FiducialResult":
    """Centre of a cross-shaped mark in an 8-bit frame; see the module docstring."""
    from daemon.vision.fiducial import FiducialResult, Intermediates, run_coarse_search

    coarse = run_coarse_search(image, cfg, keep_intermediates)

    def miss(reason: str, coverage: float = 0.0) -> FiducialResult:
        inter = Intermediates(coarse) if keep_intermediates else None
        return FiducialResult(False, reason, coverage=coverage, mark="cross", intermediates=inter)

    if coarse.region is None:
        return miss(coarse.reason)
    region: Region = coarse.region
    d = coarse.factor
    outline = small_to_full_px(region.outline_px, d)
    if len(region_outline(region, coarse.decimated.shape)) < len(region.outline_px):
        return miss("the cross touches the frame's border; its arms cannot all be measured")
    if len(outline) < 12:
        return miss("the mark's outline is too short for a cross")
    psi = cross_orientation(outline)
    c0 = small_to_full_px(np.array(region.centroid_px), d)
    axes = np.array([[math.cos(psi), math.sin(psi)], [-math.sin(psi), math.cos(psi)]])  # rows: bar directions
    rel = outline - c0
    half_len = float(np.max(np.abs(rel @ axes.T)))
    if not cfg.min_radius_px <= half_len <= cfg.max_radius_px:
        return miss(f"the mark's half-length {half_len:.1f} px is outside [{cfg.min_radius_px}, {cfg.max_radius_px}] px")
    # area of a cross of arm length 2L and width w is 4 L w - w^2, solved for w
    area_full = region.area_px * d * d
    length = 2.0 * half_len
    width = length - math.sqrt(max(length * length - area_full, 0.0))
    hw = 0.5 * width
    if not 1.0 <= hw < 0.5 * half_len:
        return miss(f"the mark does not look like a cross (bar half-width {hw:.1f} px, half-length {half_len:.1f} px)")
    margin = _ARM_MARGIN_PX + 3.0 * _PLACEMENT_SIGMA_PX
    s_near, s_far = hw + margin, half_len - margin
    if s_far - s_near < 4.0:
        return miss("the cross's arms are too short to measure")
    along = np.arange(s_near, s_far + 1e-9, cfg.spoke_step_px)
    s_all = np.concatenate([-along[::-1], along])
    across = np.arange(-(hw + margin + 2.0), hw + margin + 2.0 + 1e-9, 0.5)
    # one float copy of the cross's neighbourhood serves both bars and both passes
    reach = half_len + across[-1] + 4.0
    h, w = image.shape
    x0, y0 = max(int(c0[0] - reach), 0), max(int(c0[1] - reach), 0)
    x1, y1 = min(int(c0[0] + reach) + 2, w), min(int(c0[1] + reach) + 2, h)
    roi = image[y0:y1, x0:x1].astype(np.float32)
    origin = np.array([x0, y0], dtype=np.float64)
    sign = -1.0 if coarse.polarity == "dark" else 1.0
    lines = [(0.0, 0.0), (0.0, 0.0)]  # (a, b) of each bar's centre line; first pass: the guess
    for _ in range(2):
        # the second pass centres every profile on the first pass's line, so whatever the
        # window clips of the blurred edges, it clips symmetrically
        fits = []
        for bar in (0, 1):
            u = axes[bar]
            v = np.array([-u[1], u[0]])
            a, b = lines[bar]
            out = _measure_bar(roi, c0 - origin, u, v, s_all, across, a, b, sign, hw, cfg.outlier_sd)
            if isinstance(out, str):
                return miss(f"bar {bar}: {out}")
            fits.append(out)
        lines = [(f[0], f[1]) for f in fits]
    centre_lines = [(axes[i], np.array([-axes[i][1], axes[i][0]]), *fits[i][:3]) for i in (0, 1)]
    n_points = sum(f[4] for f in fits)
    n_profiles = 2 * len(s_all)
    rms = [f[3] for f in fits]
    coverage = n_points / max(n_profiles, 1)
    if max(rms) > cfg.max_rms_residual_px:
        return miss(f"bar centres scatter {max(rms):.3f} px RMS about a line; not a clean cross", coverage)
    # line i: points c0 + s u_i + (a_i + b_i s) v_i. Solve for the crossing (s0 on line 0, s1 on line 1).
    (u0, v0, a0, b0, c_0), (u1, v1, a1, b1, c_1) = centre_lines

    def crossing(p: np.ndarray) -> np.ndarray:
        a0_, b0_, a1_, b1_ = p
        m = np.column_stack([u0 + b0_ * v0, -(u1 + b1_ * v1)])
        s = np.linalg.solve(m, a1_ * v1 - a0_ * v0)
        return c0 + s[0] * u0 + (a0_ + b0_ * s[0]) * v0

    params = np.array([a0, b0, a1, b1])
    centre = crossing(params)
    # covariance by the Jacobian of the crossing in the four line parameters
    jac = np.empty((2, 4))
    for i in range(4):
        dp = np.zeros(4)
        dp[i] = 1e-6
        jac[:, i] = (crossing(params + dp) - crossing(params - dp)) / 2e-6
    cov_p = np.zeros((4, 4))
    cov_p[:2, :2] = c_0
    cov_p[2:, 2:] = c_1
    cov = jac @ cov_p @ jac.T
    return FiducialResult(
        found=True,
        reason="",
        center_px=(float(centre[0]), float(centre[1])),
        radius_px=half_len,
        covariance_px2=((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1]))),
        n_edge_points=n_points,
        rms_residual_px=float(max(rms)),
        coverage=coverage,
        mark="cross",
        polarity=coarse.polarity,
        contrast=coarse.contrast,
        blur_sigma_px=math.nan,
        intermediates=Intermediates(coarse) if keep_intermediates else None,
    )
