"""An image model of the fiducial written independently of ``daemon/sim/camera.py``, with ground
truth and its own Cramér–Rao bound.

Where the simulated camera blurs with a Gaussian and adds Gaussian read + shot noise to a
centred ring light, this model differs in every part that a vision pipeline could get tuned to:

- point spread: a **defocus disk** (uniform pillbox of radius ``defocus_px``), not a Gaussian;
  each pixel integrates it over its square by 4 x 4 Gauss–Legendre points (the edge of the disk
  or bar locally straight at each point);
- noise: **photon shot noise** (Poisson electrons at a stated full well for the top grey level)
  plus read noise in electrons, then 8-bit (or 12-bit in uint16) quantisation;
- illumination: **vignetting** 1 - v rho^2 about an optical axis off the frame's centre, times a
  linear gradient; the mark's transmittance multiplies it;
- the scene: a disk of any radius (or a cross), anywhere (also cut by the frame's edges), an
  opaque **straight-edged structure** over part of it (a half-plane at any angle), **dust**
  specks (small dark disks) on its edge, a **scratch** (a thin dark line) across it, either
  polarity, any contrast.

``expected(scene)`` is the noise-free mean image (float64 grey levels), ``render(scene, rng)``
one noisy frame, ``crlb_px(scene)`` the bound on the RMS centre error of any unbiased estimator:
the Fisher information of the model's own expected image and noise variance, by central
differences, for (x, y, radius, mark level, background level) with the rest known.
``small_scene`` and ``random_scene`` make the scenes the benchmark and the unit tests use.

Coordinates: (x = column, y = row) px, pixel centres at integers.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

# 4-point Gauss-Legendre nodes on [-1/2, 1/2] and weights summing to 1
_GL_X = np.array([-0.8611363115940526, -0.3399810435848563, 0.3399810435848563, 0.8611363115940526]) / 2.0
_GL_W = np.array([0.3478548451374538, 0.6521451548625461, 0.6521451548625461, 0.3478548451374538]) / 2.0


@dataclass(frozen=True)
class Scene:
    """One frame's scene. Lengths px, levels in grey levels of the 8-bit scale (0-255)."""

    center_px: tuple[float, float]
    radius_px: float = 53.3
    width_px: int = 768
    height_px: int = 494
    mark: str = "circle"  # or "cross": bars of half-length radius_px, half-width cross_half_width_px
    cross_half_width_px: float = 8.6
    cross_angle_rad: float = 0.0
    background_level: float = 170.0  # the mask's level at the optical axis
    mark_level: float = 35.0  # the hole's (dark) or back-lit (bright) level there
    defocus_px: float = 1.5  # radius of the pillbox PSF
    vignetting: float = 0.25  # fraction lost at rho = 1 (a frame corner from the axis)
    axis_px: tuple[float, float] = (420.0, 220.0)  # optical axis
    gradient: tuple[float, float] = (0.06, -0.04)  # fraction across the frame width / height
    full_well_e: float = 6000.0  # electrons at grey level 255
    read_noise_e: float = 12.0
    bits: int = 8  # 8: uint8; 10-16: uint16 at that bit depth
    #: (normal angle rad, distance from the mark's centre px, level, width px): an opaque
    #: straight strip (a line of the mask's pattern) from that distance outwards
    occluder: tuple[float, float, float, float] | None = None
    #: dust specks (x, y, radius px), all at ``dust_level``
    dust: tuple[tuple[float, float, float], ...] = field(default=())
    dust_level: float = 30.0
    #: a scratch: (x0, y0, x1, y1, half-width px) at ``dust_level``
    scratch: tuple[float, float, float, float, float] | None = None


def _esf(u: np.ndarray, b: float) -> np.ndarray:
    """Edge spread of a pillbox of radius b: the fraction of the disk with t < u."""
    if b <= 1e-6:
        return (u > 0).astype(np.float64)
    v = np.clip(u / b, -1.0, 1.0)
    return 0.5 + (v * np.sqrt(1.0 - v * v) + np.arcsin(v)) / math.pi


