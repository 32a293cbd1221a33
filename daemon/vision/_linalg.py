"""Small dense solves without numpy's per-call overhead (a few microseconds each add up)."""

from __future__ import annotations

import cv2
import numpy as np


def solve_spd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve ``a x = b`` for a symmetric positive definite ``a`` (k, k) float64 by Cholesky;
    ``b`` (k,) or (k, m). Falls back to ``np.linalg.solve`` (which raises ``LinAlgError`` when
    ``a`` is singular) when ``a`` is not positive definite."""
    b2 = b if b.ndim == 2 else b[:, None]
    ok, x = cv2.solve(a, np.ascontiguousarray(b2, dtype=np.float64), flags=cv2.DECOMP_CHOLESKY)
    if not ok:
        return np.linalg.solve(a, b)
    return x if b.ndim == 2 else x[:, 0]


def inv_spd(a: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite ``a`` (k, k) float64 (``np.linalg.inv`` when
    Cholesky fails)."""
    ok, x = cv2.invert(a, flags=cv2.DECOMP_CHOLESKY)
    if not ok:
        return np.linalg.inv(a)
    return x
