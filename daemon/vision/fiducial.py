"""``find_fiducial``: the mark's centre to a hundredth of a pixel, with its covariance.

Coordinates: (x = column, y = row) in full-resolution pixels, pixel centres at integers
(OpenCV's convention): the centre of a 768 x 494 frame is (383.5, 246.5).

The circle pipeline (docs/vision.md has the details and the reasons):
1. any frame to grey levels (``frame.as_grey``); coarse search on the shrunk frame
   (``pipeline.coarse_search``); when several regions stand out, the one circular region; the
   seed circle from its outline (Kåsa, or RANSAC when part of the outline is not on one circle).
   The radius limits apply to the fitted circle, never to the seed;
2. first spoke pass from the seed (wide windows, area-balance edges, a first edge width, a
   robust linear fit); when it finds the edge on too few spokes, an edge search over a wide
   range of radii and the first pass again;
3. model passes from the previous circle: per-spoke edge models linearised about the predicted
   edge (``edges.edges_linearised``), the spokes whose profile is not a clean edge of this mark
   left out (outside the frame, another step height, a bent profile, an edge off the others',
   beside a covered stretch), a robust geometric fit of the visible arc; repeated when it moved
   the circle by more than a fraction of the edge width;
4. the covariance from the pixel noise (measured from the profiles' misfits) propagated
   through each spoke's edge estimator and the circle fit over the used spokes
   (``_centre_covariance``): a shorter arc gets a larger covariance.

Every way of failing returns ``found=False`` with a reason; nothing raises for a bad frame.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from daemon.errors import FitError
from daemon.vision import _kernels
from daemon.vision._linalg import inv_spd, solve_spd
from daemon.vision._records import quick_init
from daemon.vision.config import VisionConfig
from daemon.vision.cross import find_cross
from daemon.vision.edges import (
    EdgeEstimates,
    EdgeModel,
    Spokes,
    edges_by_area,
    edges_linearised,
    sample_spoke_window,
    spoke_angles,
)
from daemon.vision.fit import Circle, GeometricFit, fit_circle_kasa, fit_circle_ransac
from daemon.vision.frame import as_grey
from daemon.vision.noise import SAMPLE_VARIANCE, spoke_window_kernels
from daemon.vision.pipeline import (
    CoarseSearch,
    region_outline,
    relative_step,
    run_coarse_search,
)
from daemon.vision.result import FiducialResult, Intermediates, SpokePass
from daemon.vision.robust import MAD_TO_SD, median

__all__ = ["FiducialResult", "Intermediates", "SpokePass", "find_fiducial", "fit_spoke_circle", "run_coarse_search"]

# First-pass spokes: a fixed window wide enough for the coarse centre's error plus a 3 px blur.
_PASS1_HALF_WINDOW_PX = 10.0
# Widest edge width (px) the first pass can measure; wider edges are clipped to it.
_MAX_SIGMA_PX = 6.0
# The model pass's windows reach at most this fraction of the radius inwards (a small mark).
_WINDOW_RADIUS_FRACTION = 0.8
# A model pass is repeated (at most this many times) when it moved the circle by more than
# this many edge widths: its linearisation about the predicted edge was too far off.
_MAX_MOVE_SIGMAS = 0.3
_MAX_EXTRA_PASSES = 2
# A spoke whose profile misfit exceeds this multiple of the median misfit is not a clean edge.
_MISFIT_FACTOR = 3.0


def find_fiducial(
    image: np.ndarray, config: VisionConfig | None = None, *, keep_intermediates: bool = False
) -> FiducialResult:
    """Find the fiducial mark in a grey frame and measure its centre.

    Any array is accepted (``frame.as_grey``: mono8, mono16, float, colour); returns a
    ``FiducialResult``, with ``found=False`` and a reason when the frame cannot be used, there
    is no mark, more than one, too little of it visible, or a fit that cannot be trusted.
    Never raises for a frame. With ``keep_intermediates`` the result carries every
    intermediate image and estimate.
    """
    cfg = config or VisionConfig()
    img, reason = as_grey(image, cfg.bit_depth, cfg.decimation)
    if img is None:
        return FiducialResult(False, reason, mark=cfg.mark)
    try:
        # degenerate frames meet divisions by zero and the like: their results are checked for
        # being finite, the warnings say nothing more
        with np.errstate(all="ignore"):
            if cfg.mark == "cross":
                return find_cross(img, cfg, keep_intermediates=keep_intermediates)
            return _find_circle(img, cfg, keep_intermediates)
    except Exception as exc:  # noqa: BLE001 - a frame never ends the caller's loop
        return FiducialResult(False, f"internal error on this frame ({type(exc).__name__}: {exc})", mark=cfg.mark)


def _find_circle(img: np.ndarray, cfg: VisionConfig, keeping: bool) -> FiducialResult:
    """The circle pipeline (module docstring) on a grey frame from ``as_grey``."""
    coarse = run_coarse_search(img, cfg, keeping)
    passes: list[SpokePass] = []
    c0: Circle | None = None

    def miss(reason: str, coverage: float = 0.0) -> FiducialResult:
        inter = Intermediates(coarse, c0, tuple(passes)) if keeping else None
        return FiducialResult(False, reason, coverage=coverage, mark=cfg.mark, intermediates=inter)

    if coarse.region is None and len(coarse.regions) > 1:
        coarse = _pick_circle_region(coarse, cfg)
    if coarse.region is None:
        return miss(coarse.reason)
    seed = _seed_circle(coarse, cfg)
    if isinstance(seed, str):
        return miss(seed)
    c0 = seed
    # the spokes' count from the seed's radius, within the configured limits (the limits
    # themselves apply to the fitted circle)
    r_spokes = min(max(c0.radius_px, cfg.min_radius_px), cfg.max_radius_px)
    n_final = int(min(max(round(2.0 * math.pi * r_spokes / cfg.spoke_spacing_px), cfg.min_spokes), cfg.max_spokes))
    n_early = max(cfg.min_spokes, n_final // 4)

    # -- first pass from the seed; when it finds the edge on too few of the spokes that can see
    # it, the seed was wrong: search the edge over a wide range of radii, then again
    first = _first_pass(img, c0, n_early, coarse, cfg)
    passes.append(first.record)
    if not first.trusted:
        found = _search_pass(img, c0, n_early, coarse, cfg)
        if found.fit is not None:
            passes.append(found.record)
            first = _first_pass(img, found.fit.circle, n_early, coarse, cfg)
            passes.append(first.record)
    if first.fit is None:
        return miss(first.reason)
    sigma = first.sigma_px
    fit = first.fit

    # -- model passes, each from the previous circle; the last with the full number of spokes
    rel_step = _relative_step(first, coarse)
    circle = fit.circle
    extra = 0
    k = 0
    while k < cfg.refinements + extra:
        last = k >= cfg.refinements - 1
        n = n_final if last else n_early
        half = min(cfg.edge_window_px + cfg.edge_window_sigmas * sigma, _WINDOW_RADIUS_FRACTION * circle.radius_px)
        out = _model_pass(img, circle, n, half, sigma, rel_step, coarse, cfg, 2 if k == 0 else 1)
        passes.append(out.record)
        if out.frame_coverage < cfg.min_coverage:
            return miss(
                f"the mark is mostly outside the frame ({out.frame_coverage:.0%} of its edge inside; "
                f"min_coverage {cfg.min_coverage})",
                out.coverage,
            )
        if out.fit is None:
            return miss(out.reason, out.coverage)
        moved = math.hypot(out.fit.circle.x_px - circle.x_px, out.fit.circle.y_px - circle.y_px)
        moved = max(moved, abs(out.fit.circle.radius_px - circle.radius_px))
        circle, sigma, fit = out.fit.circle, out.model.sigma_px, out.fit
        k += 1
        # the edge model is linearised about the predicted edge: when the pass moved the circle
        # by more than a fraction of the edge width (its start was pulled by a cover or specks),
        # measure again from where it ended
        if k == cfg.refinements + extra and moved > _MAX_MOVE_SIGMAS * sigma and extra < _MAX_EXTRA_PASSES:
            extra += 1
    n_seen = int(np.count_nonzero(out.record.spokes.inside))
    inliers = out.record.inliers
    n_used = int(np.count_nonzero(inliers))
    outlier_fraction = 1.0 - n_used / max(n_seen, 1)
    if outlier_fraction > cfg.max_outlier_fraction:
        return miss(
            f"{outlier_fraction:.0%} of the edge seen in the frame is not on one circle "
            f"(max_outlier_fraction {cfg.max_outlier_fraction})",
            out.coverage,
        )
    if n_used < cfg.min_edge_points:
        return miss(_reason_few(n_used, n_final, cfg), out.coverage)
    if fit.rms_residual_px > cfg.max_rms_residual_px:
        return miss(
            f"edge points scatter {fit.rms_residual_px:.3f} px RMS about the circle "
            f"(max_rms_residual_px {cfg.max_rms_residual_px}); not a clean circle",
            out.coverage,
        )
    x, y, r = fit.circle
    if not cfg.min_radius_px <= r <= cfg.max_radius_px:
        return miss(f"the mark's radius {r:.1f} px is outside [{cfg.min_radius_px}, {cfg.max_radius_px}] px", out.coverage)
    cov = _centre_covariance(out.record.spokes, out.model, inliers, fit.residuals_px)
    rows = cov[:2, :2].tolist()  # Python floats, as float() of each entry
    return FiducialResult(
        found=True,
        reason="",
        center_px=(x, y),
        radius_px=r,
        covariance_px2=(tuple(rows[0]), tuple(rows[1])),
        n_edge_points=n_used,
        rms_residual_px=fit.rms_residual_px,
        coverage=out.coverage,
        mark=cfg.mark,
        polarity=coarse.polarity,
        contrast=coarse.contrast,
        blur_sigma_px=sigma,
        intermediates=Intermediates(coarse, c0, tuple(passes)) if keeping else None,
    )


# The coarse outline is trusted as a circle when every outline pixel lies within this many
# shrunk pixels of its Kåsa circle; otherwise RANSAC finds the circle among the outliers.
_OUTLINE_TOLERANCE_PX = 1.5
# A region whose best circle is supported on less than this fraction of its circumference is
# not a circular mark (a straight structure, the frame's border).
_MIN_SUPPORT = 0.3


def _outline_circle(outline: np.ndarray, cfg: VisionConfig, d: int) -> tuple[Circle, float, int] | str:
    """The circle of a region's outline (shrunk px), its support (the fraction of its
    circumference the outline follows) and the count of outline pixels on it, or a reason."""
    try:
        c = fit_circle_kasa(outline)
        res = np.abs(np.hypot(outline[:, 0] - c.x_px, outline[:, 1] - c.y_px) - c.radius_px)
        if float(res.max()) <= _OUTLINE_TOLERANCE_PX:
            return c, float(len(outline)) / max(2.0 * math.pi * c.radius_px, 1e-9), len(outline)
        limits = (0.5 * cfg.min_radius_px / d, 1.5 * cfg.max_radius_px / d)
        c, inl, support = fit_circle_ransac(outline, _OUTLINE_TOLERANCE_PX, limits)
        return c, support, int(np.count_nonzero(inl))
    except FitError as exc:
        return f"the mark's outline is not a circle ({exc})"


def _pick_circle_region(coarse: CoarseSearch, cfg: VisionConfig) -> CoarseSearch:
    """When several regions stand out, the one with by far the longest circular outline (a
    straight structure's pieces or the frame's dark corners follow no circle for long); else
    ``coarse`` unchanged (two marks stay two marks)."""
    shape = coarse.decimated.shape
    big = [r for r in coarse.regions if r.area_px >= cfg.second_mark_area_fraction * coarse.regions[0].area_px]
    scored = []
    for region in big:
        outline = region_outline(region, shape)
        if len(outline) < 6:
            continue
        got = _outline_circle(outline, cfg, coarse.factor)
        if not isinstance(got, str) and got[1] >= _MIN_SUPPORT:
            scored.append((got[2], region))
    scored.sort(key=lambda t: -t[0])
    if not scored or (len(scored) > 1 and scored[1][0] > 0.5 * scored[0][0]):
        return coarse
    return dataclasses.replace(coarse, region=scored[0][1], reason="")


def _seed_circle(coarse: CoarseSearch, cfg: VisionConfig) -> Circle | str:
    """The coarse circle (full-resolution px) from the region's outline, without the pixels on
    the frame's border; RANSAC when part of the outline is not on one circle."""
    assert coarse.region is not None
    d = coarse.factor
    if _kernels.ENABLED:
        h, w = coarse.decimated.shape
        status, x, y, r, _, within = _kernels.outline_kasa(coarse.region.outline_px, float(w), float(h), _OUTLINE_TOLERANCE_PX)
        if status == 0 and within:  # else RANSAC or a reason: as below
            return Circle((x + 0.5) * d - 0.5, (y + 0.5) * d - 0.5, r * d)
    outline = region_outline(coarse.region, coarse.decimated.shape)
    if len(outline) < 6:
        return "the mark's outline is too short to fit a circle"
    got = _outline_circle(outline, cfg, d)
    if isinstance(got, str):
        return got
    cs = got[0]
    # on the shrunk frame: the fit is equivariant under scaling and shifts
    return Circle((cs.x_px + 0.5) * d - 0.5, (cs.y_px + 0.5) * d - 0.5, cs.radius_px * d)


