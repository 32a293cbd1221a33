"""The centre of a cross-shaped mark: the intersection of its two bars' centre lines.

A cross is two bars of width ``2 hw`` and length ``2 L`` crossing at their middles. Each bar is
measured on its two arms, away from the crossing and its ends, from profiles across the arm:
a centroid pass places them, then a pixel-level two-edge bar model fitted to every profile
gives each profile's centre; a weighted robust line through the centres is the bar's centre
line, and the centre is where the two lines cross, with the pixel noise propagated to its
covariance. The steps are ``find_cross``'s helpers in order; docs/vision.md ("The cross")
derives them.

Coordinates: (x = column, y = row) px, pixel centres at integers.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import ndtr

from daemon.vision.config import VisionConfig
from daemon.vision.noise import profile_kernels
from daemon.vision.pipeline import (
    CoarseSearch,
    Region,
    relative_step,
    run_coarse_search,
    small_to_full_px,
)
from daemon.vision.result import FiducialResult, Intermediates
from daemon.vision.robust import MAD_TO_SD, median

# Profiles across an arm stop this far (px, plus 3 edge widths) from the crossing and the tip.
_ARM_MARGIN_PX = 2.0
# Edge width assumed when placing the first pass's profiles (px); the centroid itself needs none.
_PLACEMENT_SIGMA_PX = 3.0
# Profile spacing along a bar in the first pass, in units of spoke_step_px (it only has to
# place the model pass's profiles).
_FIRST_PASS_STRIDE = 3
# Sub-pixel shifts of the pixel profiles are rounded to 1 / this (px) to share designs.
_SHIFT_BINS = 32
# Pixel columns (rows) serve as profiles while they cross a bar within this tan(angle) of
# its normal; beyond, profiles are interpolated along the normal.
_PIXEL_TAN_MAX = 0.2
# Widest edge width (px) the first pass's estimate is clipped to.
_MAX_SIGMA_PX = 6.0
# A profile's bar contrast must lie within these factors of the bar's median (a cover over
# the arm removes the bar from the profile, or dims it).
_CONTRAST_RANGE = (0.7, 1.5)
# When one bar's median profile misfit exceeds the other's by this factor, both are measured
# again with windows reaching this far beyond the bars' edges (px, plus the edge widths).
_MISFIT_RATIO = 1.5
_NARROW_WINDOW_PX = 3.0
# A bar needs at least this many profiles across it.
_MIN_PROFILES = 8
# A bar that keeps less than this fraction of its planned profiles inside the frame runs along
# the frame's edge: its windows are narrowed, but reach at least _MIN_FRAME_WINDOW_PX beyond
# the bars' edges (plus the edge widths).
_MIN_KEPT = 0.5
_MIN_FRAME_WINDOW_PX = 1.5
# A foreign edge in the bars' windows: a step between neighbouring samples of a bar's median
# profile, beyond the bar's blurred edges, above this fraction of the bar's contrast (and well
# above the median's noise). The windows then stop this far (px, plus 2 edge widths) short of
# it, but reach at least _MIN_WINDOW_PX (plus 2 edge widths) beyond the bars' edges.
_FOREIGN_STEP = 0.08
_FOREIGN_CLEARANCE_PX = 1.5
_MIN_WINDOW_PX = 1.0
# Profiles within this far (px, plus 2 edge widths and the profiles' tilt across the window)
# along a bar of a covered stretch (at least 3 profiles without the bar) are left out: beside
# a cover its blurred edge, slightly oblique to the profiles, leans into them.
_GUARD_PX = 1.0
# A profile whose misfit exceeds this multiple of the median misfit is not a clean bar.
_MISFIT_FACTOR = 3.0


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


def _first_lines(
    roi: np.ndarray, cr: np.ndarray, axes: np.ndarray, normals: np.ndarray, s_all: np.ndarray,
    across: np.ndarray, sign: float, hw: float, outlier_sd: float,
) -> str | list[tuple[float, float, float, float]]:
    """First estimate of both bars' centre lines t = a + b s (s along ``axes[i]``, t along
    ``normals[i]`` from ``cr``) from profiles across them at ``s_all``, sampled at ``across``
    (bilinear, one ``cv2.remap`` for both bars).

    Each profile is divided by a straight line through its two ends (the illumination there:
    it multiplies the bar's level too, so dividing keeps the profile symmetric); the centroid
    of what stands out is the bar's centre on that profile. Needs no edge width and is
    unbiased for any symmetric profile, but weighs the noise of the whole window. Also the
    bar's half-width (area over the central level) and its edge width (the length of the
    profile between 16 % and 84 % of the central level, over the two edges).
    Returns per bar (a, b, half-width, edge width), or a reason.
    """
    n = len(s_all)
    base = cr[None, None, :] + s_all[None, :, None] * axes[:, None, :]  # (2, n, 2)
    xs = (base[:, :, 0:1] + across[None, None, :] * normals[:, None, 0:1]).reshape(2 * n, -1)
    ys = (base[:, :, 1:2] + across[None, None, :] * normals[:, None, 1:2]).reshape(2 * n, -1)
    h, w = roi.shape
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
    dt = float(across[1] - across[0])
    centre = np.abs(across) < 0.5 * hw
    with np.errstate(divide="ignore", invalid="ignore"):
        q = sign * (prof / background - 1.0)
        mass = q.sum(axis=1)
        t_c = (q @ across) / mass
        q0 = q[:, centre].mean(axis=1)
        half = 0.5 * mass * dt / q0
        width = 0.25 * dt * np.count_nonzero(np.abs(q / q0[:, None] - 0.5) < 0.34, axis=1)
    ok = inside & np.isfinite(t_c) & (mass > 0) & (q0 > 0)
    ok &= np.abs(t_c) < max(hw, float(across[-1]) - hw - 1.0)  # the bar whole inside the window
    out = []
    for bar in (0, 1):
        sl = slice(bar * n, (bar + 1) * n)
        okb = ok[sl]
        if okb.sum() < 8:
            return f"bar {bar}: only {int(okb.sum())} usable profiles across it"
        a, b, _, _ = _weighted_line_fit(s_all[okb], t_c[sl][okb], None, outlier_sd, 3)
        out.append((a, b, median(half[sl][okb]), median(width[sl][okb])))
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
        med = median(zk)
        scale = max(MAD_TO_SD * median(np.abs(zk - med)), 1e-12)
        new = np.abs(z - med) <= outlier_sd * scale
        n_new = int(np.count_nonzero(new))
        if n_new < 4 or np.array_equal(new, keep):
            break
        keep, n_keep = new, n_new
    return a, b, keep, z


@dataclass(frozen=True, eq=False)
class _PixelProfiles:
    """Pixels across one bar: ``pixels`` (n, m) grey levels, one profile per pixel column (or
    row, whichever runs across the bar). Pixel i of profile j lies at the signed distance
    ``grid_px[i] + phase_px[j]`` from the guess line along its unit ``normal``; ``line_px``
    (n, 2) is the guess line's point on each profile (roi coordinates); ``n_planned`` the
    profiles there would be if none left the frame."""

    pixels: np.ndarray
    grid_px: np.ndarray
    phase_px: np.ndarray
    line_px: np.ndarray
    normal: np.ndarray
    n_planned: int


def _pixel_profiles(
    roi: np.ndarray, cr: np.ndarray, u: np.ndarray, v: np.ndarray, a: float, b: float,
    near: float, far: float, m_half: int,
) -> _PixelProfiles | None:
    """The pixel columns (for a bar closer to horizontal; rows otherwise) that cross the guess
    line c + s u + (a + b s) v at near <= |s| <= far, each ``m_half`` pixels either side of
    it. No interpolation: the pixels' own values, independent noise. Profiles that would leave
    ``roi`` are left out; None when fewer than ``_MIN_PROFILES`` remain."""
    d = u + b * v
    nrm = math.hypot(float(d[0]), float(d[1]))
    normal = np.array([-d[1], d[0]]) / nrm
    if float(normal @ v) < 0:
        normal = -normal
    ax = 0 if abs(d[0]) >= abs(d[1]) else 1  # the pixel axis along the bar
    cx = 1 - ax
    l0 = cr + a * v
    ends = sorted((l0[ax] + near * d[ax], l0[ax] + far * d[ax]))
    pos = np.arange(math.ceil(ends[0]), math.floor(ends[1]) + 1, dtype=np.float64)
    ends = sorted((l0[ax] - far * d[ax], l0[ax] - near * d[ax]))
    neg = np.arange(math.ceil(ends[0]), math.floor(ends[1]) + 1, dtype=np.float64)
    along = np.concatenate([neg, pos])
    s = (along - l0[ax]) / d[ax]
    across = l0[cx] + s * d[cx]
    k = np.rint(across)[:, None] + np.arange(-m_half, m_half + 1, dtype=np.float64)[None, :]
    shape = roi.shape  # (rows, cols): index 0 is y
    planned = len(along)
    # profiles that would leave the frame are left out (an arm cut by the frame's edge)
    keep = (along >= 0) & (along <= shape[1 - ax] - 1) & (k[:, 0] >= 0) & (k[:, -1] <= shape[1 - cx] - 1)
    if np.count_nonzero(keep) < _MIN_PROFILES:
        return None
    along, across, k = along[keep], across[keep], k[keep]
    ia = along.astype(np.intp)[:, None]
    ik = k.astype(np.intp)
    pixels = (roi[ik, ia] if ax == 0 else roi[ia, ik]).astype(np.float64)
    nc = float(normal[cx])
    line = np.empty((len(along), 2))
    line[:, ax], line[:, cx] = along, across
    grid = nc * np.arange(-m_half, m_half + 1, dtype=np.float64)
    return _PixelProfiles(pixels, grid, nc * (k[:, 0] + m_half - across), line, normal, planned)


def _interp_profiles(
    roi: np.ndarray, cr: np.ndarray, u: np.ndarray, v: np.ndarray, a: float, b: float,
    near: float, far: float, m_half: int, step: float,
) -> _PixelProfiles | None:
    """Profiles along the normal of the guess line c + s u + (a + b s) v at near <= |s| <= far
    (``step`` px apart along it), sampled ``step`` px apart, ``m_half`` samples either side, by
    bilinear interpolation (one ``cv2.remap``): for a bar far from the pixel axes, where a pixel
    column would cut it obliquely. Profiles that would leave ``roi`` are left out; None when
    fewer than ``_MIN_PROFILES`` remain."""
    d = u + b * v
    normal = np.array([-d[1], d[0]]) / math.hypot(float(d[0]), float(d[1]))
    if float(normal @ v) < 0:
        normal = -normal
    along = np.arange(near, far + 1e-9, step)
    s = np.concatenate([-along[::-1], along])
    grid = step * np.arange(-m_half, m_half + 1, dtype=np.float64)
    line = (cr + a * v)[None, :] + s[:, None] * d[None, :]
    xs = line[:, 0:1] + grid[None, :] * normal[0]
    ys = line[:, 1:2] + grid[None, :] * normal[1]
    h, w = roi.shape
    planned = len(s)
    keep = (np.minimum(xs[:, 0], xs[:, -1]) >= 0) & (np.maximum(xs[:, 0], xs[:, -1]) <= w - 1)
    keep &= (np.minimum(ys[:, 0], ys[:, -1]) >= 0) & (np.maximum(ys[:, 0], ys[:, -1]) <= h - 1)
    if np.count_nonzero(keep) < _MIN_PROFILES:
        return None
    xs, ys, line = xs[keep], ys[keep], line[keep]
    pixels = cv2.remap(roi, xs.astype(np.float32), ys.astype(np.float32), cv2.INTER_LINEAR).astype(np.float64)
    return _PixelProfiles(pixels, grid, np.zeros(len(line)), line, normal, planned)


_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def _bar_design(dist: np.ndarray, h: float | np.ndarray, s: float | np.ndarray, k: float) -> np.ndarray:
    """(n, m, 6) design of the pixel-level two-edge bar model at distances ``dist`` (n, m), for
    half-width ``h`` and edge width ``s`` (scalars, or (n, 1) per row).

    A pixel's value is its unit box integrated over the Gaussian-blurred bar (exact for a bar
    along a pixel axis): B(x) = S(x + h) - S(x - h), S(x) = G(x + 1/2) - G(x - 1/2), G the
    antiderivative s (z Phi(z) + phi(z)), z = x / s, of the blurred step. Columns: 1,
    x (1 + k B), B, -dB/dx, dB/dh, dB/ds, whose coefficients are alpha, beta, gamma, gamma c,
    gamma dh and gamma ds for a bar at offset c of half-width h + dh and edge width s + ds.
    """
    z = np.stack([dist + (h + 0.5), dist + (h - 0.5), dist - (h - 0.5), dist - (h + 0.5)])
    z *= 1.0 / s
    cdf = ndtr(z)
    pdf = np.exp(-0.5 * z * z) * _INV_SQRT_2PI
    g = (z * cdf + pdf) * s
    out = np.empty(dist.shape + (6,))
    bar = (g[0] - g[1]) - (g[2] - g[3])
    out[..., 0] = 1.0
    out[..., 1] = dist * (1.0 + k * bar)
    out[..., 2] = bar
    out[..., 3] = (cdf[2] - cdf[3]) - (cdf[0] - cdf[1])
    out[..., 4] = (cdf[0] - cdf[1]) + (cdf[2] - cdf[3])
    out[..., 5] = (pdf[0] - pdf[1]) - (pdf[2] - pdf[3])
    return out


@dataclass(frozen=True, eq=False)
class _BarFit:
    """Per profile (n,), both bars' profiles in order: ``offset_px`` of the bar's centre from
    the guess line along the normal, ``gamma`` the bar's contrast (grey levels), ``misfit`` RMS
    residual (grey levels), ``rss`` residual sum of squares, ``var_unit`` the offset's variance
    and ``rss_unit`` the expected rss, both per unit pixel noise variance; ``rho`` (L + 1,) the
    correlation of offsets L profiles apart (1 and nothing else for independent pixels); per
    bar (2,): ``half_width_px`` and the edge width ``sigma_px``."""

    offset_px: np.ndarray
    gamma: np.ndarray
    misfit: np.ndarray
    rss: np.ndarray
    var_unit: np.ndarray
    rss_unit: np.ndarray
    rho: np.ndarray
    half_width_px: np.ndarray
    sigma_px: np.ndarray


def _robust_line(x: np.ndarray, y: np.ndarray, use: np.ndarray) -> np.ndarray:
    """y = a + b x through the points where ``use``, with those beyond 3 robust SDs of a first
    least-squares line left out, evaluated at every x; the median of y when the points are
    too few or too close together for a slope."""
    xs, ys = x[use], y[use]
    x0 = float(np.mean(xs))
    if len(xs) < 6 or float(np.ptp(xs)) < 4.0:
        return np.full(len(x), median(ys))
    keep = np.ones(len(xs), bool)
    for _ in range(2):
        dx = xs[keep] - x0
        b = float(dx @ (ys[keep] - ys[keep].mean())) / max(float(dx @ dx), 1e-12)
        a = float(ys[keep].mean())
        res = ys - a - b * (xs - x0)
        scale = max(MAD_TO_SD * median(np.abs(res - median(res))), 1e-3)
        keep = np.abs(res - median(res)) <= 3.0 * scale
        if np.count_nonzero(keep) < 6:
            return np.full(len(x), median(ys))
    return a + b * (x - x0)


def _fit_bars(
    profs: list[_PixelProfiles], h0: list[float], s0: float, k: float, kernels: np.ndarray | None = None,
    iterations: int = 2,
) -> _BarFit:
    """Least squares of the two-edge model (``_bar_design``) to every profile of both bars
    (profiles of equal length), Gauss-Newton: each profile's offset is updated on its own,
    each bar's half-width and edge width by the medians of its profiles' updates.

    A profile's pixels sit on a unit grid shifted by its own sub-pixel amount from the bar's
    centre, so each profile needs the design at its shift; the shifts are rounded to
    1/``_SHIFT_BINS`` px and one design per bar and distinct shift serves all the profiles that
    share it (few for a bar along a pixel axis); the offset is measured from the rounded shift,
    so the rounding only sets where the last step is linearised. ``kernels``
    (``noise.profile_kernels``) for interpolated samples, None for pixels (independent noise).
    """
    p = np.concatenate([pr.pixels for pr in profs])
    phase = np.concatenate([pr.phase_px for pr in profs])
    n0 = len(profs[0].pixels)
    bar = np.zeros(len(p), np.intp)
    bar[n0:] = 1
    grids = np.stack([pr.grid_px for pr in profs])
    h = np.array(h0, dtype=np.float64)
    s = np.array([s0, s0], dtype=np.float64)
    m = p.shape[1]
    c = np.zeros(len(p))
    rows = np.arange(len(p))
    # each profile's position along its bar (px): the guess line's point along the line
    along = np.concatenate([pr.line_px @ np.array([pr.normal[1], -pr.normal[0]]) for pr in profs])
    n_bins = 4 * _SHIFT_BINS  # shifts stay within +-2 px
    with np.errstate(divide="ignore", invalid="ignore"):
        for it in range(iterations + 1):
            bins = np.clip(np.rint((phase - c) * _SHIFT_BINS).astype(np.intp) + n_bins // 2, 0, n_bins - 1)
            key = bins + n_bins * bar
            present = np.flatnonzero(np.bincount(key, minlength=2 * n_bins))
            lookup = np.empty(2 * n_bins, np.intp)
            lookup[present] = np.arange(len(present))
            which = lookup[key]
            bar_u = present // n_bins
            shift = (present % n_bins - n_bins // 2) * (1.0 / _SHIFT_BINS)
            nu = len(shift)
            dmat = _bar_design(grids[bar_u] + shift[:, None], h[bar_u, None], s[bar_u, None], k)  # (u, m, 6)
            dt = dmat.transpose(0, 2, 1)
            normal_inv = np.linalg.inv(dt @ dmat)
            # every profile against every design in one product, then its own
            if nu <= 8:
                rhs = (p @ dmat.transpose(1, 0, 2).reshape(m, 6 * nu)).reshape(-1, nu, 6)[rows, which]
            else:  # a bar off the pixel axes: many shifts, each profile against its own design only
                rhs = np.einsum("jm,jmk->jk", p, dmat[which])
            coef = np.einsum("jk,jkl->jl", rhs, normal_inv[which])
            gam = coef[:, 2]
            # the model's bar sits at -e from the rounded shift: centre = phase - shift + e
            c_new = phase - shift[which] + coef[:, 3] / gam
            if it == iterations:
                break
            sj = s[bar]
            good = np.isfinite(c_new) & (np.abs(c_new - c) < 2.0 * sj + 1.0)
            for i, sl in enumerate((slice(0, n0), slice(n0, None))):
                g_i = good[sl]
                if np.count_nonzero(g_i) < 3:
                    continue
                # linearise about the bar's centre line, not each profile's noisy offset (the
                # noise is far below the edge width): fewer distinct shifts, the same answer.
                # A line, not a constant: the guess line's slope may be off (the first pass
                # pulled by a covered arm), and a profile linearised a pixel from its bar is
                # biased
                c[sl] = _robust_line(along[sl], c_new[sl], g_i)
                dh = median(coef[sl, 4][g_i] / gam[sl][g_i])
                ds = median(coef[sl, 5][g_i] / gam[sl][g_i])
                h[i] += min(max(dh, -0.5 * s[i]), 0.5 * s[i])
                s[i] = min(max(s[i] + ds, 0.7 * s[i]), 1.5 * s[i])
        if kernels is None:
            q0 = normal_inv[:, 3, 3]
            rss_unit = np.full(nu, m - 6.0)
            rho = np.ones(1)
        else:
            # offset = g . p / gamma with g = D N^-1 e_3: var g' M_0 g, covariance g' M_L g
            g = (dmat @ normal_inv[:, :, 3:])[:, :, 0]  # (u, m)
            q = np.einsum("um,lmn,un->ul", g, kernels, g)
            q0 = q[:, 0]
            rho = np.mean(q / q0[:, None], axis=0)
            # E[rss] = tr(M_0) - tr(N^-1 D' M_0 D)
            w0 = dt @ kernels[0] @ dmat
            rss_unit = np.trace(kernels[0]) - np.einsum("ukl,ulk->u", normal_inv, w0)
        var_unit = q0[which] / (gam * gam)
    rss = np.maximum(np.einsum("jm,jm->j", p, p) - np.einsum("jk,jk->j", coef, rhs), 0.0)
    misfit = np.sqrt(rss / m)
    return _BarFit(c_new, gam, misfit, rss, var_unit, rss_unit[which], rho, h, s)


@dataclass(frozen=True, eq=False)
class _CrossGeometry:
    """The cross as the coarse search sees it: centre ``c0`` (full-resolution px), orientation
    ``psi`` (rad), bar directions ``axes`` and their ``normals`` (rows, unit vectors), ``half_len`` and the bars'
    half-width ``hw`` (px); ``roi`` the float32 neighbourhood that serves both passes, ``cr``
    the centre in its coordinates (``c0 - origin``); ``sign`` -1 for a dark cross, +1 bright."""

    c0: np.ndarray
    psi: float
    axes: np.ndarray
    normals: np.ndarray
    half_len: float
    hw: float
    roi: np.ndarray
    origin: np.ndarray
    cr: np.ndarray
    sign: float


@dataclass(frozen=True, eq=False)
class _BarLine:
    """One bar's centre line t = a + b s (s along its axis, t along its normal, from c0): the
    used profiles' positions ``s_px`` and offset variances per unit pixel variance
    ``var_unit``, their normalised residuals ``z``, how many profiles were used of how many,
    the RMS of the centres about the line, the bar's edge width, the profiles' correlation
    ``rho`` at lags 0, 1, ... (one entry: independent), and the used profiles' summed residual
    sum of squares ``rss`` and its expectation per unit pixel variance ``rss_unit``."""

    a: float
    b: float
    s_px: np.ndarray
    var_unit: np.ndarray
    z: np.ndarray
    n_used: int
    n_profiles: int
    rms_px: float
    sigma_px: float
    rho: np.ndarray
    rss: float
    rss_unit: float


def _cross_geometry(image: np.ndarray, coarse: CoarseSearch, cfg: VisionConfig) -> _CrossGeometry | str:
    """Orientation, size and neighbourhood of the cross from the coarse region, or a reason."""
    assert coarse.region is not None
    region: Region = coarse.region
    d = coarse.factor
    outline = small_to_full_px(region.outline_px, d)
    if len(outline) < 12:
        return "the mark's outline is too short for a cross"
    psi = cross_orientation(outline)
    if region.touches_border:
        # cut by the frame: the centroid slides along the cut arm; the crossing is where the
        # region is widest (farthest from its own boundary)
        c0 = small_to_full_px(_crossing_from_region(coarse, region), d)
    else:
        c0 = small_to_full_px(np.array(region.centroid_px), d)
    axes = np.array([[math.cos(psi), math.sin(psi)], [-math.sin(psi), math.cos(psi)]])  # rows: bar directions
    normals = np.array([[-axes[i][1], axes[i][0]] for i in (0, 1)])
    half_len = float(np.max(np.abs((outline - c0) @ axes.T)))
    if not cfg.min_radius_px <= half_len <= cfg.max_radius_px:
        return f"the mark's half-length {half_len:.1f} px is outside [{cfg.min_radius_px}, {cfg.max_radius_px}] px"
    # area of a cross of arm length 2L and width w is 4 L w - w^2, solved for w
    length = 2.0 * half_len
    hw = 0.5 * (length - math.sqrt(max(length * length - region.area_px * d * d, 0.0)))
    if not 1.0 <= hw < 0.5 * half_len:
        return f"the mark does not look like a cross (bar half-width {hw:.1f} px, half-length {half_len:.1f} px)"
    reach = half_len + hw + cfg.edge_window_px + cfg.edge_window_sigmas * _MAX_SIGMA_PX + 4.0
    h, w = image.shape
    x0, y0 = max(int(c0[0] - reach), 0), max(int(c0[1] - reach), 0)
    x1, y1 = min(int(c0[0] + reach) + 2, w), min(int(c0[1] + reach) + 2, h)
    origin = np.array([x0, y0], dtype=np.float64)
    sign = -1.0 if coarse.polarity == "dark" else 1.0
    roi = image[y0:y1, x0:x1].astype(np.float32)
    return _CrossGeometry(c0, psi, axes, normals, half_len, hw, roi, origin, c0 - origin, sign)


def _crossing_from_region(coarse: CoarseSearch, region: Region) -> np.ndarray:
    """(x, y) on the shrunk frame where ``region`` is farthest from its boundary: the crossing
    of a cross's bars (the middle of the near-maximal pixels)."""
    mask = np.zeros(coarse.decimated.shape, np.uint8)
    cv2.drawContours(mask, [region.outline_px.astype(np.int32).reshape(-1, 1, 2)], -1, 1, thickness=-1)
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 3)
    top = float(dist.max())
    ys, xs = np.nonzero(dist >= top - 0.5)
    return np.array([float(xs.mean()), float(ys.mean())])


