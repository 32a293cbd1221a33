"""Robust statistics shared by the vision modules: one median, one robust scale."""

from __future__ import annotations

import numpy as np

#: The median absolute deviation times this is the SD of a normal distribution.
MAD_TO_SD = 1.4826


def median(values: np.ndarray, *, overwrite: bool = False) -> float:
    """Median by partition (several times faster than ``np.median`` on a few hundred values;
    for an even count the upper of the two middle values, which is fine for robust scales).
    Any shape; ``values`` is left as it was unless ``overwrite`` (then it is partitioned in
    place, which saves a copy of a temporary)."""
    v = values.reshape(-1) if overwrite and values.flags.c_contiguous else np.array(values, dtype=None).reshape(-1)
    k = v.size // 2
    v.partition(k)
    return float(v[k])
