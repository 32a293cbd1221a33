"""Spoke edge detection (paper Section 5, step 6) to a fraction of a pixel.

A *spoke* is a ray from a centre guess at angle theta (radians, measured from +x towards +y,
i.e. clockwise on screen since y grows downwards). Its intensity profile is sampled at radii
``radii_px`` with bilinear interpolation (one ``cv2.remap`` call for all spokes; on float32
images OpenCV's bilinear remap is exact to float precision, with no fixed-point rounding of the
sample positions). Each spoke gives one edge point: the radius where its profile crosses the
mark's edge. Because every edge point lies *on the ray*, a centre guess that is off by a pixel
only tilts the rays slightly; the points are still points of the edge.

Two edge estimators:

- ``edges_by_area``: the step position that balances the area under the profile between the
  levels at the window's ends. Needs no blur width; robust; used for the first pass.
- ``edges_by_fit``: per-spoke least squares of the model
  ``y(t) = (a + b t) (1 + c S((t - t0) / s))``, S a smooth symmetric step (logistic, close to
  the Gaussian-blurred edge), by Gauss-Newton vectorised over all spokes. The factor ``a + b t``
  absorbs an illumination gradient along the spoke, which would otherwise move opposite edges
  in opposite directions; because the model is symmetric about t0, a wrong ``s`` or a
  symmetric blur of any shape leaves t0 unbiased.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# S(u) = (1 + tanh(K u)) / 2 matches the Gaussian CDF Phi(u) to within 0.01 for K = 0.851
# (the logistic approximation Phi(u) ~ 1 / (1 + exp(-1.702 u))); tanh is much cheaper than erf.
_K = 0.851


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

    def points_px(self, radius_px: np.ndarray) -> np.ndarray:
        """(n, 2) points (x, y) at ``radius_px`` (n,) along each spoke."""
        cx, cy = self.center_px
        return np.column_stack(
            [cx + radius_px * np.cos(self.angles_rad), cy + radius_px * np.sin(self.angles_rad)]
        )


def spoke_angles(n: int) -> np.ndarray:
    """``n`` equally spaced angles (rad) in [0, 2 pi)."""
    return np.arange(n, dtype=np.float64) * (2.0 * np.pi / n)


def sample_spokes(
    image: np.ndarray, center_px: tuple[float, float], angles_rad: np.ndarray, radii_px: np.ndarray
) -> Spokes:
    """Sample ``image`` (rows, cols; uint8 or float32) along rays from ``center_px`` (x, y).

    Only the bounding box of the spokes is converted to float32, which keeps the cost
    independent of the frame size.
    """
    angles = np.asarray(angles_rad, dtype=np.float64)
    radii = np.asarray(radii_px, dtype=np.float64)
    cx, cy = float(center_px[0]), float(center_px[1])
    xs = cx + np.cos(angles)[:, None] * radii[None, :]
    ys = cy + np.sin(angles)[:, None] * radii[None, :]
    h, w = image.shape[:2]
    # bilinear interpolation reads the pixel at floor(x) + 1; keep every sample strictly inside
    inside = (
        (xs.min(axis=1) >= 0.0) & (xs.max(axis=1) <= w - 1.0) & (ys.min(axis=1) >= 0.0) & (ys.max(axis=1) <= h - 1.0)
    )
    x0 = int(max(np.floor(xs.min()) - 1, 0))
    y0 = int(max(np.floor(ys.min()) - 1, 0))
    x1 = int(min(np.ceil(xs.max()) + 2, w))
    y1 = int(min(np.ceil(ys.max()) + 2, h))
    if x1 <= x0 or y1 <= y0:
        profiles = np.zeros(xs.shape, np.float32)
        return Spokes((cx, cy), angles, radii, profiles, np.zeros(len(angles), bool))
    roi = np.ascontiguousarray(image[y0:y1, x0:x1], dtype=np.float32)
    profiles = cv2.remap(
        roi,
        (xs - x0).astype(np.float32),
        (ys - y0).astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return Spokes((cx, cy), angles, radii, profiles, inside)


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


def edges_by_area(spokes: Spokes, end_samples: int = 3) -> EdgeEstimates:
    """Edge radius per spoke by area balance between the window's end levels.

    With q(t) the profile scaled so the inner end is 0 and the outer end 1, an ideal step at t0
    has sum(q) dt = t_end - t0 (+ dt / 2); any blur symmetric about t0 leaves this unchanged.
    The edge width ``sigma_px`` is half the length of the profile between q = 0.16 and 0.84
    (the Gaussian's +-1 sigma): coarse, but enough to size the next pass's windows.
    Samples must be equally spaced.
    """
    p = spokes.profiles.astype(np.float64)
    r = spokes.radii_px
    dt = float(r[1] - r[0])
    inner = p[:, :end_samples].mean(axis=1)
    outer = p[:, -end_samples:].mean(axis=1)
    contrast = outer - inner
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (p - inner[:, None]) / contrast[:, None]
    radius = r[-1] + 0.5 * dt - q.sum(axis=1) * dt
    sigma = 0.5 * dt * np.count_nonzero((q > 0.16) & (q < 0.84), axis=1)
    ok = spokes.inside & np.isfinite(radius) & (radius > r[0]) & (radius < r[-1])
    return EdgeEstimates(radius, contrast, sigma, np.zeros(len(p)), ok)


def edges_by_fit(
    spokes: Spokes,
    sigma_px: float | np.ndarray,
    *,
    initial_radius_px: np.ndarray | None = None,
    fit_sigma: bool = False,
    iterations: int = 3,
) -> EdgeEstimates:
    """Edge radius per spoke by Gauss-Newton fits of ``(a + b t) (1 + c S((t - t0) / s))``.

    The illumination multiplies both levels, so its gradient along the spoke is a factor
    ``a + b t`` of the whole profile (an additive slope would leave a bias that grows with the
    blur). ``sigma_px`` is the edge width to start from (fixed unless ``fit_sigma``);
    ``initial_radius_px`` (n,) the starting edge radii (default: the window's centre).
    ``contrast`` is returned in grey levels (outer minus inner level at the edge).
    """
    p = spokes.profiles.astype(np.float64)
    n, m = p.shape
    r = spokes.radii_px
    r_mid = 0.5 * float(r[0] + r[-1])
    t = (r - r_mid)[None, :]  # centred so a and b are nearly uncorrelated
    half_window = 0.5 * float(r[-1] - r[0])
    k = max(1, m // 8)
    a = p[:, :k].mean(axis=1)
    a = np.where(np.abs(a) > 1e-6, a, 1e-6)
    c = p[:, -k:].mean(axis=1) / a - 1.0
    b = np.zeros(n)
    t0 = np.zeros(n) if initial_radius_px is None else np.asarray(initial_radius_px, float) - r_mid
    t0 = np.where(np.isfinite(t0), t0, 0.0)
    s = np.broadcast_to(np.asarray(sigma_px, dtype=np.float64), (n,)).copy()
    n_par = 5 if fit_sigma else 4
    ridge = 1e-9 * np.eye(n_par)
    tb = np.broadcast_to(t, (n, m))
    for _ in range(iterations):
        u = (t - t0[:, None]) / s[:, None]
        th = np.tanh(_K * u)
        step = 0.5 * (1.0 + th)
        level = a[:, None] + b[:, None] * t
        gain = 1.0 + c[:, None] * step
        res = p - level * gain
        g = (-(0.5 * _K) * c / s)[:, None] * level * (1.0 - th * th)  # d model / d t0
        cols = [gain, tb * gain, level * step, g]
        if fit_sigma:
            cols.append(g * u)  # d model / d s
        jac = np.stack(cols, axis=1)  # (n, p, m)
        normal = jac @ jac.transpose(0, 2, 1) + ridge
        delta = np.linalg.solve(normal, jac @ res[:, :, None])[:, :, 0]
        a = a + delta[:, 0]
        b = b + delta[:, 1]
        c = c + delta[:, 2]
        # a step much larger than the edge width means the fit is lost; limit it
        t0 = t0 + np.clip(delta[:, 3], -s, s)
        if fit_sigma:
            s = np.clip(s + np.clip(delta[:, 4], -0.5 * s, 0.5 * s), 0.2, 2.0 * half_window)
    u = (t - t0[:, None]) / s[:, None]
    model = (a[:, None] + b[:, None] * t) * (1.0 + c[:, None] * 0.5 * (1.0 + np.tanh(_K * u)))
    misfit = np.sqrt(np.mean((p - model) ** 2, axis=1))
    radius = r_mid + t0
    contrast = (a + b * t0) * c
    ok = spokes.inside & np.isfinite(radius) & np.isfinite(c) & (np.abs(t0) < half_window - s) & (c != 0.0)
    return EdgeEstimates(radius, contrast, s, misfit, ok)