def _first_pass(geo: _CrossGeometry, cfg: VisionConfig) -> list[tuple[float, float, float, float]] | str:
    """``_first_lines`` on profiles placed from the coarse geometry (every third sample step
    along the arms, clear of the crossing and the tips)."""
    margin = _ARM_MARGIN_PX + 3.0 * _PLACEMENT_SIGMA_PX
    s_near, s_far = geo.hw + margin, geo.half_len - margin
    if s_far - s_near < 4.0:
        return "the cross's arms are too short to measure"
    along = np.arange(s_near, s_far + 1e-9, cfg.spoke_step_px * _FIRST_PASS_STRIDE)
    s_all = np.concatenate([-along[::-1], along])
    across = np.arange(-(geo.hw + margin + 2.0), geo.hw + margin + 2.0 + 1e-9, 1.0)
    return _first_lines(geo.roi, geo.cr, geo.axes, geo.normals, s_all, across, geo.sign, geo.hw, cfg.outlier_sd)


def _model_profiles(
    geo: _CrossGeometry, first: list[tuple[float, float, float, float]], sigma: float, cfg: VisionConfig,
    window_px: float | None = None,
) -> tuple[list[_PixelProfiles], list[float], np.ndarray | None] | str:
    """Profiles across each bar about the first lines: pixel columns (rows), or interpolated
    along the normal for a bar far from the pixel axes, reaching ``window_px`` (default
    ``edge_window_px``) plus ``edge_window_sigmas`` edge widths beyond the bar's edges.
    Returns the profiles, the bars' starting half-widths and the samples' noise kernels (None
    for pixels), or a reason."""
    step = cfg.spoke_step_px
    slope = max(abs(first[0][1]), abs(first[1][1]))
    hws = [min(max(f[2], 1.0), 0.5 * geo.half_len) for f in first]
    window = cfg.edge_window_px if window_px is None else window_px
    half_t = max(hws) + window + cfg.edge_window_sigmas * sigma
    # a pixel column (row) crosses a bar at the angle theta to its normal, so its pixels reach
    # half_t tan(theta) further along the bar than its centre
    tan_theta = max(abs(math.tan(geo.psi + math.atan(f[1]))) for f in first)
    use_pixels = tan_theta <= _PIXEL_TAN_MAX
    if use_pixels:
        m_half = math.ceil(half_t * math.sqrt(1.0 + tan_theta * tan_theta))
        kernels = None
    else:
        m_half = math.ceil(half_t / step)
        kernels = profile_kernels(m_half, step)
    profs = []
    for bar in (0, 1):
        a1, b1 = first[bar][:2]
        # clear of the crossing (the other bar's blurred edge, tilted by the slope across the
        # window) and of the bar's ends
        near = hws[1 - bar] + 1.0 + 2.0 * sigma + half_t * slope
        far = geo.half_len - 2.0 - 2.0 * sigma
        if use_pixels:
            near, far = near + half_t * tan_theta, far - half_t * tan_theta
        if far - near < 4.0:
            return "the cross's arms are too short to measure"
        args = (geo.roi, geo.cr, geo.axes[bar], geo.normals[bar], a1, b1, near, far, m_half)
        prof = _pixel_profiles(*args) if use_pixels else _interp_profiles(*args, step)
        if prof is None:
            return f"bar {bar}: its profiles leave the frame"
        profs.append(prof)
    return profs, hws, kernels


