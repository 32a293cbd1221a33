"""Circle fits to edge points: the paper's Kåsa fit (Eq. 12), Taubin, Hyper and the geometric fit.

Points are an (N, 2) array of (x, y) in pixels (x = column, y = row). Every fit returns a
``Circle(x_px, y_px, radius_px)`` (a named tuple, so ``cx, cy, r = fit_circle(points)`` works).

Fewer than 3 points, non-finite coordinates, or (nearly) collinear points raise ``FitError``.

Why several fits: the Kåsa fit is linear and fast but biased towards small circles when the
points cover only part of the circumference; Taubin and Hyper (Al-Sharadqa & Chernov 2009) are
algebraic fits with less (Hyper: no second-order) bias; the geometric fit minimises the sum of
squared distances to the circle, is the maximum-likelihood fit for isotropic point noise, and
gives the covariance of the centre through its Jacobian. All algebraic fits work on centred
coordinates so that points far from the origin do not lose precision.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from daemon.errors import FitError
from daemon.vision import _kernels
from daemon.vision._records import quick_init
from daemon.vision.robust import MAD_TO_SD, median


def _ransac_triples() -> np.ndarray:
    """Triples of positions along an ordered outline, as fractions of its length: 24 starts
    times gaps from 1.5 % to a third of the outline (short gaps keep all three points on one
    feature of a long outline, long ones make well-conditioned circles). Fixed, so that a
    fit is a pure function of its points. Read-only."""
    starts = (np.arange(24) + 0.5) / 24.0
    gaps = np.array([0.015, 0.03, 0.05, 0.1, 1.0 / 3.0])
    t = np.array([[a, a + g, a + 2.0 * g] for g in gaps for a in starts]) % 1.0
    t.setflags(write=False)
    return t


_TRIPLES = _ransac_triples()

#: The methods ``fit_circle`` accepts.
METHODS = ("kasa", "taubin", "hyper", "geometric")

# Points whose spread across their best line is below this fraction of the spread along it
# are treated as collinear: a circle through them would be (numerically) a straight line.
_COLLINEAR_RATIO = 1e-9


class Circle(NamedTuple):
    """A circle in pixel coordinates: centre (x_px, y_px) and radius_px."""

    x_px: float
    y_px: float
    radius_px: float


@quick_init
@dataclass(frozen=True, eq=False)
class GeometricFit:
    """The geometric (least-distance) fit with its uncertainty.

    ``covariance_px2`` is the 3x3 covariance of (x_px, y_px, radius_px), sigma^2 (J^T J)^-1 with
    sigma^2 the residual variance (n - 3 degrees of freedom) times ``variance_factor``;
    ``residuals_px`` the signed distances of the points from the circle (outside positive).
    """

    circle: Circle
    covariance_px2: np.ndarray  # (3, 3)
    residuals_px: np.ndarray  # (N,)
    rms_residual_px: float
    iterations: int


def _as_points(points: np.ndarray) -> np.ndarray:
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FitError(f"points: expected an (N, 2) array of numbers ({exc})") from exc
    if p.ndim != 2 or p.shape[1] != 2:
        raise FitError(f"points: expected an (N, 2) array of (x, y), got shape {p.shape}")
    if p.shape[0] < 3:
        raise FitError(f"points: a circle needs at least 3 points, got {p.shape[0]}")
    if not np.all(np.isfinite(p)):
        raise FitError("points: contain NaN or infinite coordinates")
    return p


def _centred(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points minus their centroid, after checking that they are not collinear."""
    mean = p.mean(axis=0)
    q = p - mean
    # singular values of the centred cloud: the smaller one is the spread across the best line
    s = np.linalg.svd(q, compute_uv=False)
    if s[0] == 0.0 or s[1] <= _COLLINEAR_RATIO * s[0]:
        raise FitError("points: are collinear (or coincident); no circle passes through them")
    return q, mean


def _circle_from_algebraic(a: np.ndarray, mean: np.ndarray) -> Circle:
    """Circle from A (x^2 + y^2) + B x + C y + D = 0 in centred coordinates."""
    big_a, b, c, d = (float(v) for v in a)
    disc = b * b + c * c - 4.0 * big_a * d
    if abs(big_a) < 1e-300 or not disc > 0.0:
        raise FitError("points: are collinear or degenerate; the algebraic fit gave no circle")
    r = math.sqrt(disc) / (2.0 * abs(big_a))
    x = -b / (2.0 * big_a) + float(mean[0])
    y = -c / (2.0 * big_a) + float(mean[1])
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(r)):
        raise FitError("points: are nearly collinear; the circle's radius is not finite")
    return Circle(x, y, r)


