"""Machine vision, pure: grey frames in, the fiducial mark's centre (with covariance) out.

Coordinates are (x = column, y = row) in image pixels with pixel centres at integers (OpenCV's
convention). Nothing here opens sockets, reads clocks, starts threads or keeps state.

- ``find_fiducial(image, config=None)`` -> ``FiducialResult`` (``found``, ``reason``, ``center_px``,
  ``radius_px``, ``covariance_px2``, ``n_edge_points``, ``rms_residual_px``, ``coverage``)
- ``fit_circle_kasa(points)``, ``fit_circle(points, method=...)`` -> ``Circle(x_px, y_px, radius_px)``
- ``VisionConfig``: the pipeline's knobs; ``TargetPoint`` and ``teach_target`` for the target.
- ``pipeline``: the paper's steps one by one (lookup table, threshold, invert, morphology, ...).
- ``result``: the result types shared by circles and crosses. docs/vision.md: how it works.
"""

from daemon.vision.config import VisionConfig
from daemon.vision.fiducial import find_fiducial
from daemon.vision.fit import METHODS, Circle, GeometricFit, fit_circle, fit_circle_geometric, fit_circle_kasa, fit_circle_robust
from daemon.vision.result import FiducialResult, Intermediates, SpokePass
from daemon.vision.target import TargetPoint, TeachResult, teach_target

__all__ = [
    "METHODS",
    "TargetPoint",
    "TeachResult",
    "teach_target",
    "Circle",
    "FiducialResult",
    "GeometricFit",
    "Intermediates",
    "SpokePass",
    "VisionConfig",
    "find_fiducial",
    "fit_circle",
    "fit_circle_geometric",
    "fit_circle_kasa",
    "fit_circle_robust",
]