def _kept(placed: tuple[list[_PixelProfiles], list[float], np.ndarray | None]) -> float:
    """The smaller of the two bars' fractions of their planned profiles that lie in the frame."""
    return min(len(p.pixels) / max(p.n_planned, 1) for p in placed[0])


def _profiles_in_frame(
    geo: _CrossGeometry, first: list[tuple[float, float, float, float]], sigma: float, cfg: VisionConfig,
) -> tuple[tuple[list[_PixelProfiles], list[float], np.ndarray | None] | str, float]:
    """``_model_profiles`` with the configured window, and the window used. A bar running along
    the frame's edge, nearer to it than the window reaches, loses every profile across it (the
    profiles must lie in the frame) while an arm cut by the edge loses only those beyond it: so
    while a bar keeps less than ``_MIN_KEPT`` of its planned profiles, the windows are halved
    (down to ``_MIN_FRAME_WINDOW_PX`` beyond the bars' edges, plus the edge widths) and the
    narrower windows kept when more of the profiles lie in the frame."""
    window = cfg.edge_window_px
    placed = _model_profiles(geo, first, sigma, cfg)
    used = window
    while isinstance(placed, str) or _kept(placed) < _MIN_KEPT:
        window *= 0.5
        if window < _MIN_FRAME_WINDOW_PX:
            break
        narrower = _model_profiles(geo, first, sigma, cfg, window)
        if isinstance(narrower, str):
            continue
        if isinstance(placed, str) or _kept(narrower) > _kept(placed):
            placed, used = narrower, window
    return placed, used