def fit_circle_kasa(points: np.ndarray) -> Circle:
    """The paper's best-fit circle (Section 5, Eq. 12): minimise S = sum (x^2 + y^2 + A x + B y + D)^2.

    S is quadratic in (A, B, D); with D eliminated the normal equations are a 2x2 system on the
    centred moments, solved in closed form from one product of the moments (coordinates taken
    from the first point, for precision). Centre (-A/2, -B/2), radius sqrt(A^2 + B^2 - 4 D) / 2.
    Points (N, 2) of (x, y) px.
    """
    p = _as_points(points)
    n = len(p)
    ox, oy = float(p[0, 0]), float(p[0, 1])
    v = np.empty((n, 4))
    q = np.subtract(p, (ox, oy), out=v[:, :2])
    np.einsum("ij,ij->i", q, q, out=v[:, 2])
    v[:, 3] = 1.0
    (sxx, sxy, sxz, sx), (_, syy, syz, sy), (_, _, _, sz), _ = (v.T @ v).tolist()
    # centred moments: minimise sum (z + A x + B y + D)^2, D = -(sz + A sx + B sy) / n
    cxx, cxy, cyy = sxx - sx * sx / n, sxy - sx * sy / n, syy - sy * sy / n
    bx, by = sxz - sx * sz / n, syz - sy * sz / n
    det = cxx * cyy - cxy * cxy
    if not det > 1e-12 * (cxx + cyy) ** 2:
        raise FitError("points: are collinear or degenerate; the algebraic fit gave no circle")
    a = -(cyy * bx - cxy * by) / det
    b = -(cxx * by - cxy * bx) / det
    d = -(sz + a * sx + b * sy) / n
    r2 = 0.25 * (a * a + b * b) - d
    x, y = ox - 0.5 * a, oy - 0.5 * b
    if not (r2 > 0.0 and math.isfinite(x) and math.isfinite(y)):
        raise FitError("points: are nearly collinear; the circle's radius is not finite")
    return Circle(x, y, math.sqrt(r2))


def _fit_taubin(p: np.ndarray) -> Circle:
    # Taubin's fit through the SVD of the centred, z-normalised design matrix (Chernov's
    # "TaubinSVD"): the constraint becomes a plain norm, so the solution is a singular vector.
    q, mean = _centred(p)
    z = q[:, 0] ** 2 + q[:, 1] ** 2
    z_mean = float(z.mean())
    z0 = (z - z_mean) / (2.0 * math.sqrt(z_mean))
    _, _, vt = np.linalg.svd(np.column_stack([z0, q[:, 0], q[:, 1]]), full_matrices=False)
    a = vt[2].copy()
    a0 = a[0] / (2.0 * math.sqrt(z_mean))
    return _circle_from_algebraic(np.array([a0, a[1], a[2], -z_mean * a0]), mean)


