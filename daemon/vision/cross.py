"""The centre of a cross-shaped mark: the intersection of its two bars' centre lines.

A cross is two bars of width ``2 hw`` and length ``2 L`` crossing at their middles. Each bar is
measured away from the crossing and its ends, on its two arms, from profiles sampled *across*
the arm (one ``cv2.remap`` per bar and pass):

1. first pass, from the coarse centre: each profile's centre as the centroid of its
   background-subtracted intensity (exact for any profile symmetric about the bar's centre
   line, needs no edge width), a robust line through them; the bar's half-width and edge width
   from the same profiles;
2. model pass, profiles centred on the first lines: every profile fitted with a two-edge bar
   model (two logistic steps of shared width, linearised about the first line so that all
   profiles share one design matrix and one matrix product solves them all); its odd part
   gives the profile's centre offset from both edges at once. A weighted (by contrast
   squared) robust line through the centres is the bar's centre line.

The midpoint of a chord across a strip lies on the strip's centre line whatever the chord's
direction, so an orientation guess that is a few degrees off does not bias the centre points
(the line's slope takes it up). The centre is where the two lines cross; its covariance is the
pixel noise (measured from the profiles' misfits) propagated through each profile's linear
estimator, the interpolation's sharing of pixels between samples and between neighbouring
profiles, the line fits and the crossing.

Coordinates: (x = column, y = row) px, pixel centres at integers.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import TYPE_CHECKING

import cv2
import numpy as np

from daemon.vision._linalg import inv_spd
from daemon.vision.config import VisionConfig
from daemon.vision.edges import _K as _EDGE_K
from daemon.vision.edges import _median
from daemon.vision.fiducial import _SAMPLE_VARIANCE, _sample_noise_kernel
from daemon.vision.pipeline import Region, region_outline, small_to_full_px

if TYPE_CHECKING:
    from daemon.vision.fiducial import FiducialResult

# Profiles across an arm stop this far (px, plus 3 edge widths) from the crossing and the tip.
_ARM_MARGIN_PX = 2.0
# Edge width assumed when placing the first pass's profiles (px); the centroid itself needs none.
_PLACEMENT_SIGMA_PX = 3.0
# Sample step across a bar in the model pass (px).
_DT_PX = 0.5
# Profile spacing along a bar in the first pass, in units of spoke_step_px (it only has to
# place the model pass's profiles).
_FIRST_PASS_STRIDE = 3
# Widest edge width (px) the first pass's estimate is clipped to.
_MAX_SIGMA_PX = 6.0
# A profile whose misfit exceeds this multiple of the median misfit is not a clean bar.
_MISFIT_FACTOR = 3.0
# S(u) = (1 + tanh(K u)) / 2, the logistic step of ``edges`` (close to the Gaussian CDF).
_K = _EDGE_K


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


def _sample_bar(
    roi: np.ndarray, c0: np.ndarray, u: np.ndarray, v: np.ndarray, s_all: np.ndarray, across: np.ndarray, a: float, b: float
) -> tuple[np.ndarray, np.ndarray]:
    """Profiles (n, m) float64 across one bar at positions ``s_all`` along ``u`` from ``c0``,
    each centred on the line t = a + b s (t along ``v``) and sampled at offsets ``across``
    (bilinear, one ``cv2.remap``); and the (n,) mask of profiles wholly inside ``roi``."""
    h, w = roi.shape
    t_shift = a + b * s_all
    base = c0[None, :] + s_all[:, None] * u[None, :] + t_shift[:, None] * v[None, :]
    xs = base[:, 0:1] + across[None, :] * v[0]
    ys = base[:, 1:2] + across[None, :] * v[1]
    inside = (np.minimum(xs[:, 0], xs[:, -1]) >= 0) & (np.maximum(xs[:, 0], xs[:, -1]) <= w - 1)
    inside &= (np.minimum(ys[:, 0], ys[:, -1]) >= 0) & (np.maximum(ys[:, 0], ys[:, -1]) <= h - 1)
    prof = cv2.remap(roi, xs.astype(np.float32), ys.astype(np.float32), cv2.INTER_LINEAR).astype(np.float64)
    return prof, inside


def _centroid_bar(
    prof: np.ndarray, inside: np.ndarray, s_all: np.ndarray, across: np.ndarray, a: float, b: float,
    sign: float, hw: float, outlier_sd: float,
) -> str | tuple[float, float, float, float]:
    """First estimate of one bar's centre line from profiles centred on the guess (a, b).

    Each profile is divided by a straight line through its two ends (the illumination there:
    it multiplies the bar's level too, so dividing keeps the profile symmetric); the centroid
    of what stands out is the bar's centre on that profile. Needs no edge width and is
    unbiased for any symmetric profile, but weighs the noise of the whole window. Also the
    bar's half-width (area over the central level) and its edge width (the length of the
    profile between 16 % and 84 % of the central level, over the two edges).
    Returns (a, b, half-width, edge width) or a reason.
    """
    k = max(3, len(across) // 6)
    ends_t = np.concatenate([across[:k], across[-k:]])
    t_mean = float(ends_t.mean())
    et = ends_t - t_mean
    ends_y = np.concatenate([prof[:, :k], prof[:, -k:]], axis=1)
    level = ends_y.mean(axis=1)
    slope = (ends_y - level[:, None]) @ et / float(et @ et)
    background = level[:, None] + slope[:, None] * (across[None, :] - t_mean)
    dt = float(across[1] - across[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        q = sign * (prof / background - 1.0)
        mass = q.sum(axis=1)
        t_c = (q @ across) / mass
        centre = np.abs(across) < 0.5 * hw
        q0 = np.median(q[:, centre], axis=1)
        half = 0.5 * mass * dt / q0
        width = 0.25 * dt * np.count_nonzero(np.abs(q / q0[:, None] - 0.5) < 0.34, axis=1)
    ok = inside & np.isfinite(t_c) & (mass > 0) & (np.abs(t_c) < hw) & (q0 > 0)
    if ok.sum() < 8:
        return f"only {int(ok.sum())} usable profiles across it"
    da, db, _, _ = _weighted_line_fit(s_all[ok], t_c[ok], None, outlier_sd, 3)
    return a + da, b + db, _median(half[ok]), _median(width[ok])


def _bar_rows(across: np.ndarray, h: float, s: float, k: float) -> np.ndarray:
    """The two-edge bar model's design columns as rows (6, m): 1, t (1 + k B), B, D_c, D_h, D_s.

    B(t) = S((t + h) / s) - S((t - h) / s) is the bar (1 inside, S the logistic step of width
    s); D_c = S'(u-) - S'(u+), D_h = S'(u+) + S'(u-), D_s = S'(u+) u+ - S'(u-) u- with
    u+- = (t +- h) / s are s times its derivatives in the centre (-), the half-width and
    (-) the width. The columns 1, B, D_h, D_s are even in t, t (1 + k B) and D_c odd.
    """
    up = (across + h) / s
    um = (across - h) / s
    tp, tm = np.tanh(_K * up), np.tanh(_K * um)
    bar = 0.5 * (tp - tm)
    dp, dm = (0.5 * _K) * (1.0 - tp * tp), (0.5 * _K) * (1.0 - tm * tm)
    rows = np.empty((6, len(across)))
    rows[0] = 1.0
    rows[1] = across * (1.0 + k * bar)
    rows[2] = bar
    rows[3] = dm - dp
    rows[4] = dp + dm
    rows[5] = dp * up - dm * um
    return rows


def _model_bar(
    prof: np.ndarray, across: np.ndarray, h: float, s: float, k: float, iterations: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float]:
    """Two-edge model of every profile by linear least squares (one design for all profiles).

    y(t) = alpha + beta t (1 + k B) + gamma B + eps D_c + eta D_h + zeta D_s, linearised about a
    bar centred at t = 0 of half-width h and edge width s (``_bar_rows``). The centre offset
    is c = eps s / gamma; the half-width and width are first corrected ``iterations`` times by
    the medians of eta s / gamma and -zeta s / gamma over the profiles. Because the profile of
    a bar is even about its centre line (any symmetric blur), the odd columns alone give c, and
    a slightly wrong h or s only scales the (small: the profiles are centred on the previous
    line) offset c. Returns c, gamma, misfit (RMS grey levels) per profile, the P D' product,
    the rows and the inverse normal matrix, and the final h and s.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        for it in range(iterations + 1):
            rows = _bar_rows(across, h, s, k)
            inv = inv_spd(rows @ rows.T)
            pd = prof @ rows.T
            coef = pd @ inv
            if it == iterations:
                break
            gam = coef[:, 2]
            good = np.isfinite(gam) & (np.abs(gam) > 0)
            if not good.any():
                break
            dh = _median(coef[good, 4] / gam[good]) * s
            ds = -_median(coef[good, 5] / gam[good]) * s
            h = h + min(max(dh, -0.5 * s), 0.5 * s)
            s = min(max(s + ds, 0.7 * s), 1.5 * s)
        c = coef[:, 3] * s / coef[:, 2]
    rss = np.einsum("ij,ij->i", prof, prof) - np.einsum("ij,ij->i", coef, pd)
    misfit = np.sqrt(np.maximum(rss, 0.0) / prof.shape[1])
    return c, coef[:, 2], misfit, pd, rows, inv, h, s


