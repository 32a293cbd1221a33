"""The target point: where in the image the mark's centre must end up.

Either configured in image coordinates (``TargetPoint(center_px=(x, y))``, zero uncertainty), or
taught from one or more reference images of a mark placed where it should be
(``teach_target``): the target is then the mean of the measured centres, and its covariance
the mean covariance divided by the number of images (or the scatter's, if that is larger — e.g.
when the mark vibrated between frames).

Coordinates: (x = column, y = row) px, pixel centres at integers.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from daemon.vision.config import VisionConfig
from daemon.vision.fiducial import find_fiducial


@dataclass(frozen=True)
class TargetPoint:
    """The target in image px, with its 2x2 covariance (px^2); ``n_images`` 0 when configured."""

    center_px: tuple[float, float]
    covariance_px2: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (0.0, 0.0))
    n_images: int = 0

    def __post_init__(self) -> None:
        if len(self.center_px) != 2 or not all(np.isfinite(self.center_px)):
            raise ValueError(f"center_px = {self.center_px!r}: expected two finite numbers (x, y)")


@dataclass(frozen=True)
class TeachResult:
    """``target`` when every reference image showed the mark, else None and the reason."""

    target: TargetPoint | None
    reason: str = ""


def teach_target(images: np.ndarray | Iterable[np.ndarray], config: VisionConfig | None = None) -> TeachResult:
    """Teach the target from reference image(s) (one (rows, cols) uint8 array or several).

    Every image must show the mark: one that does not makes the teaching fail with its reason,
    because a target taught from fewer images than intended is not what the operator meant.
    """
    frames = [images] if isinstance(images, np.ndarray) and images.ndim == 2 else list(images)
    if not frames:
        return TeachResult(None, "no reference images")
    centres = []
    covs = []
    for i, frame in enumerate(frames):
        result = find_fiducial(frame, config)
        if not result.found:
            return TeachResult(None, f"reference image {i}: {result.reason}")
        centres.append(result.center_px)
        covs.append(result.covariance)
    c = np.array(centres)
    n = len(c)
    cov = np.mean(covs, axis=0) / n
    if n > 2:
        scatter = np.cov(c.T) / n
        if np.trace(scatter) > np.trace(cov):
            cov = scatter
    mean = c.mean(axis=0)
    return TeachResult(
        TargetPoint(
            (float(mean[0]), float(mean[1])),
            ((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1]))),
            n,
        )
    )