def _fit_hyper(p: np.ndarray) -> Circle:
    # Hyper fit (Al-Sharadqa & Chernov 2009, "HyperSVD"): minimise a^T M a subject to
    # a^T N a = 1 with N = 2 N_Taubin - N_Pratt, which removes the essential bias to second order.
    q, mean = _centred(p)
    z = q[:, 0] ** 2 + q[:, 1] ** 2
    design = np.column_stack([z, q[:, 0], q[:, 1], np.ones(len(q))])
    # full_matrices: with 3 points the null vector (the circle itself) is the 4th row of vt
    _, s, vt = np.linalg.svd(design, full_matrices=len(q) < 4)
    if len(s) < 4 or s[3] < 1e-12 * s[0]:
        # exact fit: the design matrix has a null vector, which is the circle itself
        return _circle_from_algebraic(vt[3], mean)
    z_mean = float(z.mean())
    n = np.array(
        [[8.0 * z_mean, 0.0, 0.0, 2.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [2.0, 0.0, 0.0, 0.0]]
    )
    vt = vt[:4]
    w = vt.T @ np.diag(s) @ vt
    eigval, eigvec = np.linalg.eigh(w @ np.linalg.inv(n) @ w)
    # N has exactly one negative eigenvalue, so the smallest *positive* one is the second.
    a_star = eigvec[:, np.argsort(eigval)[1]]
    return _circle_from_algebraic(np.linalg.solve(w, a_star), mean)


def fit_circle_geometric(
    points: np.ndarray,
    initial: Circle | None = None,
    *,
    max_iterations: int = 30,
    tolerance_px: float = 1e-7,
    variance_factor: float = 1.0,
) -> GeometricFit:
    """Least-distance circle fit (Gauss-Newton, damped as Levenberg-Marquardt when it must be),
    with covariance.

    Minimises sum (|p_i - c| - r)^2 over centre c and radius r, starting from ``initial`` (the
    Hyper fit when None). ``variance_factor`` inflates the residual variance, e.g. for
    correlation between neighbouring points. Points (N, 2) of (x, y) px.
    """
    p = _as_points(points)
    if len(p) == 3:
        c = _fit_hyper(p)
        return GeometricFit(c, np.full((3, 3), np.inf), np.zeros(3), 0.0, 0)
    px, py = p[:, 0], p[:, 1]
    n = float(len(p))
    x, y, r = (float(v) for v in (initial if initial is not None else _fit_hyper(p)))

    def residuals(x: float, y: float, r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        dx, dy = px - x, py - y
        d = np.hypot(dx, dy)
        if not np.all(d > 0.0):
            raise FitError("points: a point lies exactly on the centre; the fit is degenerate")
        return dx / d, dy / d, d - r

    cos, sin, res = residuals(x, y, r)
    cost = float(res @ res)
    lam = 0.0
    it = 0
    for it in range(1, max_iterations + 1):
        # J = [-cos, -sin, -1]; normal equations written out (3x3)
        sc, ss = float(cos.sum()), float(sin.sum())
        jtj = np.array(
            [[float(cos @ cos), float(cos @ sin), sc], [float(cos @ sin), float(sin @ sin), ss], [sc, ss, n]]
        )
        jtr = -np.array([float(cos @ res), float(sin @ res), float(res.sum())])
        step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj)), -jtr)
        trial = x + float(step[0]), y + float(step[1]), r + float(step[2])
        c2, s2, r2 = residuals(*trial)
        new_cost = float(r2 @ r2)
        if new_cost <= cost * (1.0 + 1e-12):
            x, y, r = trial
            cos, sin, res, cost = c2, s2, r2, new_cost
            lam *= 0.1
            if float(np.max(np.abs(step))) < tolerance_px:
                break
        else:
            # the Gauss-Newton step went uphill (far from the minimum): damp and retry
            lam = max(lam * 10.0, 1e-3)
    if r <= 0 or not np.all(np.isfinite([x, y, r])):
        raise FitError("points: the geometric fit diverged (points are nearly collinear)")
    jac = np.column_stack([-cos, -sin, -np.ones_like(cos)])
    sigma2 = cost / max(len(p) - 3, 1) * variance_factor
    try:
        cov = sigma2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError as exc:
        raise FitError("points: the geometric fit is singular (points cover too little arc)") from exc
    return GeometricFit(Circle(x, y, r), cov, res, math.sqrt(cost / n), it)


def fit_circle(points: np.ndarray, method: str = "geometric") -> Circle:
    """Fit a circle to (N, 2) points (x, y) px with ``method`` in ``METHODS``.

    - ``"kasa"``: the paper's Eq. 12 (fast, biased to small radii on short arcs),
    - ``"taubin"``, ``"hyper"``: algebraic fits with less bias,
    - ``"geometric"`` (default): least distances, started from the Hyper fit.
    """
    if method == "kasa":
        return fit_circle_kasa(points)
    p = _as_points(points)
    if method == "taubin":
        return _fit_taubin(p)
    if method == "hyper":
        return _fit_hyper(p)
    if method == "geometric":
        return fit_circle_geometric(p).circle
    raise FitError(f"method = {method!r}: expected one of {', '.join(METHODS)}")


