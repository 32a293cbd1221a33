"""The alignment algorithm (Section 4, Fig. 15) and the characteristic-matrix search, as steppers.

Alignment, per iteration:

    measure the mark (vision)            → centre c (px), averaged over k frames at standstill
    image offset     B = target_px − c   (px)
    stage move       Z = stage_from_image · B                     (µm; the paper's A⁻¹B)
    position         drive the stage by Z with a positioning loop (encoder or fused estimate)
    re-measure       … until |Z| ≤ tolerance on both axes, as measured by vision

It stops with a clear result after a bounded number of iterations or pulses, when the mark is
lost, or on a travel limit. "Done" is decided on the *camera*, never on the raw encoder: a
20 nm scale cannot certify ±20 nm by itself.

The stage-frame target of each positioning is ``offset + stage_from_image · target_px`` where
``offset`` is the running mean, over this alignment's measurements, of ``encoder_um −
stage_from_image · c``. Anchoring on one reading would put its ±10 nm quantisation error into
every target; the mean over readings taken at different positions shrinks it, and the error
the loop stops on (``stage_from_image · (target_px − c)``) does not depend on it at all. The
same frame places the camera-derived positions given to a fusing positioner.

The characteristic-matrix search (:class:`IdentificationStepper`) uses the same parts: visit a
pattern of stage moves around the start (default ±X, ±Y, diagonals at several sizes), measure
encoder and mark at each point, and identify A by least squares. The points are taken relative
to their centroid, which is least squares with an unknown offset: no single reference reading's
error is shared by every move.

Both are pure steppers: ``next(counts, mark)`` takes the newest encoder counts and the newest
vision result (or None) and answers with a pulse, an :class:`AwaitFrame` (take another frame,
do not pulse) or the final result. ``daemon.procedures`` gives them the daemon's procedure
shape and runs them in lock-step (``run_procedure``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from daemon import paper
from daemon.control.characteristic import (
    CharacteristicMatrix,
    IdentificationLimits,
    default_move_pattern,
    identify_characteristic_matrix,
)
from daemon.control.policy import PaperController, StopRule
from daemon.control.positioning import Positioner, PositioningResult, PulseCommand, VisionMeasurement
from daemon.control.rules import RuleTable
from daemon.control.steps import StepModel
from daemon.errors import CalibrationError, ConfigError

__all__ = [
    "AlignmentConfig",
    "AlignmentIteration",
    "AlignmentResult",
    "AlignmentStepper",
    "AwaitFrame",
    "IdentificationResult",
    "IdentificationStepper",
    "MarkMeasurement",
    "PositionerFactory",
    "paper_positioner_factory",
    "Locate",
]


class MarkResult(Protocol):
    """What the steppers read from a vision result (``daemon.vision.find_fiducial``)."""

    found: bool
    reason: str
    center_px: tuple[float, float]
    covariance_px2: Any  # (2, 2) px², or None when the detector gives none


#: (target_um (x, y) in the scale's frame, max_pulses) -> a fresh Positioner
PositionerFactory = Callable[[tuple[float, float], int], Positioner]


@dataclass(frozen=True)
class AwaitFrame:
    """Take a new camera frame and call again, without pulsing (the stage stands still)."""

    reason: str


@dataclass(frozen=True)
class MarkMeasurement:
    """The mark measured at one standstill: centre averaged over ``frames`` frames.

    Attributes:
        counts: encoder counts (x, y) during the measurement.
        center_px: mean mark centre (x, y), px.
        covariance_px2: covariance of that mean, px² (2×2 nested tuples).
        frames: frames averaged.
    """

    counts: tuple[int, int]
    center_px: tuple[float, float]
    covariance_px2: tuple[tuple[float, float], tuple[float, float]]
    frames: int


def paper_positioner_factory(
    tolerance_um: float = paper.TOLERANCE_UM,
    *,
    stop_on: str = "encoder",
    models: Sequence[StepModel] | None = None,
    um_per_count: float = paper.ENCODER_UM_PER_COUNT,
    **positioner_options: Any,
) -> PositionerFactory:
    """Positioners with the paper's Table 2 controller on both axes (Fig. 9).

    Args:
        tolerance_um: the positioning stop tolerance, µm.
        stop_on: "encoder" (as published) or "estimate" (fused with the camera).
        models: step models (x, y) for the filter; default Table 1.
        um_per_count: encoder resolution, µm.
        positioner_options: passed to :class:`Positioner` (compensators, ...).
    """
    models = tuple(models or (StepModel.paper("x"), StepModel.paper("y")))
    controllers = [PaperController(RuleTable.paper(a), StopRule(tolerance_um)) for a in ("x", "y")]

    def factory(target_um: tuple[float, float], max_pulses: int) -> Positioner:
        return Positioner(
            target_um,
            controllers,
            models,
            stop_on=stop_on,
            max_pulses=max_pulses,
            um_per_count=um_per_count,
            **positioner_options,
        )

    return factory


def _covariance(mark: MarkResult, default_sd_px: float) -> np.ndarray:
    cov = getattr(mark, "covariance_px2", None)
    if cov is None:
        return np.eye(2) * default_sd_px**2
    c = np.asarray(cov, dtype=float)
    if c.shape != (2, 2) or not np.all(np.isfinite(c)):
        return np.eye(2) * default_sd_px**2
    return c


class _Averager:
    """Collects k found marks at one standstill into a :class:`MarkMeasurement`."""

    def __init__(self, frames: int, max_missed: int, default_sd_px: float):
        self.frames = frames
        self.max_missed = max_missed
        self.default_sd_px = default_sd_px
        self.reset()

    def reset(self) -> None:
        self.centers: list[tuple[float, float]] = []
        self.covs: list[np.ndarray] = []
        self.missed = 0
        self.last_reason = ""
        self.counts: tuple[int, int] | None = None

    def add(self, counts: tuple[int, int], mark: MarkResult | None,
            enough: Callable[[np.ndarray, np.ndarray], bool] | None = None) -> MarkMeasurement | None:
        """Add one frame's result; a measurement when k are in (or, with ``enough(mean_px,
        cov_px2)``, as soon as it says the mean so far is certain enough), else None. Check
        ``lost``."""
        if self.counts is not None and counts != self.counts:
            # The stage moved between frames: start over, a mean across positions is meaningless.
            self.centers, self.covs = [], []
        self.counts = counts
        if mark is None:
            return None  # no frame this tick: nothing seen, nothing missed
        if not mark.found:
            self.missed += 1
            self.last_reason = mark.reason or "not found"
            return None
        c = (float(mark.center_px[0]), float(mark.center_px[1]))
        if not all(math.isfinite(x) for x in c):
            self.missed += 1
            self.last_reason = f"non-finite centre {c!r}"
            return None
        self.centers.append(c)
        self.covs.append(_covariance(mark, self.default_sd_px))
        k = len(self.centers)
        mean = np.mean(np.asarray(self.centers), axis=0)
        cov = np.sum(self.covs, axis=0) / (k * k)  # mean of k independent measurements
        if k < self.frames and (enough is None or not enough(mean, cov)):
            return None
        out = MarkMeasurement(
            counts=counts,
            center_px=(float(mean[0]), float(mean[1])),
            covariance_px2=((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1]))),
            frames=k,
        )
        self.reset()
        return out

    @property
    def lost(self) -> bool:
        return self.missed > self.max_missed


# -- alignment --------------------------------------------------------------------------------
@dataclass(frozen=True)
class AlignmentConfig:
    """Bounds and options of one alignment.

    Attributes:
        tolerance_um: success when the vision-measured residual is within ±tolerance on both
            axes (µm); the paper's 20 nm by default.
        margin_um: stop only inside ±(tolerance − margin): covers the camera's own error.
        max_iterations: measure → move cycles before giving up.
        max_pulses: pulses (positioning ticks) over the whole alignment before giving up.
        positioning_max_pulses: pulses one positioning may take.
        frames_per_measurement: frames averaged per measurement at standstill (with
            ``adaptive_frames``: at most).
        adaptive_frames: end a measurement as soon as its covariance makes a move certain —
            on some axis the residual is outside the band (tolerance − margin) by more than
            ``decision_sds`` SDs of the mean — instead of always averaging
            ``frames_per_measurement`` frames. The end of an alignment ("within tolerance") is
            always claimed on all ``frames_per_measurement`` frames: a wrong move costs a
            pulse, a wrong end is a misaligned part.
        decision_sds: how many SDs "certain" means.
        max_missed_frames: consecutive frames without a mark before giving up.
        vision_during_positioning: give the positioner a camera-derived position every tick
            (needs a frame per tick); otherwise it runs on the encoder alone.
        default_center_sd_px: centre SD assumed when vision gives no covariance (px).
    """

    tolerance_um: float = paper.TOLERANCE_UM
    margin_um: float = 0.0
    max_iterations: int = 10
    max_pulses: int = 300
    positioning_max_pulses: int = 60
    frames_per_measurement: int = 1
    adaptive_frames: bool = True
    decision_sds: float = 3.0
    max_missed_frames: int = 5
    vision_during_positioning: bool = True
    default_center_sd_px: float = 0.02

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tolerance_um) and self.tolerance_um > 0):
            raise ConfigError(f"tolerance_um = {self.tolerance_um!r}: expected a value > 0")
        if not (0.0 <= self.margin_um < self.tolerance_um):
            raise ConfigError(f"margin_um = {self.margin_um!r}: expected 0 <= margin < tolerance_um")
        for name in ("max_iterations", "max_pulses", "positioning_max_pulses", "frames_per_measurement"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ConfigError(f"{name} = {v!r}: expected an integer >= 1")
        if not isinstance(self.max_missed_frames, int) or self.max_missed_frames < 0:
            raise ConfigError(f"max_missed_frames = {self.max_missed_frames!r}: expected an integer >= 0")
        if not (math.isfinite(self.decision_sds) and self.decision_sds > 0):
            raise ConfigError(f"decision_sds = {self.decision_sds!r}: expected a value > 0")
        if not (math.isfinite(self.default_center_sd_px) and self.default_center_sd_px > 0):
            raise ConfigError(f"default_center_sd_px = {self.default_center_sd_px!r}: expected a value > 0")


@dataclass(frozen=True)
class AlignmentIteration:
    """One measure → move cycle.

    Attributes:
        iteration: 1-based.
        measurement: the mark measurement that started it.
        residual_px: target − centre (px).
        residual_um: stage_from_image · residual_px (µm): the move still needed.
        target_um: the positioning target in the scale's frame (µm), None if none was needed.
        positioning: how that positioning ended, None if none ran.
        pulses: pulses this iteration took (positioning plus vision-directed pulses).
    """

    iteration: int
    measurement: MarkMeasurement
    residual_px: tuple[float, float]
    residual_um: tuple[float, float]
    target_um: tuple[float, float] | None = None
    positioning: PositioningResult | None = None
    pulses: int = 0


@dataclass(frozen=True)
class AlignmentResult:
    """How an alignment ended.

    Attributes:
        success: the vision-measured residual is within tolerance (− margin) on both axes.
        reason: "within tolerance", "max iterations", "max pulses", "mark not found: …",
            "travel limit" (or what ``abort`` was given).
        pulses: pulses commanded in total.
        iterations: measure → move cycles (the final measurement counts as one).
        residual_um: last vision-measured residual (x, y), µm; NaN if never measured.
        residual_px: the same in image px.
        history: every iteration in order.
    """

    success: bool
    reason: str
    pulses: int
    iterations: int
    residual_um: tuple[float, float]
    residual_px: tuple[float, float]
    history: tuple[AlignmentIteration, ...] = field(default=())


class AlignmentStepper:
    """The alignment loop, one observation in, a pulse / :class:`AwaitFrame` / the end out.

    Args:
        matrix: the identified characteristic matrix (image px per stage µm).
        target_px: where the mark's centre must end up in the image (x, y), px.
        positioner_factory: builds the positioning loop for each move (see
            :func:`paper_positioner_factory`; any controller from ``daemon.control.policy``
            fits through :class:`Positioner`).
        config: bounds and options.
        um_per_count: encoder resolution, µm (the scale frame the positioner works in).
    """

    def __init__(
        self,
        matrix: CharacteristicMatrix,
        target_px: Sequence[float],
        positioner_factory: PositionerFactory,
        config: AlignmentConfig | None = None,
        um_per_count: float = paper.ENCODER_UM_PER_COUNT,
    ):
        t = tuple(float(x) for x in target_px)
        if len(t) != 2 or not all(math.isfinite(x) for x in t):
            raise ConfigError(f"target_px = {target_px!r}: expected two finite numbers (px)")
        self.matrix = matrix
        self.target_px = np.asarray(t)
        self.factory = positioner_factory
        self.config = config or AlignmentConfig()
        self.um_per_count = float(um_per_count)
        cfg = self.config
        self._avg = _Averager(cfg.frames_per_measurement, cfg.max_missed_frames, cfg.default_center_sd_px)
        self._offsets_um: list[np.ndarray] = []
        self._history: list[AlignmentIteration] = []
        self._positioner: Positioner | None = None
        self._current: AlignmentIteration | None = None
        self._iteration_pulses = 0
        self.pulses = 0
        self.result: AlignmentResult | None = None

    @property
    def wants_frame(self) -> bool:
        """Whether the next call needs a vision result (else None may be passed)."""
        return self._positioner is None or self.config.vision_during_positioning

    @property
    def estimate(self) -> tuple[tuple[float, float], tuple[float, float]] | None:
        """The running positioning's Kalman estimate of the stage position (µm, scale frame)
        and its SD (µm), or None between positionings."""
        f = self._positioner.filter if self._positioner is not None else None
        if f is None:
            return None
        x, sd = f.x_um, f.sd_um
        return (float(x[0]), float(x[1])), (float(sd[0]), float(sd[1]))

    def _offset_um(self) -> np.ndarray:
        return np.mean(np.asarray(self._offsets_um), axis=0)

    def _vision_position(self, mark: MarkResult | None) -> VisionMeasurement | None:
        """A camera-derived stage position in the scale's frame (µm), for a fusing positioner."""
        if mark is None or not mark.found or not self._offsets_um:
            return None
        c = np.asarray(mark.center_px, dtype=float)
        if not np.all(np.isfinite(c)):
            return None
        pos = self._offset_um() + self.matrix.stage_from_image(c)
        cov = self.matrix.stage_covariance_from_image(_covariance(mark, self.config.default_center_sd_px))
        return VisionMeasurement(
            (float(pos[0]), float(pos[1])), ((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1])))
        )

    def _finish(self, success: bool, reason: str) -> AlignmentResult:
        self._close_iteration(None)
        last = self._history[-1] if self._history else None
        nan2 = (float("nan"), float("nan"))
        self.result = AlignmentResult(
            success=success,
            reason=reason,
            pulses=self.pulses,
            iterations=len(self._history),
            residual_um=last.residual_um if last else nan2,
            residual_px=last.residual_px if last else nan2,
            history=tuple(self._history),
        )
        return self.result

    @property
    def goal_um(self) -> tuple[float, float] | None:
        """The running positioning's goal in the scale's frame (µm), or None between them."""
        c = self._current
        if c is None or c.target_um is None:
            return None
        return (float(c.target_um[0]), float(c.target_um[1]))

    def _close_iteration(self, positioning: PositioningResult | None) -> None:
        if self._current is not None:
            self._history[-1] = AlignmentIteration(
                iteration=self._current.iteration,
                measurement=self._current.measurement,
                residual_px=self._current.residual_px,
                residual_um=self._current.residual_um,
                target_um=self._current.target_um,
                positioning=positioning if positioning is not None else self._current.positioning,
                pulses=self._iteration_pulses,
            )
            self._current = None

    def next(self, counts: Sequence[int], mark: MarkResult | None = None) -> PulseCommand | AwaitFrame | AlignmentResult:
        """One tick: the newest counts (x, y) and vision result (or None)."""
        if self.result is not None:
            return self.result
        c = (int(counts[0]), int(counts[1]))
        cfg = self.config
        if self._positioner is not None:
            out = self._positioner.next(c, self._vision_position(mark) if cfg.vision_during_positioning else None)
            if isinstance(out, PulseCommand):
                return self._pulse(out)
            self._positioner = None
            self._close_iteration(out)
            # The frame of this tick was taken after the last pulse: it starts the re-measurement.

        measurement = self._avg.add(c, mark, self.decided if cfg.adaptive_frames else None)
        if measurement is None:
            if self._avg.lost:
                return self._finish(False, f"mark not found: {self._avg.last_reason}")
            return AwaitFrame("measuring the mark" if mark is not None and mark.found else "waiting for the mark")
        return self._measured(measurement)

    def decided(self, center_px: np.ndarray, cov_px2: np.ndarray) -> bool:
        """Whether a measurement (mean centre px, its covariance px²) already settles that the
        stage must move: on some axis the residual lies ``decision_sds`` SDs outside the band,
        so more frames at this standstill could not change that (the move itself is then
        planned from the positioner's fused estimate, frame by frame)."""
        cfg = self.config
        r = np.abs(self.matrix.stage_from_image(self.target_px - np.asarray(center_px)))
        sd = np.sqrt(np.maximum(np.diag(self.matrix.stage_covariance_from_image(np.asarray(cov_px2))), 0.0))
        return bool(np.any(r - cfg.decision_sds * sd > cfg.tolerance_um - cfg.margin_um))

    def _pulse(self, cmd: PulseCommand) -> PulseCommand:
        self.pulses += 1
        self._iteration_pulses += 1
        return cmd

    def _measured(self, m: MarkMeasurement) -> PulseCommand | AwaitFrame | AlignmentResult:
        cfg = self.config
        self._close_iteration(None)  # book the previous iteration's pulses (a vision-directed one)
        center = np.asarray(m.center_px)
        enc_um = np.asarray(m.counts, dtype=float) * self.um_per_count
        self._offsets_um.append(enc_um - self.matrix.stage_from_image(center))
        residual_px = self.target_px - center
        residual_um = self.matrix.stage_from_image(residual_px)
        self._iteration_pulses = 0
        record = AlignmentIteration(
            iteration=len(self._history) + 1,
            measurement=m,
            residual_px=(float(residual_px[0]), float(residual_px[1])),
            residual_um=(float(residual_um[0]), float(residual_um[1])),
        )
        self._history.append(record)
        self._current = record
        band = cfg.tolerance_um - cfg.margin_um
        if np.all(np.abs(residual_um) <= band):
            return self._finish(True, "within tolerance")
        if record.iteration > cfg.max_iterations:
            return self._finish(False, "max iterations")
        if self.pulses >= cfg.max_pulses:
            return self._finish(False, "max pulses")
        target = self._offset_um() + self.matrix.stage_from_image(self.target_px)
        target_um = (float(target[0]), float(target[1]))
        self._current = record = replace(record, target_um=target_um)
        self._history[-1] = record
        budget = min(cfg.positioning_max_pulses, cfg.max_pulses - self.pulses)
        positioner = self.factory(target_um, budget)
        vision = self._vision_position(self._last_mark_from(m)) if cfg.vision_during_positioning else None
        out = positioner.next(m.counts, vision)
        if isinstance(out, PulseCommand):
            self._positioner = positioner
            return self._pulse(out)
        # The positioner is already satisfied (its encoder sees the target within a count, or
        # its tolerance is looser than tolerance − margin) but the camera is not: one pulse
        # chosen on the camera's residual by the same controllers, or, where they would hold,
        # the smallest characterised voltage toward the target (as Table 2 does at its band).
        self._close_iteration(out)
        self._current = self._history[-1]
        volts = []
        for i in range(2):
            e = float(residual_um[i])
            v = 0.0
            if abs(e) > band:
                v = float(positioner.controllers[i].choose(e, 0.0))
                if v == 0.0:
                    model = positioner.models[i]
                    v = model.min_positive_v if e > 0 else model.min_negative_v
            volts.append(v)
        return self._pulse(PulseCommand((volts[0], volts[1]), (float(residual_um[0]), float(residual_um[1])), (0.0, 0.0), 1))

    @staticmethod
    def _last_mark_from(m: MarkMeasurement) -> MarkResult:
        return _Found(m.center_px, m.covariance_px2)

    def abort(self, reason: str) -> AlignmentResult:
        """End now (e.g. the stage reported a travel limit)."""
        if self.result is not None:
            return self.result
        if self._positioner is not None:
            self._positioner = None
        return self._finish(False, reason)