def _foreign_reach(profs: list[_PixelProfiles], fit: _BarFit, contrast: float) -> float | None:
    """How far beyond the bars' edges (px) the profiles may reach and stop short of the nearest
    foreign straight edge parallel to a bar (a cover's), or None when the windows see none. The edge shows in a bar's median profile (its profiles' pixels by sample,
    all at nearly the same distance from the bar) as a step beyond the bar's blurred edges;
    it runs through every profile of that bar alike, so no test of single profiles sees it."""
    n0 = len(profs[0].pixels)
    nearest = math.inf
    for bar in (0, 1):
        prof = profs[bar]
        sl = slice(0, n0) if bar == 0 else slice(n0, None)
        ok = np.isfinite(fit.offset_px[sl]) & (fit.gamma[sl] * contrast > 0)
        if np.count_nonzero(ok) < _MIN_PROFILES:
            continue
        pix = prof.pixels[ok]
        med = np.median(pix, axis=0)
        step = np.abs(np.diff(med))
        # the samples' distance from the bar's centre (the profiles' phases differ by < 1 px)
        t = prof.grid_px + float(np.median(prof.phase_px[ok] - fit.offset_px[sl][ok]))
        t_mid = 0.5 * (t[1:] + t[:-1])
        hw, s_bar = float(fit.half_width_px[bar]), float(fit.sigma_px[bar])
        beyond = np.abs(t_mid) > hw + 3.0 * s_bar + 1.0
        noise = MAD_TO_SD * float(np.median(np.abs(np.diff(pix, axis=1) - np.diff(med)[None, :])))
        level = max(_FOREIGN_STEP * abs(float(np.median(fit.gamma[sl][ok]))), 6.0 * noise / math.sqrt(len(pix)))
        foreign = beyond & (step > level)
        if foreign.any():
            nearest = min(nearest, float(np.min(np.abs(t_mid[foreign]))) - hw)
    if not math.isfinite(nearest):
        return None
    s_fit = float(np.mean(fit.sigma_px))
    # at least a pixel of background beyond the blurred edges, even when the cover is closer
    return max(nearest - _FOREIGN_CLEARANCE_PX - 2.0 * s_fit, _MIN_WINDOW_PX + 2.0 * s_fit)