@quick_init
@dataclass(frozen=True, eq=False)
class _FirstPass:
    """A pass that places the model pass: its record, circle fit (None: gave up, ``reason``),
    edge width, and whether it saw the edge on enough of the spokes that could see it."""

    record: SpokePass
    fit: GeometricFit | None
    sigma_px: float
    trusted: bool
    reason: str = ""


def _first_pass(img: np.ndarray, c0: Circle, n: int, coarse: CoarseSearch, cfg: VisionConfig) -> _FirstPass:
    """Wide windows about ``c0``'s edge, area-balance edges, a first edge width, a robust linear
    circle fit started by least median of squares."""
    d = coarse.factor
    half1 = min(max(_PASS1_HALF_WINDOW_PX, 1.5 * d), 0.8 * c0.radius_px)
    m1 = math.ceil(2.0 * half1 + 0.5)  # the length of arange(-half1, half1 + 0.5, 1)
    s1 = sample_spoke_window(img, (c0.x_px, c0.y_px), n, c0.radius_px, -half1, 1.0, m1)
    e1 = edges_by_area(s1)
    if _kernels.ENABLED:
        ok1, n_ok, n_inside, sigma_med = _kernels.first_select(e1.ok, e1.contrast, e1.sigma_px, s1.inside,
                                                                float(coarse.contrast))
    else:
        ok1 = e1.ok & (e1.contrast * coarse.contrast < 0)  # outer minus inner = -(mark - background)
        n_ok = int(np.count_nonzero(ok1))
        n_inside = int(np.count_nonzero(s1.inside))
        sigma_med = math.nan
    if n_ok < max(6, 0.25 * cfg.min_coverage * n):
        return _FirstPass(SpokePass(s1, e1, ok1, None), None, math.nan, False,
                          f"the mark's edge was found on only {n_ok} of {n} spokes")
    if not _kernels.ENABLED:
        sigma_med = median(e1.sigma_px[ok1])
    sigma = min(max(sigma_med, 0.3), _MAX_SIGMA_PX)
    try:
        fit, inl = fit_spoke_circle(s1, e1.radius_px, ok1, cfg.outlier_sd, polish=False)
        n_inl = np.count_nonzero(inl)
        if n_inl < 0.8 * n_ok:
            # many outliers may have pulled the least-squares start: start from least median
            start = _lmeds_start(s1, e1.radius_px, ok1)
            fit, inl = fit_spoke_circle(s1, e1.radius_px, start, cfg.outlier_sd, polish=False)
            n_inl = np.count_nonzero(inl)
    except FitError as exc:
        return _FirstPass(SpokePass(s1, e1, ok1, None), None, sigma, False, f"the first circle fit failed ({exc})")
    # the edge seen on at least half the spokes whose windows are in the frame
    trusted = n_inl >= 0.5 * max(n_inside, 1) and abs(fit.circle.radius_px - c0.radius_px) < half1
    return _FirstPass(SpokePass(s1, e1, inl, fit.circle), fit, sigma, bool(trusted))


