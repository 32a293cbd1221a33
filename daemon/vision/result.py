"""What a vision call returns, for circles and crosses alike, and what it computed on the way."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from daemon.vision._records import quick_init
from daemon.vision.edges import EdgeEstimates, EdgeModel, Spokes
from daemon.vision.fit import Circle
from daemon.vision.pipeline import CoarseSearch

_NAN2 = (math.nan, math.nan)
_NAN22 = ((math.nan, math.nan), (math.nan, math.nan))


@quick_init
@dataclass(frozen=True, eq=False)
class SpokePass:
    """One pass of spokes: the spokes, their edge estimates, the (n,) mask of edge points the
    pass's circle fit used, and that circle (None when the pass gave up)."""

    spokes: Spokes
    edges: EdgeEstimates | EdgeModel
    inliers: np.ndarray
    circle: Circle | None


@quick_init
@dataclass(frozen=True, eq=False)
class Intermediates:
    """Everything the pipeline computed on the way, for display (e.g. in Rerun).

    ``coarse`` holds the shrunk-frame images (decimated, background, flattened, stretched,
    thresholded/inverted, cleaned) and regions; ``coarse_circle`` is the Kåsa fit to the mark's
    outline (full-resolution px); ``passes`` the spoke passes in order, the last one final.
    """

    coarse: CoarseSearch | None
    coarse_circle: Circle | None = None
    passes: tuple[SpokePass, ...] = ()


@quick_init
@dataclass(frozen=True, eq=False)
class FiducialResult:
    """One frame's answer.

    ``found`` False means ``reason`` says why and the numbers are NaN. ``center_px`` (x, y);
    ``radius_px`` the circle's radius (for a cross: half its arm length); ``covariance_px2`` the
    2x2 covariance of the centre (px^2); ``n_edge_points`` the edge points used;
    ``rms_residual_px`` their RMS distance from the fitted shape; ``coverage`` the fraction of
    the circumference (cross: of the arms' edges) that was visible and used; ``polarity``
    "dark"/"bright"; ``contrast`` mark minus background level (grey levels); ``blur_sigma_px``
    the measured edge width.
    """

    found: bool
    reason: str = ""
    center_px: tuple[float, float] = _NAN2
    radius_px: float = math.nan
    covariance_px2: tuple[tuple[float, float], tuple[float, float]] = _NAN22
    n_edge_points: int = 0
    rms_residual_px: float = math.nan
    coverage: float = 0.0
    mark: str = "circle"
    polarity: str = ""
    contrast: float = math.nan
    blur_sigma_px: float = math.nan
    intermediates: Intermediates | None = None

    @property
    def covariance(self) -> np.ndarray:
        """``covariance_px2`` as a (2, 2) array."""
        return np.array(self.covariance_px2, dtype=float)