def _guard_covered(ok: np.ndarray, s_px: np.ndarray, arc_px: float, min_run: int = 3) -> np.ndarray:
    """``ok`` without the profiles within ``arc_px`` (along the bar) of a run of at least
    ``min_run`` neighbouring profiles that failed (a covered stretch, not a speck)."""
    order = np.argsort(s_px)
    bad = ~ok[order]
    if np.count_nonzero(bad) < min_run:
        return ok
    s_sorted = s_px[order]
    # runs of failed neighbours (a gap of more than 1.5 spacings breaks a run: the other arm)
    gaps = np.diff(s_sorted)
    spacing = float(np.median(gaps)) if len(gaps) else 1.0
    out = ok.copy()
    i, n = 0, len(bad)
    while i < n:
        if not bad[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and bad[j + 1] and gaps[j] <= 1.5 * spacing:
            j += 1
        if j - i + 1 >= min_run:
            near = (s_px >= s_sorted[i] - arc_px) & (s_px <= s_sorted[j] + arc_px)
            out &= ~near
        i = j + 1
    return out


def _bar_lines(
    geo: _CrossGeometry, profs: list[_PixelProfiles], fit: _BarFit, contrast: float, cfg: VisionConfig
) -> list[_BarLine] | str:
    """Each bar's weighted robust centre line through its clean profiles' centres, or a reason."""
    n0 = len(profs[0].pixels)
    lines = []
    for bar in (0, 1):
        prof = profs[bar]
        sl = slice(0, n0) if bar == 0 else slice(n0, None)
        off, gam, misfit = fit.offset_px[sl], fit.gamma[sl], fit.misfit[sl]
        ok = np.isfinite(off) & (gam * contrast > 0) & (np.abs(off) < 0.5 * fit.half_width_px[bar])
        if ok.sum() < 8:
            return f"bar {bar}: only {int(ok.sum())} usable profiles across it"
        # a cover over the arm leaves no bar, or a fainter one, in its profiles
        height = np.abs(gam)
        typical = median(height[ok])
        ok &= (height >= _CONTRAST_RANGE[0] * typical) & (height <= _CONTRAST_RANGE[1] * typical)
        # beside a covered stretch the cover's blurred, slightly oblique edge leans into the
        # profiles before their contrast shows it
        s_all = (prof.line_px - geo.cr) @ geo.axes[bar]
        # (the profiles' tilt from the bar's normal: a pixel column's; conservative for profiles
        # interpolated along the normal)
        nx, ny = abs(float(prof.normal[0])), abs(float(prof.normal[1]))
        tilt = min(nx, ny) / max(nx, ny, 1e-9)
        half_t = float(np.max(np.abs(prof.grid_px)))
        ok = _guard_covered(ok, s_all, _GUARD_PX + 2.0 * float(fit.sigma_px[bar]) + half_t * tilt)
        # dust and scratches bend the profile even where they barely move the centre
        ok &= misfit <= _MISFIT_FACTOR * max(median(misfit[ok]), 1e-3)
        if ok.sum() < 8:
            return f"bar {bar}: only {int(ok.sum())} clean profiles across it"
        idx = np.flatnonzero(ok)
        # each profile's centre point, in the bar's (s along, t across) coordinates from c0
        pts = prof.line_px[idx] + off[idx, None] * prof.normal[None, :] - geo.cr
        s_pt, t_pt = pts @ geo.axes[bar], pts @ geo.normals[bar]
        # variance of t per unit pixel variance: the offsets are along the normal, t along v
        var_unit = fit.var_unit[sl][idx] * float(prof.normal @ geo.normals[bar]) ** 2
        a, b, keep, z = _weighted_line_fit(s_pt, t_pt, 1.0 / var_unit, cfg.outlier_sd)
        used = idx[keep]
        res = t_pt[keep] - a - b * s_pt[keep]
        lines.append(_BarLine(
            a, b, s_pt[keep], var_unit[keep], z[keep], len(used), prof.n_planned,
            float(np.sqrt(np.mean(res * res))), float(fit.sigma_px[bar]), fit.rho,
            float(fit.rss[sl][used].sum()), float(fit.rss_unit[sl][used].sum()),
        ))
    return lines


def _line_covariance(line: _BarLine, sigma2: float, step_px: float) -> np.ndarray:
    """2x2 covariance of a bar line's (a, b): the profiles' offset variances (sigma2 per unit),
    correlated between interpolated neighbours, inflated by any excess scatter about the line."""
    wts = 1.0 / line.var_unit
    x = np.column_stack([np.ones_like(line.s_px), line.s_px])
    a_inv = np.linalg.inv((x * wts[:, None]).T @ x)
    rho = line.rho
    if len(rho) == 1:  # independent pixels: neighbouring profiles share none
        cov_ab = sigma2 * a_inv
    else:  # interpolated samples: neighbours L apart share pixels
        lag = np.rint(np.abs(np.subtract.outer(line.s_px, line.s_px)) / step_px).astype(int)
        corr = np.where(lag < len(rho), rho[np.minimum(lag, len(rho) - 1)], 0.0)
        sd = np.sqrt(line.var_unit)
        xw = x * wts[:, None]
        cov_ab = sigma2 * a_inv @ (xw.T @ (corr * np.outer(sd, sd)) @ xw) @ a_inv
    # excess scatter about the line over the noise model: a model violation, inflate
    excess = float(line.z @ line.z) / max(sigma2 * max(line.n_used - 2, 1), 1e-300)
    return cov_ab * max(excess, 1.0)


def _line_crossing(geo: _CrossGeometry, ab: list[tuple[float, float]]) -> np.ndarray:
    """Where the lines t = a_i + b_i s (s along ``geo.axes[i]``, t along ``geo.normals[i]``,
    from ``geo.c0``) cross (full-resolution px)."""
    (u0, u1), (v0, v1) = geo.axes, geo.normals
    (a0, b0), (a1, b1) = ab
    d0, d1 = u0 + b0 * v0, u1 + b1 * v1
    r = a1 * v1 - a0 * v0
    s0 = (r[0] * -d1[1] + d1[0] * r[1]) / (d0[0] * -d1[1] + d1[0] * d0[1])
    return geo.c0 + s0 * u0 + (a0 + b0 * s0) * v0


def _crossing(geo: _CrossGeometry, lines: list[_BarLine], covs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Where the two centre lines cross (full-resolution px) and its 2x2 covariance (the
    Jacobian of the crossing in the four line parameters, by central differences)."""
    u0, u1 = geo.axes
    v0, v1 = geo.normals

    def point(p: np.ndarray) -> np.ndarray:
        # line i: c0 + s u_i + (a_i + b_i s) v_i; s0 from s0 d0 - s1 d1 = r (Cramer's rule)
        a0, b0, a1, b1 = p
        d0, d1 = u0 + b0 * v0, u1 + b1 * v1
        r = a1 * v1 - a0 * v0
        s0 = (r[0] * -d1[1] + d1[0] * r[1]) / (d0[0] * -d1[1] + d1[0] * d0[1])
        return geo.c0 + s0 * u0 + (a0 + b0 * s0) * v0

    params = np.array([lines[0].a, lines[0].b, lines[1].a, lines[1].b])
    jac = np.empty((2, 4))
    for i in range(4):
        dp = np.zeros(4)
        dp[i] = 1e-6
        jac[:, i] = (point(params + dp) - point(params - dp)) / 2e-6
    cov_p = np.zeros((4, 4))
    cov_p[:2, :2], cov_p[2:, 2:] = covs
    return point(params), jac @ cov_p @ jac.T


def find_cross(image: np.ndarray, cfg: VisionConfig, *, keep_intermediates: bool = False) -> FiducialResult:
    """Centre of a cross-shaped mark in a grey frame; see the module docstring."""
    coarse = run_coarse_search(image, cfg, keep_intermediates)

    def miss(reason: str, coverage: float = 0.0) -> FiducialResult:
        inter = Intermediates(coarse) if keep_intermediates else None
        return FiducialResult(False, reason, coverage=coverage, mark="cross", intermediates=inter)

    geo = _cross_geometry(image, coarse, cfg) if coarse.region is not None else coarse.reason
    if isinstance(geo, str) and cfg.polarity == "auto" and coarse.polarity in ("dark", "bright"):
        # a large structure of the other polarity (a bright strip over a dark cross) can
        # outweigh the cross in the automatic choice: try the other polarity before giving up
        other = "bright" if coarse.polarity == "dark" else "dark"
        again = run_coarse_search(image, dataclasses.replace(cfg, polarity=other), keep_intermediates)
        geo2 = _cross_geometry(image, again, cfg) if again.region is not None else again.reason
        if not isinstance(geo2, str):
            coarse, geo = again, geo2
    if isinstance(geo, str):
        return miss(geo)
    first = _first_pass(geo, cfg)
    if isinstance(first, str):
        return miss(first)
    # the coarse centre slides along an arm that is cut or covered: when the first lines cross
    # more than a pixel away from it, place the profiles again from their crossing
    cross0 = _line_crossing(geo, [(f[0], f[1]) for f in first])
    if np.all(np.isfinite(cross0)) and float(np.hypot(*(cross0 - geo.c0))) > 1.0:
        moved = dataclasses.replace(geo, c0=cross0, cr=cross0 - geo.origin)
        again = _first_pass(moved, cfg)
        if not isinstance(again, str):
            geo, first = moved, again
    # the profiles' width includes the pixel box and the interpolation (~0.3 px^2 together)
    width = 0.5 * (first[0][3] + first[1][3])
    sigma = min(max(math.sqrt(max(width * width - 0.3, 0.0)), 0.15), _MAX_SIGMA_PX)
    placed, frame_window = _profiles_in_frame(geo, first, sigma, cfg)
    if isinstance(placed, str):
        return miss(placed)
    profs, hws, kernels = placed
    # the bar level relative to the background, for the illumination gradient's term
    k_rel = 1.0 / (1.0 + relative_step(coarse)) - 1.0
    fit = _fit_bars(profs, hws, sigma, k_rel, kernels)
    # the pixel noise is the same under both bars: when one bar's profiles misfit far more than
    # the other's, a straight edge (a cover's, parallel to that bar) runs through its windows
    # and shifts them all alike; measure again with narrow windows
    n0 = len(profs[0].pixels)
    m0, m1 = median(fit.misfit[:n0]), median(fit.misfit[n0:])
    # a cover's edge parallel to a bar in the windows: stop the windows short of it, placed
    # with the bars' fitted edge width (the first pass's is widened by the cover's edge)
    reach = _foreign_reach(profs, fit, coarse.contrast)
    sigma_w = sigma
    if reach is not None:
        sigma_w = min(max(float(np.mean(fit.sigma_px)), 0.15), _MAX_SIGMA_PX)
        window = reach - cfg.edge_window_sigmas * sigma_w
    elif max(m0, m1) > _MISFIT_RATIO * max(min(m0, m1), 1e-6):
        window = _NARROW_WINDOW_PX
    else:
        window = None
    if window is not None and window < frame_window:
        narrow = _model_profiles(geo, first, sigma_w, cfg, window)
        if not isinstance(narrow, str):
            profs, hws, kernels = narrow
            fit = _fit_bars(profs, hws, sigma_w, k_rel, kernels)
    lines = _bar_lines(geo, profs, fit, coarse.contrast, cfg)
    if isinstance(lines, str):
        return miss(lines)
    # the pixel noise, pooled over both bars' used profiles
    sigma2 = sum(line.rss for line in lines) / max(sum(line.rss_unit for line in lines), 1e-12)
    covs = [_line_covariance(line, sigma2, cfg.spoke_step_px) for line in lines]
    n_points = sum(line.n_used for line in lines)
    coverage = n_points / max(sum(line.n_profiles for line in lines), 1)
    rms = max(line.rms_px for line in lines)
    if rms > cfg.max_rms_residual_px:
        return miss(f"bar centres scatter {rms:.3f} px RMS about a line; not a clean cross", coverage)
    centre, cov = _crossing(geo, lines, covs)
    return FiducialResult(
        found=True,
        reason="",
        center_px=(float(centre[0]), float(centre[1])),
        radius_px=geo.half_len,
        covariance_px2=((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1]))),
        n_edge_points=n_points,
        rms_residual_px=rms,
        coverage=coverage,
        mark="cross",
        polarity=coarse.polarity,
        contrast=coarse.contrast,
        blur_sigma_px=0.5 * (lines[0].sigma_px + lines[1].sigma_px),
        intermediates=Intermediates(coarse) if keep_intermediates else None,
    )
