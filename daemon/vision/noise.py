"""Pixel noise through bilinear interpolation: covariances of interpolated samples.

A bilinearly interpolated sample is a mixture of up to four pixels, so samples closer than
two pixels share noise. These tables give that covariance per unit pixel noise variance, for
the spokes of a circle and the profiles across a cross's bars; the derivation is in
docs/vision.md ("Noise of interpolated samples").
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from daemon.vision import _kernels

#: The variance of a bilinearly interpolated sample per unit pixel variance, averaged over its
#: sub-pixel position: (2/3)^2.
SAMPLE_VARIANCE = 4.0 / 9.0


@lru_cache(maxsize=1)
def sample_noise_kernel() -> tuple[np.ndarray, np.ndarray]:
    """A table (d, K(d)), d in [0, 2 sqrt 2] px: the covariance of two bilinear samples d apart
    per unit pixel variance, averaged over sub-pixel position and direction (K(0) = 4/9).
    Read-only."""
    d = np.linspace(0.0, 2.0 * math.sqrt(2.0), 283)
    phi = (np.arange(90) + 0.5) * (0.5 * math.pi / 90)

    def a(u: np.ndarray) -> np.ndarray:
        # the triangle kernel's autocorrelation, averaged over the sub-pixel position
        u = np.abs(u)
        return np.where(u <= 1.0, 2.0 / 3.0 - u * u + 0.5 * u**3, np.where(u < 2.0, (2.0 - u) ** 3 / 6.0, 0.0))

    k = (a(np.outer(d, np.cos(phi))) * a(np.outer(d, np.sin(phi)))).mean(axis=1)
    for v in (d, k):
        v.setflags(write=False)
    return d, k


@lru_cache(maxsize=128)
def spoke_window_kernels(n: int, m: int, step_px: float, first_radius_px: float) -> np.ndarray:
    """(L + 1, m, m) covariances, per unit pixel variance, of the samples of one spoke (L = 0)
    and of spokes L = 1.. apart (while they can share pixels), for ``n`` spokes with ``m``
    samples ``step_px`` apart from ``first_radius_px`` (which callers round: the neighbours'
    terms change slowly with it: to a whole pixel). Read-only."""
    dk, kk = sample_noise_kernel()
    if _kernels.ENABLED:
        out = _kernels.window_kernels(int(n), int(m), float(step_px), float(first_radius_px), dk, kk)
        out.setflags(write=False)
        return out
    radii = first_radius_px + step_px * np.arange(m)
    dth = 2.0 * math.pi / n
    mats = [np.interp(np.abs(np.subtract.outer(radii, radii)), dk, kk)]
    for lag in range(1, n // 2):
        if 2.0 * first_radius_px * math.sin(0.5 * lag * dth) >= dk[-1]:
            break
        d2 = np.add.outer(radii**2, radii**2) - (2.0 * math.cos(lag * dth)) * np.outer(radii, radii)
        mats.append(np.interp(np.sqrt(np.maximum(d2, 0.0)), dk, kk))
    out = np.stack(mats)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=64)
def profile_kernels(m_half: int, step_px: float) -> np.ndarray:
    """(L + 1, m, m) covariances, per unit pixel variance, of the bilinear samples of one
    straight profile (L = 0) and of parallel profiles L = 1, 2, .. ``step_px`` apart (while they
    share pixels), for samples ``step_px`` * (-m_half .. m_half) along each. Read-only."""
    dk, kk = sample_noise_kernel()
    across = step_px * np.arange(-m_half, m_half + 1)
    dt2 = np.square(np.subtract.outer(across, across))
    mats = []
    lag = 0
    while lag * step_px < dk[-1]:
        mats.append(np.interp(np.sqrt(dt2 + (lag * step_px) ** 2), dk, kk))
        lag += 1
    out = np.stack(mats)
    out.setflags(write=False)
    return out
