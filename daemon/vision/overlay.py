"""What a viewer draws of a vision result: the edge points, which were inliers, the coarse binary.

Display only (the recorder calls it for frames whose image is recorded); the centre and its
covariance are in ``FiducialResult`` itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from daemon.vision.result import FiducialResult


@dataclass(frozen=True, eq=False)
class Overlay:
    """``edge_points_px`` (N, 2) px and ``edge_inliers`` (N,) bool, or None; ``binary``: the coarse
    search's (shrunk) binary image, or None; ``binary_factor``: its shrink factor (1 = full size)."""

    edge_points_px: np.ndarray | None
    edge_inliers: np.ndarray | None
    binary: np.ndarray | None
    binary_factor: int


def display_overlay(v: FiducialResult) -> Overlay:
    """The overlay of ``v`` (empty when it was found without ``keep_intermediates``)."""
    inter = v.intermediates
    if inter is None:
        return Overlay(None, None, None, 1)
    coarse = inter.coarse
    binary = None if coarse is None else coarse.cleaned if coarse.cleaned is not None else coarse.binary
    points = inliers = None
    if inter.passes:
        last = inter.passes[-1]
        radius = np.asarray(last.edges.radius_px, dtype=float)
        cos, sin = last.spokes.cos_sin()
        cx, cy = last.spokes.center_px
        points = np.stack([cx + radius * cos, cy + radius * sin], axis=1)
        inliers = np.asarray(last.inliers, dtype=bool)
        keep = np.isfinite(points).all(axis=1)
        points, inliers = points[keep], inliers[keep]
    return Overlay(points, inliers, binary, 1 if coarse is None else int(coarse.factor))