def _search_pass(img: np.ndarray, c0: Circle, n: int, coarse: CoarseSearch, cfg: VisionConfig) -> _FirstPass:
    """The edge along each spoke from ``c0``'s centre over radii 0.5-1.6 times its radius (the
    strongest step of the mark's polarity), then a robust circle: for a seed that the coarse
    region got wrong (a mark larger than its region, a region merged with a neighbour)."""
    r_lo = max(2.0, 0.5 * min(c0.radius_px, cfg.max_radius_px))
    r_hi = max(min(1.6 * c0.radius_px, 1.2 * cfg.max_radius_px), r_lo + 8.0)
    m = math.ceil(r_hi - r_lo) + 1
    sp = sample_spoke_window(img, (c0.x_px, c0.y_px), n, r_lo, 0.0, 1.0, m)
    sign = -1.0 if coarse.contrast < 0 else 1.0  # outward, a dark mark's edge rises
    p = sp.profiles
    w = 2
    g = sign * (p[:, 2 * w :] - p[:, : -2 * w])  # (n, m - 2w): the step over 2w px, at k + w
    k = np.argmax(g, axis=1)
    rows = np.arange(n)
    peak = g[rows, k]
    # sub-pixel by a parabola through the peak and its neighbours
    km, kp = np.maximum(k - 1, 0), np.minimum(k + 1, g.shape[1] - 1)
    gm, gp = g[rows, km], g[rows, kp]
    den = gm - 2.0 * peak + gp
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(den < 0, 0.5 * (gm - gp) / den, 0.0)
    radius = r_lo + (k + w + np.clip(frac, -0.5, 0.5))
    ok = sp.inside & (peak > 0.3 * abs(coarse.contrast)) & (k > 0) & (k < g.shape[1] - 1)
    edges = EdgeEstimates(radius, -sign * peak, np.full(n, math.nan), np.zeros(n), ok)
    if np.count_nonzero(ok) < 6:
        return _FirstPass(SpokePass(sp, edges, ok, None), None, math.nan, False,
                          f"no edge of the mark found along {n} spokes")
    try:
        start = _lmeds_start(sp, radius, ok)
        fit, inl = fit_spoke_circle(sp, radius, start, cfg.outlier_sd, polish=False)
    except FitError as exc:
        return _FirstPass(SpokePass(sp, edges, ok, None), None, math.nan, False, f"the edge search failed ({exc})")
    return _FirstPass(SpokePass(sp, edges, inl, fit.circle), fit, math.nan, True)


