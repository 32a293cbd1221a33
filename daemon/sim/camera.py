"""The simulated CCD camera: 8-bit frames of the fiducial mark with exact ground truth.

Conventions: image arrays are (rows, columns) = (height, width), uint8. Pixel coordinates are
(x = column, y = row) with pixel *centres* at integers (OpenCV's convention), so the centre of a
768 x 494 frame is (383.5, 246.5).

Image formation, in order:
1. the mark's ideal indicator (a disk of radius ``radius_px`` or an axis-aligned cross),
2. integrated over each pixel's square area and convolved with a Gaussian point spread of
   ``blur_sigma_px``. For the disk this uses the exact straight-edge profile (box * Gaussian,
   evaluated at the signed distance to the circle; the curvature error is a radius bias of order
   sigma^2 / (2 R) and cannot move the centre); for the cross it is exact (separable),
3. optional dust particles (small disks straddling the edge, moving with the mask),
4. grey levels by polarity (``dark``: the hole is darker than the mask surface, as under a ring
   light; ``bright``: back-lit hole), times a ring-light fall-off and tilt field,
5. shot noise (variance ``shot_noise_gain * signal``) and read noise (SD ``read_noise``),
   rounded and saturated to uint8.

A frame costs about 1-2 ms (see bench/sim.py): the mark is rendered in a region of interest, and
the Gaussian noise comes from OpenCV's generator seeded from this camera's numpy Generator, so a
seed still fixes every frame bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from daemon import paper
from daemon.schema import check_rules, rule

_SQRT2 = math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


@dataclass(frozen=True)
class CameraConfig:
    """Simulated camera and mark. Lengths in pixels unless the name says µm; levels in grey levels."""

    width_px: int = rule(paper.CAMERA_WIDTH_PX, min=16, max=8192)
    height_px: int = rule(paper.CAMERA_HEIGHT_PX, min=16, max=8192)
    frame_rate_hz: float = rule(30.0, gt=0.0, max=1000.0)
    #: image px per µm of stage motion (the paper's characteristic matrix A, Table 4 Case I).
    image_from_stage: tuple[tuple[float, float], tuple[float, float]] = rule(paper.TABLE4_CASE_I)
    #: where the mark's centre appears when the stage sits at its reference position (px).
    center_at_reference_px: tuple[float, float] = rule(
        ((paper.CAMERA_WIDTH_PX - 1) / 2.0, (paper.CAMERA_HEIGHT_PX - 1) / 2.0)
    )
    #: optics scale on the mask (µm per image px). 0 = derived as 1/sqrt(|det A|): the mark is
    #: imaged through the optics only, so it stays a circle even when A is not a similarity
    #: (A also holds the stage axes' skew and scale errors).
    um_per_px: float = rule(0.0, min=0.0)
    mark: str = rule("circle", choices=("circle", "cross"))
    mark_diameter_um: float = rule(paper.MARK_DIAMETER_UM, gt=0.0)
    cross_arm_um: float = rule(30.0, gt=0.0)  # full length of each bar
    cross_width_um: float = rule(5.0, gt=0.0)
    polarity: str = rule("dark", choices=("dark", "bright"))
    dark_level: float = rule(40.0, min=0.0, max=255.0)
    bright_level: float = rule(190.0, min=0.0, max=255.0)
    blur_sigma_px: float = rule(1.0, min=0.0, max=20.0)
    #: fraction of brightness lost at the frame's corners (ring-light fall-off, quadratic).
    illumination_falloff: float = rule(0.15, min=0.0, max=0.95)
    #: linear illumination change across the frame width / height (fraction).
    illumination_tilt: tuple[float, float] = rule((0.0, 0.0), min=-0.9, max=0.9)
    read_noise: float = rule(2.0, min=0.0, max=100.0)
    #: grey levels per photo-electron: shot-noise variance = gain * signal.
    shot_noise_gain: float = rule(0.02, min=0.0, max=10.0)
    dust_count: int = rule(0, min=0, max=100)
    dust_radius_px: float = rule(2.0, gt=0.0, max=50.0)
    #: camera-to-mask vibration, SD of the per-frame image displacement (px).
    vibration_sd_px: float = rule(0.0, min=0.0, max=50.0)

    def __post_init__(self) -> None:
        check_rules(self, "camera")
        a = np.asarray(self.image_from_stage, dtype=float)
        if a.shape != (2, 2) or not np.all(np.isfinite(a)):
            raise ValueError(f"image_from_stage = {self.image_from_stage!r}: expected a finite 2x2 matrix")
        if abs(np.linalg.det(a)) < 1e-9:
            raise ValueError(f"image_from_stage = {self.image_from_stage!r}: expected an invertible matrix")
        if self.dark_level >= self.bright_level:
            raise ValueError(
                f"dark_level = {self.dark_level!r}: expected below bright_level = {self.bright_level!r}"
            )

    @property
    def optics_um_per_px(self) -> float:
        """µm on the mask per image pixel (configured, or derived from image_from_stage)."""
        if self.um_per_px > 0:
            return self.um_per_px
        return 1.0 / math.sqrt(abs(float(np.linalg.det(np.asarray(self.image_from_stage)))))

    @property
    def radius_px(self) -> float:
        """True radius of the circular mark in pixels."""
        return self.mark_diameter_um / 2.0 / self.optics_um_per_px


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of one rendered frame. Never for anything that controls the stage."""

    center_px: tuple[float, float]  # true mark centre (x = column, y = row), vibration included
    radius_px: float  # circle radius, or half the cross arm length
    mark: str