@dataclass(frozen=True)
class _Found:
    """A measurement seen as a found mark (for the first tick of a fusing positioner)."""

    center_px: tuple[float, float]
    covariance_px2: Any
    found: bool = True
    reason: str = ""


Locate = Callable[[np.ndarray], MarkResult]


# -- characteristic-matrix search ----------------------------------------------------------------
@dataclass(frozen=True)
class IdentificationResult:
    """The characteristic-matrix search.

    Attributes:
        matrix: the accepted matrix.
        positions_um: (m, 2) encoder positions of the measured points (µm, scale frame).
        centers_px: (m, 2) mark centres at those points (px).
        pulses: pulses the search took (return to the start included).
    """

    matrix: CharacteristicMatrix
    positions_um: np.ndarray
    centers_px: np.ndarray
    pulses: int


class IdentificationStepper:
    """Visit a move pattern around the start, measure encoder and mark, identify A.

    Args:
        positioner_factory: positioning for the moves (a coarse tolerance is enough: the moves
            are what the encoder says they were, not what was asked).
        moves_um: (m, 2) moves relative to the start (default :func:`default_move_pattern`).
        limits: acceptance limits for the identified matrix.
        frames_per_point: frames averaged per point.
        return_to_start: drive back to the start at the end (the paper's "go home").
        max_missed_frames, default_center_sd_px: as for :class:`AlignmentConfig`.
        um_per_count: encoder resolution, µm.
        max_pulses_per_move: positioning budget per move.
    """

    def __init__(
        self,
        positioner_factory: PositionerFactory,
        moves_um: np.ndarray | None = None,
        limits: IdentificationLimits | None = None,
        *,
        frames_per_point: int = 1,
        return_to_start: bool = True,
        max_missed_frames: int = 5,
        default_center_sd_px: float = 0.02,
        um_per_count: float = paper.ENCODER_UM_PER_COUNT,
        max_pulses_per_move: int = 200,
    ):
        moves = default_move_pattern() if moves_um is None else np.asarray(moves_um, dtype=float)
        if moves.ndim != 2 or moves.shape[1] != 2 or len(moves) < 2 or not np.all(np.isfinite(moves)):
            raise CalibrationError(f"moves_um: expected (m, 2) finite moves with m >= 2, got shape {moves.shape}")
        if not isinstance(frames_per_point, int) or frames_per_point < 1:
            raise CalibrationError(f"frames_per_point = {frames_per_point!r}: expected an integer >= 1")
        self.factory = positioner_factory
        self.moves_um = moves
        self.limits = limits
        self.return_to_start = return_to_start
        self.um_per_count = float(um_per_count)
        self.max_pulses_per_move = int(max_pulses_per_move)
        self._avg = _Averager(frames_per_point, max_missed_frames, default_center_sd_px)
        self._positions: list[np.ndarray] = []
        self._centers: list[np.ndarray] = []
        self._start_um: np.ndarray | None = None
        self._next_move = 0
        self._positioner: Positioner | None = None
        self._returning = False
        self.pulses = 0
        self.result: IdentificationResult | None = None

    @property
    def wants_frame(self) -> bool:
        return self._positioner is None and not self._returning

    def _start_positioning(self, target: np.ndarray, counts: tuple[int, int]) -> PulseCommand | None:
        self._positioner = self.factory((float(target[0]), float(target[1])), self.max_pulses_per_move)
        out = self._positioner.next(counts, None)
        if isinstance(out, PulseCommand):
            self.pulses += 1
            return out
        self._positioner = None
        return None

    def next(self, counts: Sequence[int], mark: MarkResult | None = None) -> PulseCommand | AwaitFrame | IdentificationResult:
        """One tick. Raises CalibrationError when the mark is lost or the matrix is refused."""
        if self.result is not None:
            return self.result
        c = (int(counts[0]), int(counts[1]))
        if self._positioner is not None:
            out = self._positioner.next(c, None)
            if isinstance(out, PulseCommand):
                self.pulses += 1
                return out
            self._positioner = None
            if self._returning:
                return self._finish()
            return AwaitFrame("measuring the mark")  # the tick's frame (if any) predates the stop
        m = self._avg.add(c, mark)
        if m is None:
            if self._avg.lost:
                raise CalibrationError(
                    f"characteristic-matrix search: mark not found at point {len(self._positions)} "
                    f"({self._avg.last_reason}); keep the moves inside the field of view"
                )
            return AwaitFrame("measuring the mark")
        enc_um = np.asarray(m.counts, dtype=float) * self.um_per_count
        self._positions.append(enc_um)
        self._centers.append(np.asarray(m.center_px))
        if self._start_um is None:
            self._start_um = enc_um
        while self._next_move < len(self.moves_um):
            target = self._start_um + self.moves_um[self._next_move]
            self._next_move += 1
            cmd = self._start_positioning(target, c)
            if cmd is not None:
                return cmd
            return AwaitFrame("measuring the mark")  # already there: measure this point
        return self._identify(c)

    def _identify(self, counts: tuple[int, int]) -> PulseCommand | IdentificationResult:
        positions = np.asarray(self._positions)
        centers = np.asarray(self._centers)
        # Relative to the centroid: least squares with an unknown offset (see the module doc).
        self._matrix = identify_characteristic_matrix(
            positions - positions.mean(axis=0), centers - centers.mean(axis=0), self.limits
        )
        if self.return_to_start and self._start_um is not None:
            self._returning = True
            cmd = self._start_positioning(self._start_um, counts)
            if cmd is not None:
                return cmd
        return self._finish()

    def _finish(self) -> IdentificationResult:
        self.result = IdentificationResult(
            matrix=self._matrix,
            positions_um=np.asarray(self._positions),
            centers_px=np.asarray(self._centers),
            pulses=self.pulses,
        )
        return self.result
