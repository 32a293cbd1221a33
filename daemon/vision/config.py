"""The knobs of the vision pipeline, in one frozen dataclass.

The defaults work, untuned, on every condition of ``bench/vision.py`` (noise, blur, low contrast,
dust, partial marks, either polarity, uneven illumination, crosses). Lengths are full-resolution
image pixels unless the name says otherwise; levels are grey levels of the 8-bit frame.
"""

from __future__ import annotations

from dataclasses import dataclass

from daemon.errors import ConfigError
from daemon.schema import check_rules, rule


@dataclass(frozen=True)
class VisionConfig:
    """How to find the fiducial mark. Ranges are checked on construction (``ConfigError``)."""

    #: the mark's shape: a drilled hole ("circle") or a "cross" of two bars.
    mark: str = rule("circle", choices=("circle", "cross"))
    #: "dark": the mark is darker than the mask (ring light); "bright": back-lit; "auto": decide per frame.
    polarity: str = rule("auto", choices=("auto", "dark", "bright"))
    #: size limits of the mark: the fitted circle's radius, or half the cross's arm length (px).
    #: They apply to the fit, not to the coarse region (which only seeds it).
    min_radius_px: float = rule(8.0, gt=0.0)
    max_radius_px: float = rule(260.0, gt=0.0)
    #: bit depth of integer frames other than uint8 (mono16 and the like), scaled to 8-bit grey
    #: levels by 255 / (2^bits - 1); 0 = the smallest depth of at least 8 bits that holds the
    #: frame's largest value.
    bit_depth: int = rule(0, min=0, max=32)
    #: the coarse search (lookup table, threshold, morphology, components) runs on the frame
    #: shrunk by this factor: fast, and averaging lowers the noise.
    decimation: int = rule(4, min=1, max=16)
    #: radius of the binary opening/closing on the shrunk frame (shrunk px; 0 = none).
    morphology_radius_px: int = rule(1, min=0, max=8)
    #: a region must differ from the background by this much to be a mark (grey levels).
    min_contrast: float = rule(8.0, gt=0.0)
    #: and by this many noise SDs (the noise is measured on the frame itself).
    min_contrast_sd: float = rule(6.0, gt=0.0)
    #: a second region at least this fraction of the largest one's area means "two marks".
    second_mark_area_fraction: float = rule(0.2, gt=0.0, max=1.0)
    #: arc length between neighbouring spokes at the edge (px); sets the number of spokes.
    spoke_spacing_px: float = rule(1.25, gt=0.0, max=20.0)
    min_spokes: int = rule(64, min=8, max=4096)
    max_spokes: int = rule(1100, min=8, max=8192)
    #: sample step along a spoke (px).
    spoke_step_px: float = rule(1.0, gt=0.0, max=4.0)
    #: half-width of the sub-pixel edge window: ``edge_window_px + edge_window_sigmas * blur``.
    edge_window_px: float = rule(14.0, min=0.0, max=40.0)
    edge_window_sigmas: float = rule(5.0, min=1.0, max=10.0)
    #: spoke passes with model fits, each from the previous pass's circle; all but the last
    #: use a quarter of the spokes (they only have to predict the edges for the last).
    refinements: int = rule(1, min=1, max=5)
    #: an edge point further than this many robust SDs from the circle is an outlier.
    outlier_sd: float = rule(3.5, gt=1.0)
    #: give up when more than this fraction of the seen edge points are outliers.
    max_outlier_fraction: float = rule(0.45, gt=0.0, max=1.0)
    #: give up when less than this fraction of the circumference is inside the frame.
    min_coverage: float = rule(0.5, gt=0.0, max=1.0)
    #: give up when the inliers' RMS distance from the circle exceeds this (px).
    max_rms_residual_px: float = rule(0.5, gt=0.0)
    #: give up when fewer inlier edge points than this remain.
    min_edge_points: int = rule(24, min=3)

    def __post_init__(self) -> None:
        # a config built in code fails as loudly as one loaded from TOML
        check_rules(self, "vision")
        if self.max_radius_px <= self.min_radius_px:
            raise ConfigError(
                f"vision.max_radius_px = {self.max_radius_px!r}: expected above min_radius_px = {self.min_radius_px!r}"
            )
        if self.max_spokes < self.min_spokes:
            raise ConfigError(
                f"vision.max_spokes = {self.max_spokes!r}: expected at least min_spokes = {self.min_spokes!r}"
            )