def _erf(x: np.ndarray) -> np.ndarray:
    """Vectorised erf (Abramowitz & Stegun 7.1.26, |error| < 1.5e-7)."""
    s = np.sign(x)
    a = np.abs(x)
    t = 1.0 / (1.0 + 0.3275911 * a)
    y = 1.0 - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t + 0.254829592) * t * np.exp(-a * a)
    return s * y


def _phi_cdf(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + _erf(z / _SQRT2))


def edge_profile(u: np.ndarray, sigma_px: float) -> np.ndarray:
    """Fraction of a pixel covered by the half-plane {t < u}, after a Gaussian blur.

    ``u`` is the signed distance (px) from the pixel centre to the edge, positive inside, for an
    edge parallel to a pixel side. The pixel is a unit box; the result is box * Gaussian(sigma)
    of a step, in [0, 1].
    """
    return oriented_edge_profile(u, np.ones_like(u), np.zeros_like(u), sigma_px)


def _k(t: np.ndarray, sigma_px: float) -> np.ndarray:
    """Second antiderivative of the blurred step Phi(t / sigma) (of the step itself if sigma = 0)."""
    if sigma_px <= 1e-6:
        return np.where(t > 0, 0.5 * t * t, 0.0)
    z = t / sigma_px
    return 0.5 * (t * t + sigma_px**2) * _phi_cdf(z) + 0.5 * t * sigma_px * _INV_SQRT_2PI * np.exp(-0.5 * z * z)


def _g(t: np.ndarray, sigma_px: float) -> np.ndarray:
    """First antiderivative of the blurred step."""
    if sigma_px <= 1e-6:
        return np.maximum(t, 0.0)
    z = t / sigma_px
    return t * _phi_cdf(z) + sigma_px * _INV_SQRT_2PI * np.exp(-0.5 * z * z)


def oriented_edge_profile(u: np.ndarray, a: np.ndarray, b: np.ndarray, sigma_px: float) -> np.ndarray:
    """Exact coverage of a unit square pixel by a blurred half-plane whose normal is (a, b).

    Projected on the edge normal, the square becomes the sum of two uniform variables of widths
    |a| and |b| (a trapezoid); the coverage is that trapezoid's CDF convolved with the Gaussian,
    evaluated at ``u``: [K(u+p) - K(u+m) - K(u-m) + K(u-p)] / (|a| |b|) with p = (|a|+|b|)/2,
    m = (|a|-|b|)/2 and K the blurred step's second antiderivative. When one width is tiny the
    single-box form [G(u+1/2) - G(u-1/2)] is used (same limit, no cancellation).
    """
    a = np.abs(a)
    b = np.abs(b)
    hi = np.maximum(a, b)
    lo = np.minimum(a, b)
    p = 0.5 * (hi + lo)
    m = 0.5 * (hi - lo)
    thin = lo < 1e-3
    lo_safe = np.where(thin, 1.0, lo)
    two = (_k(u + p, sigma_px) - _k(u + m, sigma_px) - _k(u - m, sigma_px) + _k(u - p, sigma_px)) / (hi * lo_safe)
    one = (_g(u + 0.5 * hi, sigma_px) - _g(u - 0.5 * hi, sigma_px)) / hi
    return np.clip(np.where(thin, one, two), 0.0, 1.0)