def fit_circle_robust(
    points: np.ndarray,
    outlier_sd: float = 3.5,
    *,
    initial: Circle | None = None,
    max_iterations: int = 8,
    min_scale_px: float = 1e-4,
) -> tuple[GeometricFit, np.ndarray]:
    """Geometric fit that rejects outlying points (dust, scratches, a hidden part of the edge).

    Iterates: fit the inliers, measure every point's distance from the circle, take the robust
    SD of the inliers' distances (1.4826 * median absolute deviation) and keep the points within
    ``outlier_sd`` robust SDs of the median distance; stop when the inlier set stops changing.
    ``initial`` is a starting circle (default: the Hyper fit of all points).
    Returns the fit to the inliers and the (N,) boolean inlier mask.
    """
    p = _as_points(points)
    inliers = np.ones(len(p), bool)
    fit = fit_circle_geometric(p, initial if initial is not None else _fit_hyper(p))
    for _ in range(max_iterations):
        x, y, r = fit.circle
        res = np.hypot(p[:, 0] - x, p[:, 1] - y) - r
        med = median(res[inliers])
        scale = max(MAD_TO_SD * median(np.abs(res[inliers] - med)), min_scale_px)
        new = np.abs(res - med) <= outlier_sd * scale
        if new.sum() < 3:
            raise FitError("points: fewer than 3 remain after rejecting outliers")
        if np.array_equal(new, inliers):
            break
        inliers = new
        fit = fit_circle_geometric(p[inliers], fit.circle)
    return fit, inliers


def fit_circle_ransac(
    points: np.ndarray,
    tolerance_px: float,
    radius_range_px: tuple[float, float] = (0.0, math.inf),
    *,
    samples: int = 120,
) -> tuple[Circle, np.ndarray, float]:
    """The circle through most of ``points`` (N, 2) within ``tolerance_px``, among up to half
    outliers (a straight structure merged with the mark, the frame's border, specks).

    RANSAC: the circles through ``samples`` fixed triples of points (``points`` in outline order;
    near and far apart along it, see ``_ransac_triples``) whose radius
    lies in ``radius_range_px``; the one with the most points within the tolerance wins, and
    the Kåsa fit to those points (then to the points within the tolerance of that fit) is the
    answer. Returns the circle, the (N,) inlier mask and the support: the inliers' count over
    the circle's circumference in units of the points' spacing (about the visible fraction
    of the circle for a pixel outline). Raises ``FitError`` when no triple gives a circle.
    """
    p = _as_points(points)
    n = len(p)
    idx = np.minimum((_TRIPLES[: min(samples, len(_TRIPLES))] * n).astype(np.intp), n - 1)
    if _kernels.ENABLED:
        found, x, y, r, inl, support = _kernels.ransac(
            np.ascontiguousarray(p), idx, float(radius_range_px[0]), float(radius_range_px[1]), float(tolerance_px))
        if not found:
            raise FitError("points: no three of them give a circle of the expected size")
        return Circle(float(x), float(y), float(r)), inl, float(support)
    mean = p.mean(axis=0)
    q = p - mean
    a, b, c = q[idx[:, 0]], q[idx[:, 1]], q[idx[:, 2]]
    ax, ay, bx, by, cx, cy = a[:, 0], a[:, 1], b[:, 0], b[:, 1], c[:, 0], c[:, 1]
    d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
        r = np.hypot(ax - ux, ay - uy)
    valid = np.isfinite(r) & (r >= radius_range_px[0]) & (r <= radius_range_px[1])
    if not valid.any():
        raise FitError("points: no three of them give a circle of the expected size")
    ux, uy, r = ux[valid], uy[valid], r[valid]
    dist = np.abs(np.hypot(q[None, :, 0] - ux[:, None], q[None, :, 1] - uy[:, None]) - r[:, None])
    best = int(np.argmax(np.count_nonzero(dist <= tolerance_px, axis=1)))
    inl = dist[best] <= tolerance_px
    circle = Circle(float(ux[best] + mean[0]), float(uy[best] + mean[1]), float(r[best]))
    for _ in range(2):
        if np.count_nonzero(inl) < 3:
            break
        try:
            refit = fit_circle_kasa(p[inl])
        except FitError:
            break
        new = np.abs(np.hypot(p[:, 0] - refit.x_px, p[:, 1] - refit.y_px) - refit.radius_px) <= tolerance_px
        if np.count_nonzero(new) < np.count_nonzero(inl) // 2:
            break
        circle, inl = refit, new
    support = float(np.count_nonzero(inl)) / max(2.0 * math.pi * circle.radius_px, 1e-9)
    return circle, inl, support