@lru_cache(maxsize=64)
def _bar_kernels(n_half: int, dt_px: float, ds_px: float) -> np.ndarray:
    """(L + 1, m, m) covariances, per unit pixel noise variance, of the bilinear samples of one
    profile (L = 0) and of profiles L = 1, 2, .. steps ``ds_px`` apart (as long as they share
    pixels), for profiles sampled at offsets ``dt_px`` * (-n_half .. n_half). Read-only."""
    dk, kk = _sample_noise_kernel()
    across = dt_px * np.arange(-n_half, n_half + 1)
    dt2 = np.square(np.subtract.outer(across, across))
    mats = []
    lag = 0
    while lag * ds_px < dk[-1]:
        mats.append(np.interp(np.sqrt(dt2 + (lag * ds_px) ** 2), dk, kk))
        lag += 1
    out = np.stack(mats)
    out.setflags(write=False)
    return out


def _weighted_line_fit(
    s: np.ndarray, t: np.ndarray, w: np.ndarray | None, outlier_sd: float, iterations: int = 6
) -> tuple[float, float, np.ndarray, np.ndarray]:
    """Robust weighted line t = a + b s (weights ``w`` ~ 1 / variance, None: equal): points
    further than ``outlier_sd`` robust SDs (median absolute deviation) from the line are
    dropped and the line refitted. Returns a, b, the inlier mask and the normalised residuals
    sqrt(w) (t - a - b s) of all points."""
    w = np.ones_like(s) if w is None else w
    sw = np.sqrt(w)
    # columns w, w s, w s^2, w t, w s t: one sum over the kept rows gives the normal equations
    mom = np.stack([w, w * s, w * s * s, w * t, w * s * t], axis=1)
    keep = np.ones(len(s), bool)
    n_keep = len(s)
    a = b = 0.0
    z = np.zeros(len(s))
    for _ in range(iterations):
        m0, m1, m2, mt, mst = (mom[keep] if n_keep < len(s) else mom).sum(axis=0).tolist()
        det = m0 * m2 - m1 * m1
        if not det > 0:
            break
        a, b = (m2 * mt - m1 * mst) / det, (m0 * mst - m1 * mt) / det
        z = sw * (t - a - b * s)
        zk = z[keep]
        med = _median(zk)
        scale = max(1.4826 * _median(np.abs(zk - med)), 1e-12)
        new = np.abs(z - med) <= outlier_sd * scale
        n_new = int(np.count_nonzero(new))
        if n_new < 4 or np.array_equal(new, keep):
            break
        keep, n_keep = new, n_new
    return a, b, keep, z