class Camera:
    """Renders frames of the mark at a given image position. Deterministic for a given seed."""

    def __init__(self, config: CameraConfig | None = None, seed: int | np.random.Generator = 0):
        self.config = config or CameraConfig()
        self._rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        c = self.config
        h, w = c.height_px, c.width_px
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / (cx**2 + cy**2)
        tilt_x, tilt_y = c.illumination_tilt
        self._illumination = (
            (1.0 - c.illumination_falloff * r2)
            * (1.0 + tilt_x * (xx - cx) / w)
            * (1.0 + tilt_y * (yy - cy) / h)
        ).astype(np.float32)
        # Dust sits on the mask: fixed angles and radial offsets, moving with the mark.
        n = c.dust_count
        self._dust_angle = self._rng.uniform(0.0, 2.0 * math.pi, n)
        self._dust_offset_px = self._rng.uniform(-0.7, 0.7, n) * c.dust_radius_px
        # Static parts of the frame, computed once: background signal and its noise SD.
        self._levels = (c.bright_level, c.dark_level) if c.polarity == "dark" else (c.dark_level, c.bright_level)
        self._background = (self._levels[0] * self._illumination).astype(np.float32)
        self._noisy = c.read_noise > 0 or c.shot_noise_gain > 0
        self._sd_background = self._noise_sd(self._background)
        self._sd = self._sd_background.copy()
        self._signal = self._background.copy()
        self._noise = np.empty((h, w), np.float32)
        self._last_roi: tuple[slice, slice] = (slice(0, 0), slice(0, 0))

    def _noise_sd(self, signal: np.ndarray) -> np.ndarray:
        c = self.config
        return np.sqrt(c.read_noise**2 + c.shot_noise_gain * np.maximum(signal, 0.0)).astype(np.float32)

    def center_px_for(self, position_um: tuple[float, float] | np.ndarray) -> tuple[float, float]:
        """Image position (px) of the mark's centre for a stage position (µm, from the reference)."""
        c = self.config
        b = np.asarray(c.image_from_stage) @ np.asarray(position_um, dtype=float)
        return (float(c.center_at_reference_px[0] + b[0]), float(c.center_at_reference_px[1] + b[1]))

    def coverage(self, center_px: tuple[float, float]) -> tuple[np.ndarray, tuple[slice, slice]]:
        """Mark coverage in [0, 1] over a region of interest, and that region's (rows, cols) slices."""
        c = self.config
        x0, y0 = center_px
        margin = 1.0 + 6.0 * c.blur_sigma_px
        if c.mark == "circle":
            half = self.radius_px + margin + (c.dust_radius_px * 1.7 if c.dust_count else 0.0)
        else:
            half = c.cross_arm_um / 2.0 / c.optics_um_per_px + margin
        r0, r1 = max(0, math.floor(y0 - half)), min(c.height_px, math.ceil(y0 + half) + 1)
        c0, c1 = max(0, math.floor(x0 - half)), min(c.width_px, math.ceil(x0 + half) + 1)
        if r0 >= r1 or c0 >= c1:
            return np.zeros((0, 0), np.float64), (slice(0, 0), slice(0, 0))
        xs = np.arange(c0, c1, dtype=np.float64) - x0
        ys = np.arange(r0, r1, dtype=np.float64) - y0
        sig = c.blur_sigma_px
        if c.mark == "circle":
            dx, dy = np.broadcast_arrays(xs[None, :], ys[:, None])
            d = np.maximum(np.sqrt(dx * dx + dy * dy), 1e-9)
            u = self.radius_px - d
            # only the edge band needs the exact profile; the rest is fully in or out
            band = np.abs(u) < 0.75 + 7.0 * sig
            cov = (u > 0).astype(np.float64)
            cov[band] = oriented_edge_profile(u[band], dx[band] / d[band], dy[band] / d[band], sig)
            for ang, off in zip(self._dust_angle, self._dust_offset_px):
                dx = (self.radius_px + off) * math.cos(ang)
                dy = (self.radius_px + off) * math.sin(ang)
                dd = np.sqrt((xs[None, :] - dx) ** 2 + (ys[:, None] - dy) ** 2)
                cov = 1.0 - (1.0 - cov) * (1.0 - edge_profile(c.dust_radius_px - dd, sig))
        else:
            half_len = c.cross_arm_um / 2.0 / c.optics_um_per_px
            half_w = c.cross_width_um / 2.0 / c.optics_um_per_px

            def bar(t: np.ndarray, h: float) -> np.ndarray:
                # blurred box-pixel coverage of the interval [-h, h]
                return edge_profile(t + h, sig) - edge_profile(t - h, sig)

            lx, ly = bar(xs, half_len), bar(ys, half_len)
            wx, wy = bar(xs, half_w), bar(ys, half_w)
            # union of the bars: horizontal + vertical - their (square) intersection; blur is linear
            cov = wy[:, None] * lx[None, :] + ly[:, None] * wx[None, :] - wy[:, None] * wx[None, :]
        return cov, (slice(r0, r1), slice(c0, c1))

    @property
    def radius_px(self) -> float:
        return self.config.radius_px

    def expected_signal(self, center_px: tuple[float, float]) -> np.ndarray:
        """Noise-free signal (grey levels, float32 (height, width)) of the mark at ``center_px``.

        The mean of ``render``'s frames before noise and rounding, without vibration; touches
        neither the generator nor the frame buffers (for Fisher information / Cramér-Rao bounds).
        """
        bg, mk = self._levels
        sig = self._background.copy()
        cov, roi = self.coverage((float(center_px[0]), float(center_px[1])))
        if cov.size:
            sig[roi] = ((bg + (mk - bg) * cov) * self._illumination[roi]).astype(np.float32)
        return sig

    def render(self, center_px: tuple[float, float]) -> tuple[np.ndarray, FrameTruth]:
        """Render one frame with the mark centred at ``center_px`` (x, y) plus vibration.

        Returns ``(image, truth)``: image (height, width) uint8; truth.center_px is where the
        mark really is in this frame.
        """
        c = self.config
        rng = self._rng
        cx, cy = float(center_px[0]), float(center_px[1])
        if c.vibration_sd_px > 0:
            jx, jy = rng.normal(0.0, c.vibration_sd_px, 2)
            cx, cy = cx + float(jx), cy + float(jy)
        bg, mk = self._levels
        sig, sd = self._signal, self._sd
        # restore the previous frame's region of interest to the static background
        prev = self._last_roi
        sig[prev] = self._background[prev]
        sd[prev] = self._sd_background[prev]
        cov, roi = self.coverage((cx, cy))
        self._last_roi = roi
        if cov.size:
            sig[roi] = ((bg + (mk - bg) * cov) * self._illumination[roi]).astype(np.float32)
            sd[roi] = self._noise_sd(sig[roi])
        if self._noisy:
            # OpenCV's generator is per thread; seeding it from our Generator right before use
            # keeps frames reproducible for a seed.
            cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
            cv2.randn(self._noise, 0.0, 1.0)
            cv2.multiply(self._noise, sd, dst=self._noise)
            # add, round to nearest and saturate to [0, 255] in one pass
            image = cv2.add(sig, self._noise, dtype=cv2.CV_8U)
        else:
            image = cv2.add(sig, 0.0, dtype=cv2.CV_8U)
        truth = FrameTruth(center_px=(cx, cy), radius_px=self._truth_radius(), mark=c.mark)
        return image, truth

    def _truth_radius(self) -> float:
        c = self.config
        if c.mark == "circle":
            return self.radius_px
        return c.cross_arm_um / 2.0 / c.optics_um_per_px
