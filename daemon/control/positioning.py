"""The positioning loop of the paper's Fig. 9, as a pure stepper, and a lock-step runner.

Fig. 9, per axis: read the scale, E = Pt − Pc, look up the voltage, pulse, repeat until
|E| ≤ tolerance. Here the same loop takes any :class:`~daemon.control.policy.AxisController`
and either the raw encoder (``stop_on="encoder"``, as published) or a Kalman estimate fusing the
encoder with camera-derived positions (``stop_on="estimate"``) as the error it decides on.

:class:`Positioner` is fed one observation per tick (encoder counts, optionally a vision
position with its covariance) and answers with the next :class:`PulseCommand` or the final
:class:`PositioningResult`. It holds the loop's state (filter, compensators, pulse count) but
touches no clock, socket or stage. :func:`run_positioning` drives any object with the stage
interface (``read()``, ``pulse(vx, vy)`` returning readings with ``counts``, ``at_min``,
``at_max``) in lock-step with it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from daemon import paper
from daemon.control.kalman import StageKalman
from daemon.control.policy import AxisController
from daemon.control.rules import Compensator
from daemon.control.steps import OnlineGainEstimator, StepModel
from daemon.errors import ConfigError

__all__ = [
    "PulseCommand",
    "PositioningResult",
    "Positioner",
    "VisionMeasurement",
    "LockstepStage",
    "run_positioning",
]

STOP_SOURCES = ("encoder", "estimate")


@dataclass(frozen=True)
class PulseCommand:
    """The next pulse: drive voltages (vx, vy) and the errors (µm) they were chosen from."""

    voltages_v: tuple[float, float]
    error_um: tuple[float, float]
    error_sd_um: tuple[float, float]
    pulse: int  # 1-based number of this pulse


@dataclass(frozen=True)
class PositioningResult:
    """How a positioning ended.

    Attributes:
        success: the stop rule accepted both axes (as the loop sees it, not ground truth).
        pulses: pulses commanded (ticks driven, 0 V holds on one or both axes included).
        reason: "within tolerance", "max pulses" or "travel limit".
        error_um: final error E = target − position per axis, as decided on (µm).
        error_sd_um: its SD per axis (µm; 0 when deciding on the raw encoder).
        estimate_um: final position estimate (µm; the encoder position without a filter).
        estimate_cov_um2: its covariance (2×2 nested tuples, µm²; zeros without a filter).
    """

    success: bool
    pulses: int
    reason: str
    error_um: tuple[float, float]
    error_sd_um: tuple[float, float]
    estimate_um: tuple[float, float]
    estimate_cov_um2: tuple[tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class VisionMeasurement:
    """A camera-derived stage position (2,) µm and its covariance (2×2) µm²."""

    position_um: tuple[float, float]
    covariance_um2: tuple[tuple[float, float], tuple[float, float]]


class Positioner:
    """Fig. 9 for two axes, one observation in, one pulse (or the end) out.

    Args:
        target_um: target position (x, y) in the scale's frame, µm (``counts × q`` for a target
            given in counts).
        controllers: one controller per axis.
        models: the two axes' step models (the filter's prediction, online adaptation).
        stop_on: "encoder" — decide on E = target − counts·q with SD 0, as published;
            "estimate" — decide on the Kalman estimate and its SD.
        max_pulses: give up after this many pulses.
        compensators: the compensating-voltage state machines (None: no compensation).
        um_per_count: encoder resolution q, µm.
        encoder_offset_counts: the filter's count-to-position offset (see ``kalman``).
        encoder_noise_um: encoder reading noise for the filter, µm.
        controller_factory: with ``adapt_gain``: builds a controller for (axis index, model).
        adapt_gain: follow a drifting step gain online (needs ``controller_factory``).
        gain_estimators: the gain estimator per axis to start from (its weight sets the memory;
            pass the previous positioning's ``gains`` to carry what was learnt). With
            ``adapt_gain`` the filter predicts with ``models`` scaled by these gains, and
            ``controllers`` are taken to be built for those scaled models.
        rebuild_gain_change: rebuild a controller when its axis' gain moved by this fraction.
        motion_threshold_sds: a vision-measured move larger than this many SDs of the difference
            counts as motion for the compensator even when the count did not change.
    """

    def __init__(
        self,
        target_um: Sequence[float],
        controllers: Sequence[AxisController],
        models: Sequence[StepModel],
        *,
        stop_on: str = "estimate",
        max_pulses: int = 60,
        compensators: Sequence[Compensator] | None = (Compensator(), Compensator()),
        um_per_count: float = paper.ENCODER_UM_PER_COUNT,
        encoder_offset_counts: float = 0.0,
        encoder_noise_um: float = 0.0,
        controller_factory: Callable[[int, StepModel], AxisController] | None = None,
        adapt_gain: bool = False,
        gain_estimators: Sequence[OnlineGainEstimator] = (OnlineGainEstimator(), OnlineGainEstimator()),
        rebuild_gain_change: float = 0.02,
        motion_threshold_sds: float = 4.0,
    ):
        if stop_on not in STOP_SOURCES:
            raise ConfigError(f"stop_on = {stop_on!r}: expected one of {STOP_SOURCES!r}")
        if not (isinstance(max_pulses, int) and max_pulses >= 1):
            raise ConfigError(f"max_pulses = {max_pulses!r}: expected an integer >= 1")
        if len(controllers) != 2 or len(models) != 2:
            raise ConfigError("controllers, models: expected one per axis (x, y)")
        if adapt_gain and controller_factory is None:
            raise ConfigError("adapt_gain = True: expected a controller_factory to rebuild controllers")
        target = tuple(float(t) for t in target_um)
        if len(target) != 2 or not all(math.isfinite(t) for t in target):
            raise ConfigError(f"target_um = {target_um!r}: expected two finite numbers (µm)")
        self.target_um = target
        self.controllers = list(controllers)
        self.base_models = tuple(models)
        self.gains = list(gain_estimators)
        if len(self.gains) != 2:
            raise ConfigError("gain_estimators: expected one per axis (x, y)")
        self.models = [m.scaled(g.gain) if adapt_gain else m for m, g in zip(models, self.gains)]
        self._built_gain = [g.gain for g in self.gains]
        self.stop_on = stop_on
        self.max_pulses = max_pulses
        self.compensators = None if compensators is None else list(compensators)
        self.um_per_count = float(um_per_count)
        self.encoder_offset_counts = float(encoder_offset_counts)
        self.encoder_noise_um = float(encoder_noise_um)
        self.controller_factory = controller_factory
        self.adapt_gain = adapt_gain
        self.rebuild_gain_change = rebuild_gain_change
        self.motion_threshold_sds = motion_threshold_sds
        self.filter: StageKalman | None = None
        self.pulses = 0
        self.result: PositioningResult | None = None
        self._last_cmd: tuple[float, float] | None = None
        self._prev_counts: tuple[int, int] | None = None
        self._prev_vision: VisionMeasurement | None = None

    # -- observation ------------------------------------------------------------------
    def _encoder_um(self, counts: Sequence[int]) -> np.ndarray:
        return (np.asarray(counts, dtype=float) + self.encoder_offset_counts) * self.um_per_count

    def _observe(self, counts: tuple[int, int], vision: VisionMeasurement | None) -> None:
        if self.filter is None:
            # Start wide and let the first reading set the estimate.
            self.filter = StageKalman(
                self._encoder_um(counts),
                1.0,
                um_per_count=self.um_per_count,
                encoder_noise_um=self.encoder_noise_um,
                encoder_offset_counts=self.encoder_offset_counts,
            )
        self.filter.update_encoder(counts)
        if vision is not None:
            self.filter.update_vision(vision.position_um, np.asarray(vision.covariance_um2))
        if self._last_cmd is not None and self._prev_counts is not None:
            self._after_pulse(counts, vision)
        self._prev_counts = counts
        self._prev_vision = vision

    def _after_pulse(self, counts: tuple[int, int], vision: VisionMeasurement | None) -> None:
        assert self._last_cmd is not None and self._prev_counts is not None
        prev_v = self._prev_vision
        for i in range(2):
            v = self._last_cmd[i]
            moved = counts[i] != self._prev_counts[i]
            step_um = (counts[i] - self._prev_counts[i]) * self.um_per_count
            if vision is not None and prev_v is not None:
                step_um = vision.position_um[i] - prev_v.position_um[i]
                sd = math.sqrt(vision.covariance_um2[i][i] + prev_v.covariance_um2[i][i])
                moved = moved or abs(step_um) > self.motion_threshold_sds * sd
            if self.compensators is not None:
                self.compensators[i] = self.compensators[i].next(v, moved)
            if self.adapt_gain and v != 0.0:
                self._adapt(i, v, step_um)

    def _adapt(self, i: int, v: float, step_um: float) -> None:
        base = self.base_models[i]
        self.gains[i] = self.gains[i].observe(base, v, step_um)
        g = self.gains[i].gain
        if abs(g / self._built_gain[i] - 1.0) > self.rebuild_gain_change:
            assert self.controller_factory is not None
            self.models[i] = base.scaled(g)
            self.controllers[i] = self.controller_factory(i, self.models[i])
            self._built_gain[i] = g

    # -- decision ---------------------------------------------------------------------
    def errors(self, counts: Sequence[int]) -> tuple[tuple[float, float], tuple[float, float]]:
        """(error_um, error_sd_um) per axis, from the source the loop stops on."""
        t = np.asarray(self.target_um)
        if self.stop_on == "encoder" or self.filter is None:
            e = t - self._encoder_um(counts)
            return (float(e[0]), float(e[1])), (0.0, 0.0)
        e = t - self.filter.x_um
        sd = self.filter.sd_um
        return (float(e[0]), float(e[1])), (float(sd[0]), float(sd[1]))

    def _finish(self, success: bool, reason: str, err, sd, counts) -> PositioningResult:
        if self.filter is not None:
            est = tuple(float(x) for x in self.filter.x_um)
            cov = tuple(tuple(float(c) for c in row) for row in self.filter.P_um2)
        else:
            est = tuple(float(x) for x in self._encoder_um(counts))
            cov = ((0.0, 0.0), (0.0, 0.0))
        self.result = PositioningResult(success, self.pulses, reason, err, sd, est, cov)  # type: ignore[arg-type]
        return self.result

    def next(
        self,
        counts: Sequence[int],
        vision: VisionMeasurement | None = None,
    ) -> PulseCommand | PositioningResult:
        """One tick: fuse this observation, then the next pulse or the final result."""
        if self.result is not None:
            return self.result
        c = (int(counts[0]), int(counts[1]))
        self._observe(c, vision)
        err, sd = self.errors(c)
        done = [self.controllers[i].done(err[i], sd[i]) for i in range(2)]
        if all(done):
            return self._finish(True, "within tolerance", err, sd, c)
        if self.pulses >= self.max_pulses:
            return self._finish(False, "max pulses", err, sd, c)
        volts = []
        for i in range(2):
            v = 0.0 if done[i] else float(self.controllers[i].choose(err[i], sd[i]))
            if self.compensators is not None:
                v = self.compensators[i].apply(v)
            volts.append(min(max(v, -1.0), 1.0))
        cmd = (volts[0], volts[1])
        self._last_cmd = cmd
        self.pulses += 1
        assert self.filter is not None
        self.filter.predict(cmd, self.models)
        return PulseCommand(cmd, err, sd, self.pulses)

    def abort(self, reason: str, counts: Sequence[int]) -> PositioningResult:
        """End now with ``reason`` (e.g. the stage reported a travel limit)."""
        c = (int(counts[0]), int(counts[1]))
        err, sd = self.errors(c)
        return self._finish(False, reason, err, sd, c)


class _Reading(Protocol):
    counts: tuple[int, int]
    at_min: tuple[bool, bool]
    at_max: tuple[bool, bool]


class LockstepStage(Protocol):
    """A stage driven in lock-step (the simulated stage, a benchmark's model): each call returns
    the reading after it. ``home`` and ``frame`` only for procedures that need them."""

    def read(self) -> Any: ...

    def pulse(self, vx: float, vy: float) -> Any: ...

    def home(self) -> Any: ...

    def frame(self) -> tuple[np.ndarray, Any]: ...


def run_positioning(
    stage: LockstepStage,
    positioner: Positioner,
    vision: Callable[[], VisionMeasurement | None] | None = None,
    on_pulse: Callable[[PulseCommand, Any], None] | None = None,
) -> PositioningResult:
    """Drive ``stage`` with ``positioner`` in lock-step until it finishes.

    Args:
        stage: anything with ``read()`` and ``pulse(vx, vy)`` returning readings with ``counts``,
            ``at_min``, ``at_max`` (the simulated stage, a hardware driver).
        positioner: a fresh :class:`Positioner`.
        vision: called once per tick before deciding, for a camera-derived position (or None).
        on_pulse: called after each pulse with the command and the new reading (recording).
    """
    reading = stage.read()
    while True:
        out = positioner.next(reading.counts, vision() if vision is not None else None)
        if isinstance(out, PositioningResult):
            return out
        reading = stage.pulse(*out.voltages_v)
        if on_pulse is not None:
            on_pulse(out, reading)
        if any(reading.at_min) or any(reading.at_max):
            return positioner.abort("travel limit", reading.counts)