def _relative_step(first: _FirstPass, coarse: CoarseSearch) -> float:
    """Outer level / inner level - 1 at the edge: the median over the first pass's edge points
    (the levels at the ends of its windows, on the mark's own edge), else the coarse search's
    (a percentile of the whole region, which an illumination field shifts)."""
    e = first.record.edges
    if isinstance(e, EdgeEstimates) and e.inner is not None and _kernels.ENABLED:
        value, count = _kernels.ratio_median(e.contrast, e.inner, first.record.inliers, 8)
        return float(value) if count >= 8 else relative_step(coarse)
    if isinstance(e, EdgeEstimates) and e.inner is not None:
        use = first.record.inliers & (e.inner > 1.0)
        if np.count_nonzero(use) >= 8:
            return median(e.contrast[use] / e.inner[use])
    return relative_step(coarse)


# Random triples of spokes for the least-median start (fractions of the count; fixed, so that
# a fit is a pure function of its input).
_LMEDS_TRIPLES = np.random.default_rng(2008).random((64, 3))
_LMEDS_TRIPLES.setflags(write=False)


def _lmeds_start(spokes: Spokes, radius_px: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """``ok`` narrowed to the edge points near the least-median-of-squares circle: the circle
    (R, dx, dy) through three spokes' edges with the smallest median residual over all of them,
    then the points within 5 robust SDs (at least 1 px). A start that up to half outliers do
    not pull. Raises ``FitError`` with too few points."""
    idx = np.flatnonzero(ok)
    if len(idx) < 4:
        raise FitError(f"points: a circle needs at least 4 edge points, got {len(idx)}")
    cos, sin = spokes.cos_sin()
    ci, si, rho = cos[idx], sin[idx], radius_px[idx]
    tri = np.minimum((_LMEDS_TRIPLES * len(idx)).astype(np.intp), len(idx) - 1)
    a = np.stack([np.ones(tri.shape), ci[tri], si[tri]], axis=2)  # (k, 3, 3)
    good = np.abs(np.linalg.det(a)) > 1e-3
    if not good.any():
        return ok
    sol = np.linalg.solve(a[good], rho[tri[good]][:, :, None])[:, :, 0]  # (k, 3): R, dx, dy
    res = rho[None, :] - (sol[:, 0:1] + sol[:, 1:2] * ci[None, :] + sol[:, 2:3] * si[None, :])
    k = res.shape[1] // 2
    med = np.partition(np.abs(res), k, axis=1)[:, k]
    best = int(np.argmin(med))
    keep = np.abs(res[best]) <= max(5.0 * MAD_TO_SD * float(med[best]), 1.0)
    out = np.zeros(len(ok), bool)
    out[idx[keep]] = True
    return out if np.count_nonzero(out) >= 4 else ok


def fit_spoke_circle(
    spokes: Spokes,
    radius_px: np.ndarray,
    ok: np.ndarray,
    outlier_sd: float,
    max_iterations: int = 8,
    *,
    polish: bool = True,
) -> tuple[GeometricFit, np.ndarray]:
    """Robust circle through edge points given as radii along spokes: fast because linear.

    Near the spokes' centre the edge along the spoke at angle theta lies at radius
    R + dx cos(theta) + dy sin(theta), linear in (R, dx, dy): outlier rejection iterates 3x3
    solves, then one exact geometric Gauss-Newton step polishes the inliers' circle and gives its
    3x3 covariance of (x, y, r). Without ``polish`` the linear solution is returned (good enough
    to place the next pass's windows) with a NaN covariance. See docs/vision.md ("Circle fit
    along spokes"). Returns the fit and the (n,) inlier mask over all spokes.
    """
    cos_all, sin_all = spokes.cos_sin()
    if _kernels.ENABLED:
        got = _fit_spoke_circle_jit(spokes, cos_all, sin_all, radius_px, ok, outlier_sd, max_iterations, polish)
        if got is not None:
            return got
    idx = np.flatnonzero(ok)
    if len(idx) < 4:
        raise FitError(f"points: a circle with its scatter needs at least 4 points, got {len(idx)}")
    # columns 1, cos, sin (the design) and rho: one product of the kept rows gives the
    # normal equations and their right-hand side
    ext = np.empty((len(idx), 4))
    ext[:, 0] = 1.0
    np.take(cos_all, idx, out=ext[:, 1])
    np.take(sin_all, idx, out=ext[:, 2])
    rho = np.take(radius_px, idx, out=ext[:, 3])
    design = ext[:, :3]
    inl = np.ones(len(idx), bool)
    n_inl = len(idx)
    sub = ext
    sol = np.zeros(3)
    for _ in range(max_iterations):
        normal = sub.T @ sub
        solved, x = cv2.solve(normal[:3, :3], normal[:3, 3:], flags=cv2.DECOMP_CHOLESKY)
        sol = x[:, 0] if solved else np.linalg.solve(normal[:3, :3], normal[:3, 3])
        res = rho - design @ sol
        dev = np.abs(res - (median(res[inl], overwrite=True) if n_inl < len(idx) else median(res)))
        scale = max(MAD_TO_SD * (median(dev[inl], overwrite=True) if n_inl < len(idx) else median(dev)), 1e-4)
        new = dev <= outlier_sd * scale
        n_new = int(np.count_nonzero(new))
        if n_new < 4:
            raise FitError("points: fewer than 4 remain after rejecting outliers")
        if n_new == n_inl and np.array_equal(new, inl):
            break
        inl, n_inl = new, n_new
        sub = ext[inl]
    cos_i, sin_i, rho_i = sub[:, 1], sub[:, 2], sub[:, 3]  # the inliers' rows (sub = ext[inl])
    cx, cy = spokes.center_px
    dx, dy, r = float(sol[1]), float(sol[2]), float(sol[0])
    mask = np.zeros(len(ok), bool)
    mask[idx[inl]] = True
    if not polish:
        x, y = cx + dx, cy + dy
        if not (r > 0 and math.isfinite(x) and math.isfinite(y)):
            raise FitError("points: the circle fit diverged")
        res = res[inl] if n_inl < len(idx) else res
        cost = float(res @ res)
        return GeometricFit(Circle(x, y, r), np.full((3, 3), np.nan), res, math.sqrt(cost / n_inl), 0), mask
    # one exact geometric Gauss-Newton step from the linear solution (already within ~|d|^2/2R)
    jd = np.empty((n_inl, 4))  # columns: jac, with d(distance - r) = -jac . (dx, dy, dr), then d
    jac = jd[:, :3]
    px = np.multiply(rho_i, cos_i, out=jd[:, 0])
    px -= dx
    py = np.multiply(rho_i, sin_i, out=jd[:, 1])
    py -= dy
    d = np.hypot(px, py, out=jd[:, 3])
    jd[:, :2] /= d[:, None]
    jd[:, 2] = 1.0
    d -= r
    normal = jd.T @ jd
    jtj = normal[:3, :3]
    step = solve_spd(jtj, normal[:3, 3])
    x, y, r = cx + dx + float(step[0]), cy + dy + float(step[1]), r + float(step[2])
    res = d - jac @ step  # residuals after the step (linear in it)
    cost = float(res @ res)
    cov = cost / max(n_inl - 3, 1) * inv_spd(jtj)
    if not (r > 0 and math.isfinite(x) and math.isfinite(y)):
        raise FitError("points: the circle fit diverged")
    return GeometricFit(Circle(x, y, r), cov, res, math.sqrt(cost / n_inl), 1), mask


def _fit_spoke_circle_jit(
    spokes: Spokes, cos_all: np.ndarray, sin_all: np.ndarray, radius_px: np.ndarray, ok: np.ndarray,
    outlier_sd: float, max_iterations: int, polish: bool,
) -> tuple[GeometricFit, np.ndarray] | None:
    """``fit_spoke_circle`` by the compiled kernel; None when a system was singular (then the
    numpy path, which says so as it always did)."""
    status, sol, cov, res, mask = _kernels.spoke_fit(
        cos_all, sin_all, np.ascontiguousarray(radius_px, dtype=np.float64), np.ascontiguousarray(ok, dtype=bool),
        float(outlier_sd), int(max_iterations), bool(polish))
    if status == 1:
        raise FitError(f"points: a circle with its scatter needs at least 4 points, got {int(np.count_nonzero(ok))}")
    if status == 2:
        raise FitError("points: fewer than 4 remain after rejecting outliers")
    if status == 3:
        raise FitError("points: the circle fit diverged")
    if status != 0:
        return None
    cx, cy = spokes.center_px
    r, dx, dy = sol.tolist()
    rms = math.sqrt(float(res.dot(res)) / len(res))  # ndarray.dot: the same BLAS dot as @, less overhead
    return GeometricFit(Circle(cx + dx, cy + dy, r), cov, res, rms, 1 if polish else 0), mask


def _centre_covariance(spokes: Spokes, model: EdgeModel, inliers: np.ndarray, residuals_px: np.ndarray) -> np.ndarray:
    """The centre's 2x2 covariance (px^2): the pixel noise, pooled from the profiles' misfits,
    propagated through each spoke's linear edge estimator (with the samples' shared pixels,
    ``daemon.vision.noise``) and the circle fit's sandwich; inflated when the edge points
    scatter more than that predicts. Derivation: docs/vision.md ("The circle's covariance").
    """
    rows, inv = model.design_rows, model.normal_inv
    assert rows is not None and inv is not None
    n = len(inliers)
    k = int(np.count_nonzero(inliers))
    radii = spokes.radii_px
    m = len(radii)
    mats = spoke_window_kernels(n, m, round(float(radii[1] - radii[0]), 6), float(round(float(radii[0]))))
    if _kernels.ENABLED and spokes.profiles.dtype == np.float32 and spokes.profiles.flags.c_contiguous:
        cos, sin = spokes.cos_sin()
        cov2, ok = _kernels.centre_cov(
            spokes.profiles, rows, inv, mats, np.ascontiguousarray(model.gamma), np.ascontiguousarray(model.misfit),
            np.ascontiguousarray(inliers), float(model.sigma_px), np.ascontiguousarray(residuals_px),
            np.ascontiguousarray(cos), np.ascontiguousarray(sin), SAMPLE_VARIANCE)
        if ok:
            return cov2
    # g' M_L g = c' (D M_L D') c, c the solve's column for eps (g = D' c), D the design's rows
    w = rows @ mats @ rows.T  # (L + 1, 5, 5)
    c = inv[:, 3]
    q = (w @ c) @ c
    e_rss = m * SAMPLE_VARIANCE - float(np.sum(inv * w[0]))
    # the inliers' contrasts (zero elsewhere) weigh the common part of the residual profiles
    gam = np.where(inliers, model.gamma, 0.0)
    v = spokes.profiles.T @ gam  # (m,) float64
    common = v - rows.T @ (inv @ (rows @ v))  # (I - H) v
    mis = np.where(inliers, model.misfit, 0.0)
    rss = m * float(mis @ mis) - float(common @ common) / max(float(gam @ gam), 1e-300)
    sigma2 = max(rss, 0.0) / max((k - 1) * e_rss, 1e-12)
    # the edges' variances; neighbours L apart have nearly the same row (cos, sin, 1) and SD,
    # so their covariances scale X' V X by 1 + 2 sum_L rho_L
    with np.errstate(divide="ignore"):
        var = np.where(inliers, (sigma2 * float(q[0]) * model.sigma_px**2) / np.square(model.gamma), 0.0)
    u = _unit_design(n)
    b = (u * var[:, None]).T @ u
    b *= 1.0 + 2.0 * float(np.sum(q[1:])) / float(q[0])
    a_inv = inv_spd((u * inliers[:, None]).T @ u)
    cov = a_inv @ b @ a_inv
    # excess scatter of the edge points over the noise model: a model violation, inflate
    expected = float(np.sum(var)) * max(k - 3, 1) / max(k, 1)
    excess = float(residuals_px @ residuals_px) / max(expected, 1e-300)
    return cov[:2, :2] * max(excess, 1.0)


@lru_cache(maxsize=16)
def _unit_design(n: int) -> np.ndarray:
    """(n, 3) rows (cos, sin, 1) of ``spoke_angles(n)``: the linear circle fit's design for
    the centre's shift and the radius. Read-only."""
    th = spoke_angles(n)
    u = np.stack([np.cos(th), np.sin(th), np.ones(n)], axis=1)
    u.setflags(write=False)
    return u


def _reason_few(n: int, n_spokes: int, cfg: VisionConfig) -> str:
    return f"only {n} of {n_spokes} spokes gave a clean edge point (min_edge_points {cfg.min_edge_points})"


@lru_cache(maxsize=16)
def _unit_rows(n: int) -> np.ndarray:
    """(2n, 3) rows (cos, 1, 0) then (sin, 0, 1) of ``spoke_angles(n)``: times (r, x, y) they
    give the points at radius r from (x, y), x first. Read-only."""
    th = spoke_angles(n)
    u = np.zeros((2 * n, 3))
    u[:n, 0], u[n:, 0] = np.cos(th), np.sin(th)
    u[:n, 1] = u[n:, 2] = 1.0
    u.setflags(write=False)
    return u


def _edge_coverage(shape: tuple[int, int], circle: Circle, n: int) -> float:
    """The fraction of ``n`` equally spaced points of ``circle`` inside a frame of ``shape``
    (rows, cols), i.e. within [-0.5, cols - 0.5] x [-0.5, rows - 0.5]."""
    h, w = shape
    xy = (_unit_rows(n) @ np.array([circle.radius_px, circle.x_px, circle.y_px])).reshape(2, n)
    x, y = xy
    inside = (np.abs(x - 0.5 * (w - 1)) <= 0.5 * w) & (np.abs(y - 0.5 * (h - 1)) <= 0.5 * h)
    return float(np.count_nonzero(inside)) / n


@quick_init
@dataclass(frozen=True, eq=False)
class _PassOutcome:
    """A model pass: its record, edge model, fit (None: gave up, ``reason``), the fraction of the
    circumference inside the frame and ``coverage``, the fraction of the spokes it used."""

    record: SpokePass
    model: EdgeModel
    fit: GeometricFit | None
    frame_coverage: float
    coverage: float
    reason: str


# A spoke's edge contrast must lie within these factors of the median (a straight structure
# or a speck over the edge changes the step's height before it moves the edge).
_CONTRAST_RANGE = (0.5, 2.0)


def _model_pass(
    img: np.ndarray,
    circle: Circle,
    n_spokes: int,
    half_window_px: float,
    sigma_px: float,
    relative_step: float,
    coarse: CoarseSearch,
    cfg: VisionConfig,
    width_iterations: int,
) -> _PassOutcome:
    """Spokes from ``circle``'s centre with windows centred on its radius, one model-fitted edge
    per spoke, rejection of spokes whose profile is not a clean edge (outside the frame, no
    step of the mark's polarity, a step of another height, a bent profile, an edge far from
    the others'), robust geometric fit of the rest."""
    m_half = max(3, math.ceil(half_window_px / cfg.spoke_step_px))
    step = cfg.spoke_step_px
    spokes = sample_spoke_window(
        img, (circle.x_px, circle.y_px), n_spokes, circle.radius_px, -m_half * step, step, 2 * m_half + 1
    )
    # the fraction of the circumference inside the frame (a spoke is used only if its whole
    # window is, so fewer spokes than that give edge points near the frame's border)
    model = edges_linearised(spokes, sigma_px, relative_step, width_iterations=width_iterations)
    if _kernels.ENABLED:
        return _model_pass_jit(spokes, model, circle, n_spokes, half_window_px, img.shape, coarse, cfg)
    frame_coverage = _edge_coverage(img.shape, circle, n_spokes)
    # outer minus inner = -(mark - background); |t0| inside the window (NaN compares False)
    ok = spokes.inside & ((model.contrast * coarse.contrast) < 0)
    ok &= np.abs(model.t0_px) < half_window_px - model.sigma_px

    def give_up(reason: str) -> _PassOutcome:
        used = float(np.count_nonzero(ok)) / n_spokes
        return _PassOutcome(SpokePass(spokes, model, ok, None), model, None, frame_coverage, used, reason)

    if np.count_nonzero(ok) < cfg.min_edge_points:
        return give_up(_reason_few(int(np.count_nonzero(ok)), n_spokes, cfg))
    height = np.abs(model.gamma)
    typical = median(height[ok])
    ok &= (height >= _CONTRAST_RANGE[0] * typical) & (height <= _CONTRAST_RANGE[1] * typical)
    # dust and scratches bend the profile even where they barely move the edge
    ok &= model.misfit <= _MISFIT_FACTOR * max(median(model.misfit[ok]), 1e-3)
    if np.count_nonzero(ok) < cfg.min_edge_points:
        return give_up(_reason_few(int(np.count_nonzero(ok)), n_spokes, cfg))
    # the previous circle predicts every edge at t0 = 0: edges far from the others' are not on it
    t0 = model.t0_px
    centre_t = median(t0[ok])
    spread = MAD_TO_SD * median(np.abs(t0[ok] - centre_t))
    ok &= np.abs(t0 - centre_t) <= 2.0 * cfg.outlier_sd * spread + 0.3
    # next to a covered stretch of the edge the cover's own blurred edge leans into the
    # profiles before they look wrong: leave a guard band of spokes on either side
    ok = _guard_band(ok, spokes.inside, circle.radius_px, 1.0 + 2.0 * model.sigma_px)
    if np.count_nonzero(ok) < cfg.min_edge_points:
        return give_up(_reason_few(int(np.count_nonzero(ok)), n_spokes, cfg))
    return _fit_pass(spokes, model, ok, n_spokes, frame_coverage, cfg, give_up)


def _fit_pass(spokes: Spokes, model: EdgeModel, ok: np.ndarray, n_spokes: int, frame_coverage: float,
              cfg: VisionConfig, give_up: Callable[[str], _PassOutcome]) -> _PassOutcome:
    """The end of a model pass (either path): the circle through the selected spokes' edges."""
    try:
        fit, inliers = fit_spoke_circle(spokes, model.radius_px, ok, cfg.outlier_sd)
    except FitError as exc:
        return give_up(f"the circle fit failed ({exc})")
    used = float(np.count_nonzero(inliers)) / n_spokes
    return _PassOutcome(SpokePass(spokes, model, inliers, fit.circle), model, fit, frame_coverage, used, "")


def _model_pass_jit(spokes: Spokes, model: EdgeModel, circle: Circle, n_spokes: int, half_window_px: float,
                    shape: tuple[int, int], coarse: CoarseSearch, cfg: VisionConfig) -> _PassOutcome:
    """``_model_pass`` after its edge model, by the compiled kernels (the same choices)."""
    cos, sin = spokes.cos_sin()
    h, w = shape
    frame_coverage = _kernels.edge_coverage(h, w, circle.x_px, circle.y_px, circle.radius_px, cos, sin)
    ok, stage = _kernels.model_select(
        spokes.inside, np.ascontiguousarray(model.gamma), np.ascontiguousarray(model.t0_px),
        np.ascontiguousarray(model.misfit), float(model.sigma_px), float(coarse.contrast),
        float(half_window_px), int(cfg.min_edge_points), float(cfg.outlier_sd), float(circle.radius_px),
        _CONTRAST_RANGE[0], _CONTRAST_RANGE[1], _MISFIT_FACTOR)

    def give_up(reason: str) -> _PassOutcome:
        used = float(np.count_nonzero(ok)) / n_spokes
        return _PassOutcome(SpokePass(spokes, model, ok, None), model, None, frame_coverage, used, reason)

    if stage != 0:
        return give_up(_reason_few(int(np.count_nonzero(ok)), n_spokes, cfg))
    return _fit_pass(spokes, model, ok, n_spokes, frame_coverage, cfg, give_up)


def _guard_band(ok: np.ndarray, inside: np.ndarray, radius_px: float, arc_px: float, min_run_px: float = 12.0) -> np.ndarray:
    """``ok`` without the spokes within ``arc_px`` (along the edge) of a run of rejected spokes
    in the frame at least ``min_run_px`` long (a covered stretch; not a speck, not a noisy
    spoke)."""
    n = len(ok)
    spacing = max(2.0 * math.pi * radius_px / n, 1e-9)
    length = max(math.ceil(min_run_px / spacing), 3)
    if length >= n:
        return ok
    bad = (inside & ~ok).astype(np.int32)
    # the spokes that start a run of ``length`` rejected ones: a circular running sum
    ext = np.concatenate([bad, bad[: length - 1]])
    csum = np.concatenate([[0], np.cumsum(ext)])
    starts = (csum[length : length + n] - csum[:n]) == length
    if not starts.any():
        return ok
    k = math.ceil(arc_px / spacing)
    near = np.zeros(n, bool)
    for lag in range(-k, length + k):
        near |= np.roll(starts, lag)
    return ok & ~near
