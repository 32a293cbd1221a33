"""``find_fiducial``: the mark's centre to a hundredth of a pixel, with its covariance.

Coordinates: (x = column, y = row) in full-resolution pixels, pixel centres at integers
(OpenCV's convention): the centre of a 768 x 494 frame is (383.5, 246.5).

The circle pipeline:
1. coarse search on the shrunk frame (``pipeline.coarse_search``: illumination, lookup table,
   threshold, inversion, morphology, components) and a Kåsa fit to the region's outline;
2. first spoke pass from that centre: wide windows, area-balance edges, a first estimate of the
   edge width, robust geometric fit;
3. second spoke pass from the refined centre: narrow windows, per-spoke model fits, rejection of
   spokes whose profile does not look like an edge (dust), robust geometric fit;
4. the covariance sigma^2 (J^T J)^-1 of the geometric fit, inflated for the correlation of
   neighbouring spokes (they share pixels through the interpolation).

Every way of failing returns ``found=False`` with a reason; nothing raises for a bad frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from daemon.errors import FitError
from daemon.vision.config import VisionConfig
from daemon.vision.edges import EdgeEstimates, Spokes, edges_by_area, edges_by_fit, sample_spokes, spoke_angles
from daemon.vision.fit import Circle, GeometricFit, fit_circle_kasa, fit_circle_robust
from daemon.vision.pipeline import CoarseSearch, coarse_search, region_outline, small_to_full_px

_NAN2 = (math.nan, math.nan)
_NAN22 = ((math.nan, math.nan), (math.nan, math.nan))

# First-pass spokes: a fixed window wide enough for the coarse centre's error plus a 3 px blur.
_PASS1_HALF_WINDOW_PX = 10.0
# Widest edge width (px) the first pass can measure; wider edges are clipped to it.
_MAX_SIGMA_PX = 6.0
# A spoke whose profile misfit exceeds this multiple of the median misfit is not a clean edge.
_MISFIT_FACTOR = 3.0
# Residual correlation is summed over this many neighbouring spokes.
_CORRELATION_LAGS = 3


@dataclass(frozen=True, eq=False)
class Intermediates:
    """Everything the pipeline computed on the way, for display (e.g. in Rerun).

    ``coarse`` holds the shrunk-frame images (decimated, background, flattened, stretched,
    thresholded/inverted, cleaned, labels); the spokes hold their sample radii and profiles;
    ``edge_points_px`` (n, 2) are the second pass's edge points (NaN where a spoke gave none)
    and ``inliers`` (n,) those the final fit used.
    """

    coarse: CoarseSearch
    coarse_circle: Circle | None = None
    pass1_spokes: Spokes | None = None
    pass1_edges: EdgeEstimates | None = None
    pass2_spokes: Spokes | None = None
    pass2_edges: EdgeEstimates | None = None
    edge_points_px: np.ndarray | None = None
    inliers: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class FiducialResult:
    """One frame's answer.

    ``found`` False means ``reason`` says why and the numbers are NaN. ``center_px`` (x, y);
    ``radius_px`` the circle's radius (for a cross: half its arm length); ``covariance_px2`` the
    2x2 covariance of the centre (px^2); ``n_edge_points`` the edge points used;
    ``rms_residual_px`` their RMS distance from the fitted shape; ``coverage`` the fraction of
    the circumference (cross: of the arms' edges) inside the frame; ``polarity`` "dark"/"bright";
    ``contrast`` mark minus background level (grey levels); ``blur_sigma_px`` the measured edge
    width.
    """

    found: bool
    reason: str = ""
    center_px: tuple[float, float] = _NAN2
    radius_px: float = math.nan
    covariance_px2: tuple[tuple[float, float], tuple[float, float]] = _NAN22
    n_edge_points: int = 0
    rms_residual_px: float = math.nan
    coverage: float = 0.0
    mark: str = "circle"
    polarity: str = ""
    contrast: float = math.nan
    blur_sigma_px: float = math.nan
    intermediates: Intermediates | None = None

    @property
    def covariance(self) -> np.ndarray:
        """``covariance_px2`` as a (2, 2) array."""
        return np.array(self.covariance_px2, dtype=float)


def _check_image(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"image: expected a (rows, cols) grey image, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise ValueError(f"image: expected uint8, got {img.dtype}")
    if min(img.shape) < 8:
        raise ValueError(f"image: shape {img.shape} is too small")
    return img


def run_coarse_search(image: np.ndarray, config: VisionConfig) -> CoarseSearch:
    """The coarse search with the thresholds of ``config`` (sizes converted to shrunk pixels)."""
    d = config.decimation
    # a partial mark may show half its area; the morphology erodes a little more
    min_area = max(4, int(0.25 * math.pi * (config.min_radius_px / d) ** 2))
    return coarse_search(
        image,
        factor=d,
        polarity=config.polarity,
        min_contrast=config.min_contrast,
        min_contrast_sd=config.min_contrast_sd,
        min_area_px=min_area,
        morphology_radius_px=config.morphology_radius_px,
        second_area_fraction=config.second_mark_area_fraction,
    )


def _inflation(residuals: np.ndarray, inliers: np.ndarray) -> float:
    """Variance factor for correlated neighbouring residuals: 1 + 2 sum_k rho_k (k = 1..3).

    ``residuals`` (n,) in spoke order around the circle (NaN for missing spokes).
    """
    r = np.where(inliers, residuals, np.nan)
    r = r - np.nanmean(r)
    var = np.nanmean(r * r)
    if not var > 0:
        return 1.0
    factor = 1.0
    for lag in range(1, _CORRELATION_LAGS + 1):
        prod = r * np.roll(r, -lag)
        if np.count_nonzero(np.isfinite(prod)) < 10:
            break
        factor += 2.0 * float(np.nanmean(prod)) / var
    return max(factor, 1.0)


def _not_found(reason: str, config: VisionConfig, inter: Intermediates | None, **kw: object) -> FiducialResult:
    return FiducialResult(False, reason, mark=config.mark, intermediates=inter, **kw)  # type: ignore[arg-type]


def find_fiducial(
    image: np.ndarray, config: VisionConfig | None = None, *, keep_intermediates: bool = False
) -> FiducialResult:
    """Find the fiducial mark in an 8-bit grey frame (rows, cols) and measure its centre.

    Returns a ``FiducialResult``; ``found=False`` with a reason when there is no mark, more
    than one, too little of it in the frame, or a fit that cannot be trusted. Raises
    ``ValueError`` only for an image that is not a 2-D uint8 array. With
    ``keep_intermediates`` the result carries every intermediate image and estimate.
    """
    cfg = config or VisionConfig()
    img = _check_image(image)
    if cfg.mark == "cross":
        from daemon.vision.cross import find_cross  # a separate module: a different geometry

        return find_cross(img, cfg, keep_intermediates=keep_intermediates)
    coarse = run_coarse_search(img, cfg)
    inter = Intermediates(coarse) if keep_intermediates else None

    def keep(**kw: object) -> Intermediates | None:
        nonlocal inter
        if inter is not None:
            inter = Intermediates(**{**inter.__dict__, **kw})  # type: ignore[arg-type]
        return inter

    if coarse.region is None:
        return _not_found(coarse.reason, cfg, inter)
    d = coarse.factor
    outline = region_outline(coarse.labels, coarse.region)  # type: ignore[arg-type]
    if len(outline) < 6:
        return _not_found("the mark's outline is too short to fit a circle", cfg, inter)
    try:
        c0 = fit_circle_kasa(small_to_full_px(outline, d))
    except FitError as exc:
        return _not_found(f"the mark's outline is not a circle ({exc})", cfg, inter)
    keep(coarse_circle=c0)
    if not cfg.min_radius_px <= c0.radius_px <= cfg.max_radius_px:
        return _not_found(
            f"the mark's radius {c0.radius_px:.1f} px is outside "
            f"[{cfg.min_radius_px}, {cfg.max_radius_px}] px",
            cfg,
            inter,
        )
    h, w = img.shape

    # -- first pass: wide windows from the coarse centre
    half1 = max(_PASS1_HALF_WINDOW_PX, 1.5 * d)
    radii1 = np.arange(max(c0.radius_px - half1, 1.0), c0.radius_px + half1 + 0.5, 1.0)
    n2 = int(np.clip(round(2.0 * math.pi * c0.radius_px / cfg.spoke_spacing_px), cfg.min_spokes, cfg.max_spokes))
    n1 = max(cfg.min_spokes, n2 // 4)
    s1 = sample_spokes(img, (c0.x_px, c0.y_px), spoke_angles(n1), radii1)
    e1 = edges_by_area(s1)
    keep(pass1_spokes=s1, pass1_edges=e1)
    ok1 = e1.ok & (e1.contrast * coarse.contrast < 0)  # outer minus inner = -(mark - background)
    if ok1.sum() < max(6, cfg.min_coverage * n1 * 0.5):
        return _not_found(f"the mark's edge was found on only {int(ok1.sum())} of {n1} spokes", cfg, inter)
    sigma = float(np.clip(np.median(e1.sigma_px[ok1]), 0.3, _MAX_SIGMA_PX))
    try:
        fit1, _ = fit_circle_robust(s1.points_px(e1.radius_px)[ok1], cfg.outlier_sd)
    except FitError as exc:
        return _not_found(f"the first circle fit failed ({exc})", cfg, inter)
    c1 = fit1.circle

    # -- second pass: narrow windows from the refined centre, per-spoke model fits
    half2 = min(cfg.edge_window_px + cfg.edge_window_sigmas * sigma, c1.radius_px - 1.0)
    m_half = max(3, int(math.ceil(half2 / cfg.spoke_step_px)))
    radii2 = c1.radius_px + cfg.spoke_step_px * np.arange(-m_half, m_half + 1)
    s2 = sample_spokes(img, (c1.x_px, c1.y_px), spoke_angles(n2), radii2)
    coverage = float(np.count_nonzero(s2.inside)) / n2
    if coverage < cfg.min_coverage:
        keep(pass2_spokes=s2)
        return _not_found(
            f"the mark is mostly outside the frame (coverage {coverage:.2f} < min_coverage {cfg.min_coverage})",
            cfg,
            inter,
            coverage=coverage,
        )
    e2 = edges_by_fit(s2, sigma, initial_radius_px=np.full(n2, c1.radius_px), iterations=3)
    ok2 = e2.ok & (e2.contrast * coarse.contrast < 0)
    if ok2.sum() >= 3:
        # dust and scratches bend the profile even where they barely move the edge
        med_misfit = float(np.median(e2.misfit[ok2]))
        ok2 &= e2.misfit <= _MISFIT_FACTOR * max(med_misfit, 1e-3)
    points = s2.points_px(e2.radius_px)
    keep(pass2_spokes=s2, pass2_edges=e2, edge_points_px=np.where(ok2[:, None], points, np.nan))
    n_seen = int(np.count_nonzero(s2.inside))
    if ok2.sum() < cfg.min_edge_points:
        return _not_found(
            f"only {int(ok2.sum())} edge points (min_edge_points {cfg.min_edge_points})", cfg, inter, coverage=coverage
        )
    try:
        fit2, inl = fit_circle_robust(points[ok2], cfg.outlier_sd)
    except FitError as exc:
        return _not_found(f"the circle fit failed ({exc})", cfg, inter, coverage=coverage)
    inliers = np.zeros(n2, bool)
    inliers[np.flatnonzero(ok2)[inl]] = True
    keep(inliers=inliers)
    n_used = int(inliers.sum())
    outlier_fraction = 1.0 - n_used / max(n_seen, 1)
    if outlier_fraction > cfg.max_outlier_fraction:
        return _not_found(
            f"{outlier_fraction:.0%} of the seen edge is not on one circle "
            f"(max_outlier_fraction {cfg.max_outlier_fraction})",
            cfg,
            inter,
            coverage=coverage,
        )
    if n_used < cfg.min_edge_points:
        return _not_found(
            f"only {n_used} edge points after outlier rejection (min_edge_points {cfg.min_edge_points})",
            cfg,
            inter,
            coverage=coverage,
        )
    if fit2.rms_residual_px > cfg.max_rms_residual_px:
        return _not_found(
            f"edge points scatter {fit2.rms_residual_px:.3f} px RMS about the circle "
            f"(max_rms_residual_px {cfg.max_rms_residual_px}); not a clean circle",
            cfg,
            inter,
            coverage=coverage,
        )
    return _result(fit2, inliers, points, coverage, coarse, sigma, cfg, inter)


def _result(
    fit: GeometricFit,
    inliers: np.ndarray,
    points: np.ndarray,
    coverage: float,
    coarse: CoarseSearch,
    sigma: float,
    cfg: VisionConfig,
    inter: Intermediates | None,
) -> FiducialResult:
    x, y, r = fit.circle
    residuals = np.full(len(points), np.nan)
    residuals[inliers] = np.hypot(points[inliers, 0] - x, points[inliers, 1] - y) - r
    cov = fit.covariance_px2[:2, :2] * _inflation(residuals, inliers)
    return FiducialResult(
        True,
        "",
        (x, y),
        r,
        ((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1]))),
        int(inliers.sum()),
        fit.rms_residual_px,
        coverage,
        cfg.mark,
        coarse.polarity,
        coarse.contrast,
        sigma,
        inter,
    )
