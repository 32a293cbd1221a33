"""Robust statistics shared by the vision modules: one median, one robust scale."""

from __future__ import annotations

import numpy as np

#: The median absolute deviation times this is the SD of a normal distribution.
MAD_TO_SD = 1.4826


def median(values: np.ndarray) -> float:
    """Median by partition (several times faster than ``np.median`` on a few hundred values;
    for an even count the upper of the two middle values, which is fine for robust scales).
    Any shape; ``values`` is not modified."""
    v = np.ravel(values)
    k = v.size // 2
    return float(np.partition(v, k)[k])