def _subpixel_grid(xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 16 quadrature points of every pixel (xs, ys flat, (k,)): (k, 16) x, y and (16,) weights."""
    ox, oy = np.meshgrid(_GL_X, _GL_X)
    w = np.outer(_GL_W, _GL_W).ravel()
    return xs[:, None] + ox.ravel()[None, :], ys[:, None] + oy.ravel()[None, :], w


def _coverage(shape_fn, xs: np.ndarray, ys: np.ndarray, band_px: float) -> np.ndarray:
    """Pixel-integrated, blurred coverage of a shape given by ``shape_fn(x, y) -> signed distance``
    (positive inside): quadrature only where the pixel centre is within ``band_px`` of the edge."""
    d = shape_fn(xs, ys)
    out = (d > 0).astype(np.float64)
    band = np.abs(d) < band_px
    if band.any():
        qx, qy, w = _subpixel_grid(xs[band], ys[band])
        out[band] = shape_fn.blurred(qx, qy) @ w
    return out


class _Shape:
    """A shape with a signed distance (positive inside) and its PSF-blurred coverage."""

    def __init__(self, dist, blur: float, exact_blur=None):
        self._dist, self._b, self._exact = dist, blur, exact_blur

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self._dist(x, y)

    def blurred(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if self._exact is not None:
            return self._exact(x, y)
        return _esf(self._dist(x, y), self._b)


def _mark_shape(s: Scene, cx: float, cy: float, r: float) -> _Shape:
    b = s.defocus_px
    if s.mark == "circle":
        return _Shape(lambda x, y: r - np.hypot(x - cx, y - cy), b)
    c, sn = math.cos(s.cross_angle_rad), math.sin(s.cross_angle_rad)
    hw = s.cross_half_width_px

    def parts(x, y):
        along, across = (x - cx) * c + (y - cy) * sn, -(x - cx) * sn + (y - cy) * c
        return along, across

    def dist(x, y):
        a, t = parts(x, y)
        bar1 = np.minimum(hw - np.abs(t), r - np.abs(a))
        bar2 = np.minimum(hw - np.abs(a), r - np.abs(t))
        return np.maximum(bar1, bar2)

    def exact(x, y):
        a, t = parts(x, y)
        b1 = _esf(hw - np.abs(t), b) * _esf(r - np.abs(a), b)
        b2 = _esf(hw - np.abs(a), b) * _esf(r - np.abs(t), b)
        both = _esf(hw - np.abs(t), b) * _esf(hw - np.abs(a), b)
        return b1 + b2 - both

    return _Shape(dist, b, exact)


def illumination(s: Scene) -> np.ndarray:
    """(height, width) illumination field (1 at the optical axis)."""
    h, w = s.height_px, s.width_px
    x = np.arange(w, dtype=np.float64)[None, :]
    y = np.arange(h, dtype=np.float64)[:, None]
    ax, ay = s.axis_px
    corner = max(math.hypot(px - ax, py - ay) for px in (0, w - 1) for py in (0, h - 1))
    rho2 = ((x - ax) ** 2 + (y - ay) ** 2) / corner**2
    gx, gy = s.gradient
    return (1.0 - s.vignetting * rho2) * (1.0 + gx * (x - ax) / w) * (1.0 + gy * (y - ay) / h)


def _roi(s: Scene, cx: float, cy: float, r: float) -> tuple[slice, slice]:
    half = r * (1.0 if s.mark == "circle" else 1.0) + s.defocus_px + 3.0
    if s.mark == "cross":
        half = math.hypot(r, s.cross_half_width_px) + s.defocus_px + 3.0
    r0, r1 = max(int(math.floor(cy - half)), 0), min(int(math.ceil(cy + half)) + 1, s.height_px)
    c0, c1 = max(int(math.floor(cx - half)), 0), min(int(math.ceil(cx + half)) + 1, s.width_px)
    return slice(r0, max(r1, r0)), slice(c0, max(c1, c0))


def _grid(roi: tuple[slice, slice]) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    ys = np.arange(roi[0].start, roi[0].stop, dtype=np.float64)
    xs = np.arange(roi[1].start, roi[1].stop, dtype=np.float64)
    xx, yy = np.meshgrid(xs, ys)
    return xx.ravel(), yy.ravel(), xx.shape


def _opaque(s: Scene) -> tuple[np.ndarray, np.ndarray] | None:
    """Coverage o of the opaque layers (occluder, dust, scratch) over the whole frame and their
    coverage-weighted level lo (None when there are none)."""
    if s.occluder is None and not s.dust and s.scratch is None:
        return None
    fx, fy, shape = _grid((slice(0, s.height_px), slice(0, s.width_px)))
    o = np.zeros(fx.size)
    lo = np.zeros(fx.size)
    b = s.defocus_px
    band = b + 1.0
    cx, cy = s.center_px

    def add(shape_fn: _Shape, level: float) -> None:
        nonlocal o, lo
        c = _coverage(shape_fn, fx, fy, band)
        # later layers lie on top: coverage combines as 1 - (1 - o)(1 - c)
        lo = lo * (1.0 - c) + level * c
        o = 1.0 - (1.0 - o) * (1.0 - c)

    if s.occluder is not None:
        ang, dist, level, width = s.occluder
        nx, ny = math.cos(ang), math.sin(ang)
        mid, half = dist + 0.5 * width, 0.5 * width
        add(_Shape(lambda x, y: half - np.abs((x - cx) * nx + (y - cy) * ny - mid), b), level)
    for dx, dy, dr in s.dust:
        add(_Shape(lambda x, y, dx=dx, dy=dy, dr=dr: dr - np.hypot(x - dx, y - dy), b), s.dust_level)
    if s.scratch is not None:
        x0, y0, x1, y1, hw = s.scratch
        length = math.hypot(x1 - x0, y1 - y0)
        ux, uy = (x1 - x0) / length, (y1 - y0) / length

        def seg(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            t = np.clip((x - x0) * ux + (y - y0) * uy, 0.0, length)
            return hw - np.hypot(x - (x0 + t * ux), y - (y0 + t * uy))

        add(_Shape(seg, b), s.dust_level)
    return o.reshape(shape), lo.reshape(shape)


def expected(s: Scene, *, center_px: tuple[float, float] | None = None, radius_px: float | None = None) -> np.ndarray:
    """The noise-free image (height, width) float64 grey levels (8-bit scale), optionally with
    the mark moved or resized (the occluder, dust and scratch stay where the scene puts them)."""
    cx, cy = s.center_px if center_px is None else center_px
    r = s.radius_px if radius_px is None else radius_px
    clear = np.full((s.height_px, s.width_px), s.background_level)
    roi = _roi(s, cx, cy, r)
    if roi[0].stop > roi[0].start and roi[1].stop > roi[1].start:
        fx, fy, shape = _grid(roi)
        m = _coverage(_mark_shape(s, cx, cy, r), fx, fy, s.defocus_px + 1.0).reshape(shape)
        clear[roi] += (s.mark_level - s.background_level) * m
    layers = _opaque(s)
    if layers is not None:
        o, lo = layers
        clear = (1.0 - o) * clear + lo
    return clear * illumination(s)


def noise_variance(s: Scene, mean: np.ndarray) -> np.ndarray:
    """Per-pixel variance (grey levels^2, 8-bit scale) of a frame whose mean is ``mean``: shot
    noise, read noise and the quantisation of the output's bit depth."""
    g = 255.0 / s.full_well_e  # grey levels per electron
    q = 255.0 / (2**s.bits - 1)  # one output code in 8-bit grey levels
    return g * np.maximum(mean, 0.0) + (g * s.read_noise_e) ** 2 + q * q / 12.0


def render(s: Scene, rng: np.random.Generator, mean: np.ndarray | None = None) -> np.ndarray:
    """One noisy frame: uint8 (bits 8) or uint16 codes at ``bits`` (10-16)."""
    mu = expected(s) if mean is None else mean
    e = rng.poisson(np.maximum(mu, 0.0) * (s.full_well_e / 255.0)).astype(np.float64)
    e += rng.normal(0.0, s.read_noise_e, e.shape)
    top = 2**s.bits - 1
    codes = np.clip(np.rint(e * (top / s.full_well_e)), 0, top)
    return codes.astype(np.uint8 if s.bits == 8 else np.uint16)


def crlb_px(s: Scene, step_px: float = 1e-3) -> float:
    """Cramér–Rao bound on the RMS centre error (px) for this scene: Fisher information of
    (x, y, radius, mark level, background level), the rest of the scene known."""
    cx, cy = s.center_px
    r = s.radius_px
    roi = _roi(s, cx, cy, r + 2.0)
    mu = expected(s)
    var = noise_variance(s, mu)[roi].ravel()
    cols = []
    for dc, dr in (((step_px, 0.0), 0.0), ((0.0, step_px), 0.0), ((0.0, 0.0), step_px)):
        hi = expected(s, center_px=(cx + dc[0], cy + dc[1]), radius_px=r + dr)[roi]
        lo = expected(s, center_px=(cx - dc[0], cy - dc[1]), radius_px=r - dr)[roi]
        cols.append(((hi - lo) / (2.0 * step_px)).ravel())
    # the levels enter linearly: d mu / d level from two exact renders
    for name in ("mark_level", "background_level"):
        d = 1.0
        hi = expected(dataclasses.replace(s, **{name: getattr(s, name) + d}))[roi]
        cols.append(((hi - mu[roi]) / d).ravel())
    jac = np.stack(cols, axis=1)
    info = jac.T @ (jac / var[:, None])
    cov = np.linalg.inv(info)
    return math.sqrt(float(cov[0, 0] + cov[1, 1]))


# --- scenes ------------------------------------------------------------------------------


def place_partial(rng: np.random.Generator, s: Scene, fraction_out: float) -> tuple[float, float]:
    """A centre with ``fraction_out`` of the circumference beyond one random border."""
    w, h, r = s.width_px, s.height_px, s.radius_px
    d = r * math.cos(math.pi * fraction_out) - 0.5
    side = int(rng.integers(4))
    along_x = float(rng.uniform(min(r + 10, w / 2), max(w - 1 - r - 10, w / 2)))
    along_y = float(rng.uniform(min(r + 10, h / 2), max(h - 1 - r - 10, h / 2)))
    return [(d, along_y), (w - 1 - d, along_y), (along_x, d), (along_x, h - 1 - d)][side]


def place_full(rng: np.random.Generator, s: Scene, margin_px: float = 12.0) -> tuple[float, float]:
    """A centre that keeps the whole mark (plus a margin) in the frame, or the frame's middle
    region when it cannot."""
    w, h, r = s.width_px, s.height_px, s.radius_px
    mx, my = min(r + margin_px, 0.5 * (w - 1) - 2), min(r + margin_px, 0.5 * (h - 1) - 2)
    return float(rng.uniform(mx, w - 1 - mx)), float(rng.uniform(my, h - 1 - my))


def occluder_for(rng: np.random.Generator, s: Scene, fraction: float) -> tuple[float, float, float, float]:
    """A straight strip covering ``fraction`` of the circumference (the whole cap beyond its near
    edge) at a random angle, 30-90 px wider than the cap, opaque at a random level (the mark's
    own, a middle one, or brighter than the mask)."""
    ang = float(rng.uniform(0.0, 2.0 * math.pi))
    dist = s.radius_px * math.cos(math.pi * fraction)
    width = s.radius_px - dist + float(rng.uniform(30.0, 90.0))
    level = float(rng.choice([s.mark_level, 0.5 * (s.mark_level + s.background_level), min(1.3 * s.background_level, 250.0)]))
    return ang, dist, level, width


def dust_for(rng: np.random.Generator, s: Scene, n: int) -> tuple[tuple[float, float, float], ...]:
    cx, cy = s.center_px
    out = []
    for _ in range(n):
        a = rng.uniform(0.0, 2.0 * math.pi)
        rr = s.radius_px + rng.uniform(-3.0, 3.0)
        out.append((cx + rr * math.cos(a), cy + rr * math.sin(a), float(rng.uniform(1.5, 4.0))))
    return tuple(out)


def small_scene(rng: np.random.Generator, **overrides: object) -> Scene:
    """A small, fast scene for unit tests (160 x 120 frame, radius 30 px unless overridden)."""
    base = dict(width_px=160, height_px=120, radius_px=30.0, axis_px=(90.0, 50.0))
    base.update(overrides)
    s = Scene(center_px=(0.0, 0.0), **base)  # type: ignore[arg-type]
    if "center_px" not in overrides:
        s = dataclasses.replace(s, center_px=place_full(rng, s, 8.0))
    return s
