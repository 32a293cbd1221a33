"""The paper's image-processing steps (Section 5), each usable on its own, and the coarse search.

Section 5 of Kuo et al.: capture -> lookup-table contrast stretch -> threshold -> invert ->
binary morphology -> spoke edge detection -> best-fit circle. The first five steps live here
and find the mark *coarsely* (to about a pixel); spokes and fits (``edges.py``, ``fit.py``) then
refine it to a hundredth of a pixel on the full-resolution frame.

Two steps are added in front of the paper's, because a global threshold fails on a real ring
light with low contrast: the frame is shrunk (``decimate``, which also averages the noise down)
and its smooth illumination is measured and subtracted (``estimate_background``, ``flatten``).

Conventions: images are (rows, cols) arrays; binary images are uint8 0/1; pixel coordinates
are (x = column, y = row) with pixel centres at integers. A pixel (i, j) of a frame shrunk by
``factor`` covers full-resolution pixels [factor*j, factor*j + factor) and its centre sits at
x = factor * (j + 0.5) - 0.5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from daemon.vision import _kernels
from daemon.vision._linalg import solve_spd
from daemon.vision._records import quick_init
from daemon.vision.config import VisionConfig
from daemon.vision.robust import MAD_TO_SD, median

# Offset and scale of the flattened frame's 8-bit encoding: 128 + (frame - background) / 2,
# so that both polarities and the full 8-bit contrast fit.
FLAT_OFFSET = 128.0
FLAT_SCALE = 0.5

# Background pixels: residual within this many robust SDs of the illumination surface...
_BACKGROUND_SD = 3.0
# ...and the SD never counts as less than this (grey levels): a noise-free frame has an SD of
# zero, which would make every block that a first, mark-pulled fit misses an "outlier".
_MIN_SD = 1.0

_LEVELS = np.arange(256, dtype=np.float64)
_LEVELS.setflags(write=False)


def decimate(image: np.ndarray, factor: int) -> np.ndarray:
    """Shrink a frame by an integer ``factor``: for a power of two each output pixel is the mean
    of its factor x factor block (repeated halvings, each an exact 2 x 2 mean, the cheapest
    way OpenCV has to average a block); otherwise it is the bilinear value at the block's
    centre (the mean of the 2 x 2 pixels there). Either way the value belongs to the block's
    centre. Rows and columns beyond the last whole block are dropped.

    Returns float32 (rows // factor, cols // factor).
    """
    return _shrink(image, factor).astype(np.float32)


def _shrink(image: np.ndarray, factor: int) -> np.ndarray:
    """``decimate`` in the image's own dtype (for uint8: each halving rounded to an integer)."""
    if factor == 1:
        return image
    h, w = image.shape[0] // factor, image.shape[1] // factor
    small = image[: h * factor, : w * factor]
    if factor & (factor - 1) == 0:
        while small.shape[0] > h:
            small = cv2.resize(small, (small.shape[1] // 2, small.shape[0] // 2), interpolation=cv2.INTER_LINEAR)
    else:
        small = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    return small


def noise_sd(image: np.ndarray) -> float:
    """Robust SD of an image's pixel noise (grey levels) from differences of horizontal
    neighbours on every third row: 1.4826 * median |difference| / sqrt(2) (robust to the few
    edges). For uint8 the median comes from a histogram (one pass, no sort)."""
    if _kernels.ENABLED and image.ndim == 2 and image.flags.c_contiguous and image.shape[1] >= 2:
        if image.dtype == np.uint8:
            return MAD_TO_SD * _kernels.noise_u8(image) / math.sqrt(2.0)
        if image.dtype == np.float32:
            return MAD_TO_SD * _kernels.noise_float(image) / math.sqrt(2.0)
    rows = image[::3]
    if image.dtype == np.uint8:
        diff = cv2.absdiff(rows[:, 1:], rows[:, :-1])
        counts = np.cumsum(cv2.calcHist([diff], [0], None, [256], [0, 256]).reshape(-1))
        # the k-th smallest value (k = size // 2) is the first level whose count exceeds k
        med = float(np.searchsorted(counts, diff.size // 2, side="right"))
    else:
        med = median(np.abs(rows[:, 1:] - rows[:, :-1]))
    return MAD_TO_SD * med / math.sqrt(2.0)


def small_to_full_px(xy_small: np.ndarray, factor: int) -> np.ndarray:
    """Pixel coordinates on a frame shrunk by ``factor`` -> full-resolution coordinates."""
    return (np.asarray(xy_small, dtype=np.float64) + 0.5) * factor - 0.5


@quick_init
@dataclass(frozen=True, eq=False)
class Background:
    """The smooth illumination under the mark: a quadratic surface fitted robustly.

    ``surface`` has the shape of the image it was fitted to (grey levels); ``noise_sd`` is the
    robust SD of the pixels around it (grey levels); ``coefficients`` multiply
    (1, u, v, u^2, u v, v^2) with u, v the coordinates scaled to [-1, 1].
    """

    surface: np.ndarray
    noise_sd: float
    coefficients: np.ndarray


@lru_cache(maxsize=16)
def _quadratic_basis(hc: int, wc: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For a (h, w) image cropped to hc x wc whole blocks: the quadratic surface's basis
    (1, u, v, u^2, u v, v^2) at the blocks' centres, as (hc * wc, 6) and transposed (6, hc * wc),
    and the image's own rows [1, v, v^2] (h, 3) and columns [1, u, u^2] (3, w) (float32), with
    u, v on the same scale (about [-1, 1]). Read-only; depends only on the sizes."""
    ch, cw = h // hc, w // wc
    # block centres, in the coordinates of the whole image
    u = ((np.arange(wc) * cw + 0.5 * cw) / w - 0.5)[None, :] * 2.0
    v = ((np.arange(hc) * ch + 0.5 * ch) / h - 0.5)[:, None] * 2.0
    ones = np.ones((hc, wc))
    basis = np.stack([ones, u * ones, v * ones, u * u * ones, u * v, v * v * ones], axis=2).reshape(-1, 6)
    basis_t = np.ascontiguousarray(basis.T)
    u_px = ((np.arange(w) + 0.5) / w - 0.5) * 2.0
    v_px = ((np.arange(h) + 0.5) / h - 0.5) * 2.0
    rows = np.stack([np.ones(h), v_px, v_px * v_px], axis=1).astype(np.float32)
    cols = np.stack([np.ones(w), u_px, u_px * u_px], axis=0).astype(np.float32)
    out = (basis, basis_t, rows, cols)
    for a in out:
        a.setflags(write=False)
    return out


@lru_cache(maxsize=16)
def _ring_mask(hc: int, wc: int) -> np.ndarray | None:
    """(hc * wc,) mask of the blocks within two blocks of the frame's border, None when the
    frame is too small for a ring to leave an interior. Read-only."""
    if hc < 6 or wc < 6:
        return None
    m = np.zeros((hc, wc), bool)
    m[:2], m[-2:], m[:, :2], m[:, -2:] = True, True, True, True
    m = m.reshape(-1)
    m.setflags(write=False)
    return m


def estimate_background(
    image: np.ndarray, iterations: int = 3, cell_px: int = 6, *, noise_sd_grey: float | None = None
) -> Background:
    """Fit a quadratic illumination surface to an image, ignoring the mark as outliers.

    The fit runs on ``cell_px`` x ``cell_px`` block means (six coefficients need few points;
    the rows and columns beyond the last whole block are left out of the fit), first on the
    frame's outer ring of blocks but the brightest and darkest tenth of them (a large mark may
    cover half the frame but little of its border); each iteration refits to the blocks within 3
    robust SDs of the previous surface, so the mark (a minority of the blocks, far from the
    surface) stops pulling it. The surface is evaluated at every pixel. The noise SD is
    measured on the image itself, from differences of horizontal neighbours (robust to the
    few edges; ``noise_sd``), unless the caller knows it (``noise_sd_grey``). Image (rows, cols).
    """
    img = np.asarray(image, dtype=np.float32)
    h, w = img.shape
    hc, wc = max(h // cell_px, 1), max(w // cell_px, 1)
    ch, cw = h // hc, w // wc
    # whole blocks only: OpenCV's area resize is several times faster at an integer ratio
    cells = cv2.resize(img[: hc * ch, : wc * cw], (wc, hc), interpolation=cv2.INTER_AREA)
    basis, basis_t, rows_basis, cols_basis = _quadratic_basis(hc, wc, h, w)
    values = cells.reshape(-1).astype(np.float64)
    ring = _ring_mask(hc, wc)
    coef = None
    if _kernels.ENABLED:
        got, ok = _kernels.background_fit(values, basis, ring if ring is not None else _NO_RING, ring is not None,
                                          int(iterations), _BACKGROUND_SD, _MIN_SD)
        coef = got if ok else None  # else the numpy path, which says what went wrong
    if coef is None:
        coef = _background_coefficients(values, basis, basis_t, ring, iterations)
    # c0 + c1 u + c2 v + c3 u^2 + c4 u v + c5 v^2 = [1, v, v^2] M [1, u, u^2]^T,
    # M = [[c0, c1, c3], [c2, c4, 0], [c5, 0, 0]] in float32
    m = np.zeros(9, np.float32)
    m[_SURFACE_SLOTS] = coef
    surface = rows_basis @ (m.reshape(3, 3) @ cols_basis)
    sd = noise_sd(img) if noise_sd_grey is None else float(noise_sd_grey)
    return Background(surface=surface, noise_sd=sd, coefficients=coef)


# where c0..c5 go in the row-major 3 x 3 matrix M of ``estimate_background``
_SURFACE_SLOTS = np.array([0, 1, 3, 2, 4, 6])
_SURFACE_SLOTS.setflags(write=False)

_NO_RING = np.zeros(1, bool)
_NO_RING.setflags(write=False)


def _background_coefficients(values: np.ndarray, basis: np.ndarray, basis_t: np.ndarray, ring: np.ndarray | None,
                             iterations: int) -> np.ndarray:
    """``estimate_background``'s robust fit of the quadratic to the block means ``values``."""
    # start on the frame's outer ring of blocks (a mark may cover half the frame, but hardly
    # any of its border), without the most extreme tenth of them on either side
    start = values[ring] if ring is not None else values
    k_lo, k_hi = start.size // 10, start.size - 1 - start.size // 10
    lo, hi = np.partition(start, [k_lo, k_hi])[[k_lo, k_hi]]
    keep = (values >= lo) & (values <= hi)
    if ring is not None:
        # and near the ring's median level: a mark covering a quarter of the ring is far from it
        mid = median(start)
        keep &= ring & (np.abs(values - mid) <= 3.0 * max(MAD_TO_SD * median(np.abs(start - mid)), _MIN_SD))
    coef = np.zeros(6)
    # the basis with the values as a 7th column: one product gives the normal equations
    basis_values = np.empty((values.size, 7))
    basis_values[:, :6] = basis
    basis_values[:, 6] = values
    for it in range(iterations):
        normal = (basis_t * keep) @ basis_values  # the kept blocks only: (6, 7)
        normal.reshape(-1)[0:42:8] += 1e-9  # a tiny ridge on the diagonal
        ok, sol = cv2.solve(normal[:, :6], normal[:, 6:], flags=cv2.DECOMP_CHOLESKY)
        coef = sol[:, 0] if ok else solve_spd(normal[:, :6].copy(), normal[:, 6].copy())
        if it == iterations - 1:
            break  # the last fit's own outliers would only feed a next one
        res = values - basis @ coef
        dev = np.abs(res - median(res[keep]))
        sd = MAD_TO_SD * median(dev[keep])
        keep = dev <= _BACKGROUND_SD * max(sd, _MIN_SD)
        if np.count_nonzero(keep) < 6:
            break
    return coef


def flatten(image: np.ndarray, background: Background) -> np.ndarray:
    """The frame with its illumination removed, encoded in 8 bits: 128 + (image - surface) / 2
    (rounded, saturated)."""
    img = np.asarray(image, dtype=np.float32)
    return cv2.addWeighted(img, FLAT_SCALE, background.surface, -FLAT_SCALE, FLAT_OFFSET, dtype=cv2.CV_8U)


def stretch_contrast(image: np.ndarray, low: float, high: float) -> np.ndarray:
    """Paper step 2, the lookup table: map grey level ``low`` -> 0 and ``high`` -> 255, linearly.

    Levels outside [low, high] saturate. ``high`` may be below ``low`` (an inverting table).
    Image uint8 (rows, cols); returns uint8 of the same shape.
    """
    if image.dtype != np.uint8:
        raise ValueError(f"image: expected uint8, got {image.dtype}")
    if low == high:
        raise ValueError(f"low = high = {low!r}: expected two different levels")
    return cv2.LUT(image, _stretch_lut(float(low), float(high)))


@lru_cache(maxsize=64)
def _stretch_lut(low: float, high: float) -> np.ndarray:
    lut = np.clip(np.rint((_LEVELS - low) * (255.0 / (high - low))), 0, 255).astype(np.uint8)
    lut.setflags(write=False)
    return lut


def _first_object_code(low: float, high: float) -> int:
    """For low < high: the lowest 8-bit code that ``stretch_contrast(., low, high)`` maps above
    127 (so ``threshold`` makes it object), 256 if none: codes from it up are object. Found
    with the table's own arithmetic, so it agrees with the table exactly."""
    scale = 255.0 / (high - low)
    v = min(max(math.floor(low + 0.5 * (high - low)) - 2, 0), 256)
    while v < 256 and round((v - low) * scale) < 128:  # round: half to even, as np.rint
        v += 1
    return v


def threshold(image: np.ndarray, level: float = 127.5) -> np.ndarray:
    """Paper step 3: pixels above ``level`` -> 1 (object), the others -> 0. Returns uint8 0/1."""
    img = np.asarray(image)
    if img.dtype == np.uint8 and img.ndim == 2 and math.isfinite(level):
        # integer levels: v > level exactly when v > floor(level)
        t = float(min(max(math.floor(level), -1), 255))
        return cv2.threshold(img, t, 1, cv2.THRESH_BINARY)[1] if t >= 0 else np.ones_like(img)
    return (img > level).astype(np.uint8)


def invert(binary: np.ndarray) -> np.ndarray:
    """Paper step 4: swap object and background of a 0/1 image."""
    return np.subtract(1, np.asarray(binary, dtype=np.uint8), dtype=np.uint8)


def morphology(binary: np.ndarray, radius_px: int = 1) -> np.ndarray:
    """Paper step 5: opening (removes specks, small protrusions) then closing (fills small holes).

    ``radius_px`` is the radius of the elliptical structuring element; 0 returns a copy.
    """
    if radius_px <= 0:
        return np.array(binary, dtype=np.uint8)
    k = _ellipse(radius_px)
    # opening = erosion then dilation, closing = dilation then erosion (what cv2.morphologyEx
    # runs, with the same default borders), the later steps in place: fewer calls and copies
    out = cv2.erode(binary, k)
    cv2.dilate(out, k, dst=out)
    closed = cv2.dilate(out, k)
    return cv2.erode(closed, k, dst=closed)


@lru_cache(maxsize=8)
def _ellipse(radius_px: int) -> np.ndarray:
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))
    k.setflags(write=False)
    return k


@quick_init
@dataclass(frozen=True, eq=False)
class Region:
    """A connected object region of a binary image (coordinates in that image's pixels).

    ``outline_px`` (N, 2) are its outer boundary pixels (x, y), in order.
    """

    area_px: float
    centroid_px: tuple[float, float]  # (x, y)
    bbox: tuple[int, int, int, int]  # x, y, width, height
    touches_border: bool
    outline_px: np.ndarray


def find_regions(binary: np.ndarray, min_area_px: float) -> list[Region]:
    """Object regions (8-connected outer boundaries) of a 0/1 image with at least ``min_area_px``
    pixels, largest first. The area is the outline polygon's plus half its perimeter (the
    polygon runs through boundary pixel centres), close to the pixel count."""
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    h, w = binary.shape
    regions = []
    for c in contours:
        if len(c) < 3:
            continue
        area = cv2.contourArea(c) + 0.5 * cv2.arcLength(c, True) + 1.0
        if area < min_area_px:
            continue
        pts = c.reshape(-1, 2)
        x, y, bw, bh = cv2.boundingRect(c)
        mom = cv2.moments(c)
        if mom["m00"] > 0:
            centroid = (mom["m10"] / mom["m00"], mom["m01"] / mom["m00"])
        else:
            centroid = (float(pts[:, 0].mean()), float(pts[:, 1].mean()))
        border = x == 0 or y == 0 or x + bw == w or y + bh == h
        regions.append(Region(float(area), centroid, (x, y, bw, bh), border, pts.astype(np.float64)))
    regions.sort(key=lambda r: -r.area_px)
    return regions


def region_outline(region: Region, shape: tuple[int, int]) -> np.ndarray:
    """A region's outline pixels (x, y) without those on the border of an image of ``shape``
    (rows, cols): there the frame, not the mark, cut the region. (N, 2) float64."""
    h, w = shape
    pts = region.outline_px
    # outline pixels have integer coordinates: 0 < x < w - 1 is 1 <= x <= w - 2
    inside = cv2.inRange(pts.reshape(-1, 1, 2), (1.0, 1.0), (w - 2.0, h - 2.0))
    return pts[inside.reshape(-1) != 0]


@quick_init
@dataclass(frozen=True, eq=False)
class CoarseSearch:
    """The coarse search's outcome and intermediates (shrunk-frame images, for display).

    ``region`` is the mark's region on the shrunk frame (None when not found, then ``reason``
    says why; when several regions stand out ``regions`` holds them and ``contrast`` is set). ``polarity`` is "dark" or "bright"; ``contrast`` the mark's level minus the
    background's (grey levels, signed); ``noise_sd`` the background's robust SD on the shrunk
    frame (grey levels).
    """

    factor: int
    decimated: np.ndarray
    background: Background
    flattened: np.ndarray
    stretched: np.ndarray | None
    binary: np.ndarray | None  # after threshold (and inversion, for a dark mark)
    cleaned: np.ndarray | None  # after morphology
    regions: tuple[Region, ...]
    region: Region | None
    polarity: str
    contrast: float
    noise_sd: float
    reason: str


def coarse_search(
    image: np.ndarray,
    *,
    factor: int,
    polarity: str,
    min_contrast: float,
    min_contrast_sd: float,
    min_area_px: int,
    morphology_radius_px: int,
    second_area_fraction: float,
    intermediates: bool = True,
) -> CoarseSearch:
    """Steps 1-5 on the shrunk frame: find the one region that is the mark.

    ``min_area_px`` is in shrunk pixels. ``polarity`` is "dark", "bright" or "auto" (the sign
    of the deviations from the background with the larger energy beyond the noise). Without
    ``intermediates`` the stretched and thresholded images are not kept (None): steps 2-4
    then run as one threshold with the same outcome.
    """
    small_u8 = _shrink(image, factor)
    small = small_u8.astype(np.float32)  # = decimate(image, factor)
    bg = estimate_background(small, iterations=2, noise_sd_grey=noise_sd(small_u8))
    # what counts as "standing out": above the noise and above the configured floor
    level = max(min_contrast * 0.5, min_contrast_sd * bg.noise_sd)

    if _kernels.ENABLED and small.flags.c_contiguous and bg.surface.flags.c_contiguous:
        code, count, k90_value, flat = _kernels.standing_out(
            small, bg.surface, float(level), -1 if polarity == "auto" else (0 if polarity == "dark" else 1))
        polarity = "dark" if code == 0 else "bright"
        standing_count, standing_k90 = int(count), float(k90_value)
    else:
        polarity, standing_count, standing_k90 = _standing_out(small, bg.surface, level, polarity)
        flat = flatten(small, bg)
    sign = -1.0 if polarity == "dark" else 1.0

    def miss(reason: str, contrast: float = 0.0, **kw: object) -> CoarseSearch:
        base = {"stretched": None, "binary": None, "cleaned": None, "regions": (), "region": None}
        base.update(kw)
        return CoarseSearch(factor, small, bg, flat, polarity=polarity, contrast=contrast,
                            noise_sd=bg.noise_sd, reason=reason, **base)  # type: ignore[arg-type]

    if standing_count < min_area_px:
        return miss(f"no mark: no {polarity} region stands out from the background by {level:.1f} grey levels")
    # the mark's level: a high percentile of the deviations, i.e. its interior, not its blurred rim
    contrast = level + standing_k90
    if contrast < min_contrast:
        return miss(f"no mark: contrast {contrast:.1f} below min_contrast {min_contrast:.1f} grey levels")
    bg_code = FLAT_OFFSET
    mark_code = FLAT_OFFSET + sign * contrast * FLAT_SCALE
    low, high = (mark_code, bg_code) if polarity == "dark" else (bg_code, mark_code)
    if intermediates:
        stretched = stretch_contrast(flat, low, high)
        binary = threshold(stretched)
        if polarity == "dark":
            binary = invert(binary)  # the paper's dark hole becomes the object
        cleaned = morphology(binary, morphology_radius_px)
    else:
        stretched = binary = None
        first = _first_object_code(float(low), float(high))
        kind = cv2.THRESH_BINARY_INV if polarity == "dark" else cv2.THRESH_BINARY
        objects = cv2.threshold(flat, first - 1, 1, kind)[1] if first > 0 else None
        if objects is None:  # every code is object (dark: background)
            objects = np.full_like(flat, 0 if polarity == "dark" else 1)
        cleaned = morphology(objects, morphology_radius_px)
    regions = find_regions(cleaned, min_area_px)
    kw = {"stretched": stretched, "binary": binary, "cleaned": cleaned, "regions": tuple(regions)}
    if not regions:
        return miss(f"no mark: no region of at least {min_area_px} px after morphology", **kw)
    big = [r for r in regions if r.area_px >= second_area_fraction * regions[0].area_px]
    if len(big) > 1:
        # the levels are known: a caller that can tell the mark by its shape may pick one
        return miss(f"{len(big)} mark-like regions in the frame; expected one", sign * contrast, **kw)
    return CoarseSearch(factor, small, bg, flat, stretched, binary, cleaned, tuple(regions),
                        regions[0], polarity, sign * contrast, bg.noise_sd, "")


def _standing_out(small: np.ndarray, surface: np.ndarray, level: float, polarity: str) -> tuple[str, int, float]:
    """``coarse_search``'s pixels standing out beyond ``level`` on the mark's side: the polarity
    ("dark", "bright"; for "auto" the side whose deviations beyond the level carry more energy:
    the mark's deep ones outweigh the many shallow ones where the quadratic misses the
    illumination), their count, and the 90th percentile of their excess (0 when none)."""

    def excess(side: float) -> np.ndarray:
        """max(side * (small - surface) - level, 0): how far each pixel stands out on one side."""
        e = cv2.addWeighted(small, side, surface, -side, -level)
        return cv2.threshold(e, 0.0, 0.0, cv2.THRESH_TOZERO)[1]

    if polarity == "auto":
        dark_excess, bright_excess = excess(-1.0), excess(1.0)
        dark = cv2.norm(dark_excess, cv2.NORM_L2SQR) >= cv2.norm(bright_excess, cv2.NORM_L2SQR)
        polarity = "dark" if dark else "bright"
        beyond = dark_excess if dark else bright_excess
    else:
        beyond = excess(-1.0 if polarity == "dark" else 1.0)
    standing = beyond[beyond > 0.0]  # the deviations beyond the level, minus the level
    if standing.size == 0:
        return polarity, 0, 0.0
    k90 = int(0.9 * (standing.size - 1))
    standing.partition(k90)  # a copy of the pixels: partitioned in place
    return polarity, int(standing.size), float(standing[k90])


def run_coarse_search(image: np.ndarray, config: VisionConfig, intermediates: bool = True) -> CoarseSearch:
    """``coarse_search`` with the thresholds of ``config`` (sizes converted to shrunk pixels);
    ``intermediates`` as there."""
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
        intermediates=intermediates,
    )


def relative_step(coarse: CoarseSearch) -> float:
    """Background level / mark level - 1 at the mark, from the coarse search's levels (0 when
    the mark's level is not positive)."""
    assert coarse.region is not None
    surface = coarse.background.surface
    h, w = surface.shape
    cx, cy = coarse.region.centroid_px
    background = float(surface[min(max(round(cy), 0), h - 1), min(max(round(cx), 0), w - 1)])
    mark = background + coarse.contrast
    if mark <= 1.0:
        return 0.0
    return background / mark - 1.0
