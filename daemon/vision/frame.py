"""Any frame in, a grey frame the pipeline can use out (or the reason it cannot be used).

The pipeline works in grey levels of an 8-bit frame (``min_contrast`` and the like are in those
units), so other frames are brought to that scale, as float32 to keep their precision:

- uint8 (rows, cols): as it is (no copy);
- other integers (mono16 and the like): times 255 / (2^bits - 1), ``bits`` the configured
  ``bit_depth``, or when that is 0 the smallest depth of at least 8 bits that holds the frame's
  largest value (a 12-bit camera in uint16 gives 12);
- bool: 0 and 255;
- float: values within [0, 1] are taken as a fraction of full scale (times 255), within
  [0, 255] as grey levels, larger ones as codes of ``bit_depth`` bits (when 0: the frame's
  maximum is full scale); NaN and infinite pixels
  are replaced by the median of the finite ones (their spokes then show no edge and are left
  out); a frame with no finite pixel is refused;
- (rows, cols, 1) is squeezed; (rows, cols, 3) and (rows, cols, 4) are taken as BGR(A), the
  OpenCV order, and converted to grey with its luma weights;
- anything else (other shapes, complex or object arrays, frames too small for the coarse
  search) is refused with a reason.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from daemon.vision import _kernels

#: the smallest frame side the coarse search can work with, in shrunk pixels
_MIN_SHRUNK_PX = 4


def as_grey(image: object, bit_depth: int = 0, decimation: int = 4) -> tuple[np.ndarray | None, str]:
    """``(grey, "")`` with grey a (rows, cols) uint8 or float32 array in 8-bit grey levels, or
    ``(None, reason)``. ``bit_depth`` 0 = from the frame (see the module docstring)."""
    try:
        img = np.asarray(image)
    except Exception as exc:  # noqa: BLE001 - whatever the caller passed, say why not
        return None, f"image: not an array ({type(exc).__name__}: {exc})"
    if img.dtype == np.uint8 and img.ndim == 2 and min(img.shape) >= _MIN_SHRUNK_PX * decimation:
        return img, ""
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        return None, f"image: expected a (rows, cols) grey or (rows, cols, 3) colour frame, got shape {img.shape}"
    kind = img.dtype.kind
    if kind not in "biuf":
        return None, f"image: expected numbers, got dtype {img.dtype}"
    side = _MIN_SHRUNK_PX * decimation
    if img.size == 0 or min(img.shape[:2]) < side:
        return None, f"image: shape {img.shape} is too small (at least {side} px a side)"
    if kind == "b":
        grey = img.astype(np.float32) * np.float32(255.0)
    elif kind == "f":
        f = img.astype(np.float64)
        finite = np.isfinite(f)
        if not finite.all():
            if not finite.any():
                return None, "image: no finite pixel"
            f = np.where(finite, f, np.median(f[finite]))
        top, low = float(f.max()), float(f.min())
        if top <= 1.0 and low >= 0.0:
            f = f * 255.0
        elif top > 255.0:
            # codes of an unknown depth: the configured one, else the frame's own maximum
            f = f * (255.0 / (2.0**bit_depth - 1.0) if bit_depth > 0 else 255.0 / top)
        grey = np.clip(f, -1e30, 1e30).astype(np.float32)
    else:
        if (_kernels.ENABLED and img.ndim == 2 and img.dtype in (np.uint16, np.int16, np.int32, np.uint32)
                and img.flags.c_contiguous):
            top = _kernels.int_max(img)
            return _kernels.scale_to_f32(img, np.float32(_scale(top, bit_depth))), ""
        top = float(img.max())
        grey = img.astype(np.float32)
        if img.dtype != np.uint8:
            grey *= np.float32(_scale(top, bit_depth))
    if grey.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if grey.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        grey = cv2.cvtColor(np.ascontiguousarray(grey), code)
    return np.ascontiguousarray(grey, dtype=np.float32), ""


def _scale(top: float, bit_depth: int) -> float:
    """255 / full scale for integer codes up to ``top``."""
    bits = bit_depth if bit_depth > 0 else max(8, int(math.ceil(math.log2(max(top, 1.0) + 1.0))))
    return 255.0 / (2.0**bits - 1.0)