def find_cross(image: np.ndarray, cfg: VisionConfig, *, keep_intermediates: bool = False) -> "FiducialResult":
    """Centre of a cross-shaped mark in an 8-bit frame; see the module docstring."""
    from daemon.vision.fiducial import FiducialResult, Intermediates, _relative_step, run_coarse_search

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
    normals = np.array([[-axes[i][1], axes[i][0]] for i in (0, 1)])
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
    step = cfg.spoke_step_px
    along = np.arange(s_near, s_far + 1e-9, step * _FIRST_PASS_STRIDE)
    s_all = np.concatenate([-along[::-1], along])
    across = np.arange(-(hw + margin + 2.0), hw + margin + 2.0 + 1e-9, 0.5)
    # one float copy of the cross's neighbourhood serves both bars and both passes
    reach = half_len + hw + cfg.edge_window_px + cfg.edge_window_sigmas * _MAX_SIGMA_PX + 4.0
    h, w = image.shape
    x0, y0 = max(int(c0[0] - reach), 0), max(int(c0[1] - reach), 0)
    x1, y1 = min(int(c0[0] + reach) + 2, w), min(int(c0[1] + reach) + 2, h)
    roi = image[y0:y1, x0:x1].astype(np.float32)
    origin = np.array([x0, y0], dtype=np.float64)
    cr = c0 - origin
    sign = -1.0 if coarse.polarity == "dark" else 1.0

    # -- first pass: profile centroids from the coarse guess (no edge width needed)
    first = []
    for bar in (0, 1):
        prof, inside = _sample_bar(roi, cr, axes[bar], normals[bar], s_all, across, 0.0, 0.0)
        out = _centroid_bar(prof, inside, s_all, across, 0.0, 0.0, sign, hw, cfg.outlier_sd)
        if isinstance(out, str):
            return miss(f"bar {bar}: {out}")
        first.append(out)
    sigma = min(max(0.5 * (first[0][3] + first[1][3]), 0.3), _MAX_SIGMA_PX)
    # the bar level relative to the background, for the illumination gradient's term
    k_rel = 1.0 / (1.0 + _relative_step(coarse)) - 1.0

    # -- model pass: profiles centred on the first lines, two-edge model, weighted line fits
    fits = []
    pooled_rss = pooled_expected = 0.0
    slope = max(abs(first[0][1]), abs(first[1][1]))
    for bar in (0, 1):
        a1, b1, h1, _ = first[bar]
        h1 = min(max(h1, 1.0), 0.5 * half_len)
        half_t = h1 + cfg.edge_window_px + cfg.edge_window_sigmas * sigma
        n_half = int(math.ceil(half_t / _DT_PX))
        across2 = _DT_PX * np.arange(-n_half, n_half + 1, dtype=np.float64)
        other_h = min(max(first[1 - bar][2], 1.0), 0.5 * half_len)
        # clear of the crossing (the other bar's blurred edge, tilted by the slope across the
        # window) and of the bar's ends
        near = other_h + 2.0 + 3.0 * sigma + half_t * slope
        far = half_len - 3.0 - 3.0 * sigma
        if far - near < 4.0:
            return miss("the cross's arms are too short to measure")
        along2 = np.arange(near, far + 1e-9, step)
        s2 = np.concatenate([-along2[::-1], along2])
        prof, inside = _sample_bar(roi, cr, axes[bar], normals[bar], s2, across2, a1, b1)
        c, gam, misfit, pd, rows, inv, h_fit, s_fit = _model_bar(prof, across2, h1, sigma, k_rel, 2)
        ok = inside & np.isfinite(c) & (gam * coarse.contrast > 0) & (np.abs(c) < 0.5 * h_fit)
        if ok.sum() < 8:
            return miss(f"bar {bar}: only {int(ok.sum())} usable profiles across it")
        # dust and scratches bend the profile even where they barely move the centre
        ok &= misfit <= _MISFIT_FACTOR * max(_median(misfit[ok]), 1e-3)
        if ok.sum() < 8:
            return miss(f"bar {bar}: only {int(ok.sum())} clean profiles across it")
        idx = np.flatnonzero(ok)
        da, db, keep, z = _weighted_line_fit(s2[idx], c[idx], gam[idx] ** 2, cfg.outlier_sd)
        used = idx[keep]
        # the noise: each c_j = (s / gamma_j) g . p_j, g the solve's row for eps
        mats = _bar_kernels(n_half, _DT_PX, step)
        g = rows.T @ inv[:, 3]
        q = (mats @ g) @ g
        w0 = rows @ mats[0] @ rows.T
        e_rss = len(across2) * _SAMPLE_VARIANCE - float(np.sum(inv * w0))
        # the misfits' part common to all profiles in proportion to their contrast is the
        # model's shape error, not noise
        gu = np.zeros(len(s2))
        gu[used] = gam[used]
        v = prof.T @ gu
        common = v - rows.T @ (inv @ (rows @ v))
        rss = len(across2) * float(misfit[used] @ misfit[used]) - float(common @ common) / max(float(gu @ gu), 1e-300)
        pooled_rss += max(rss, 0.0)
        pooled_expected += max(len(used) - 1, 1) * e_rss
        fits.append((a1 + da, b1 + db, s2, used, gam, s_fit, q, z[keep], len(s2), float(np.sqrt(np.mean(np.square((c[used] - da - db * s2[used])))))))
    sigma2 = pooled_rss / max(pooled_expected, 1e-12)
    cov_lines = []
    for a_, b_, s2, used, gam, s_fit, q, z_used, _, _ in fits:
        su = s2[used]
        x = np.column_stack([np.ones_like(su), su])
        wts = gam[used] ** 2
        sd = s_fit / np.abs(gam[used])  # per unit sqrt(q0 sigma2)
        lag = np.rint(np.abs(np.subtract.outer(su, su)) / step).astype(int)
        rho = np.where(lag < len(q), q[np.minimum(lag, len(q) - 1)], 0.0) / q[0]
        cmat = sigma2 * q[0] * rho * np.outer(sd, sd)
        xw = x * wts[:, None]
        a_inv = np.linalg.inv(xw.T @ x)
        cov_ab = a_inv @ (xw.T @ cmat @ xw) @ a_inv
        # excess scatter about the line over the noise model: a model violation, inflate
        expected = sigma2 * q[0] * s_fit**2 * max(len(su) - 2, 1)
        excess = float(z_used @ z_used) / max(expected, 1e-300)
        cov_lines.append(cov_ab * max(excess, 1.0))
    n_points = sum(len(f[3]) for f in fits)
    n_profiles = sum(f[8] for f in fits)
    rms = [f[9] for f in fits]
    coverage = n_points / max(n_profiles, 1)
    if max(rms) > cfg.max_rms_residual_px:
        return miss(f"bar centres scatter {max(rms):.3f} px RMS about a line; not a clean cross", coverage)
    # line i: points c0 + s u_i + (a_i + b_i s) v_i. Solve for the crossing (s0 on line 0, s1 on line 1).
    u0, u1 = axes
    v0, v1 = normals
    a0, b0, a1, b1 = fits[0][0], fits[0][1], fits[1][0], fits[1][1]

    def crossing(p: np.ndarray) -> np.ndarray:
        a0_, b0_, a1_, b1_ = p
        d0, d1 = u0 + b0_ * v0, u1 + b1_ * v1
        r = a1_ * v1 - a0_ * v0
        # s0 from s0 d0 - s1 d1 = r (Cramer's rule)
        s0 = (r[0] * -d1[1] + d1[0] * r[1]) / (d0[0] * -d1[1] + d1[0] * d0[1])
        return c0 + s0 * u0 + (a0_ + b0_ * s0) * v0

    params = np.array([a0, b0, a1, b1])
    centre = crossing(params)
    # covariance by the Jacobian of the crossing in the four line parameters
    jac = np.empty((2, 4))
    for i in range(4):
        dp = np.zeros(4)
        dp[i] = 1e-6
        jac[:, i] = (crossing(params + dp) - crossing(params - dp)) / 2e-6
    cov_p = np.zeros((4, 4))
    cov_p[:2, :2] = cov_lines[0]
    cov_p[2:, 2:] = cov_lines[1]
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
        blur_sigma_px=0.5 * (fits[0][5] + fits[1][5]),
        intermediates=Intermediates(coarse) if keep_intermediates else None,
    )
