"""Kalman smoothing of the stage position from the encoder and the camera (filterpy).

State x = position, µm (per axis; a 2-vector for the stage). Per pulse:

    predict:  x⁻ = F x + B u,         u = expected step of the commanded voltage (µm)
              P⁻ = F P Fᵀ + Q,        Q = variance of that step (µm²)
    update:   y = z − H x⁻,  S = H P⁻ Hᵀ + R,  K = P⁻ Hᵀ S⁻¹
              x = x⁻ + K y,  P = (I − K H) P⁻

with F = H = I, B = I. Both the step's mean and its variance come from the characterised
:class:`~daemon.control.steps.StepModel`, stalls included (the mixture's first two moments).

Measurements:

- encoder: z = (counts + offset) · q, R = q²/12 + noise² — the variance of a uniform
  quantisation error over one count q plus any configured reading noise. ``offset`` (counts)
  puts z at the middle of the count cell: 0 for a scale whose count changes half-way between
  grid lines (the simulated stage's default phase), 0.5 for one that truncates.
  A count identical to the previous one is, by default, not fused again: its quantisation error
  is the same as last time, and treating it as a new independent reading would make the filter
  overconfident when the stage stands still or moves by less than a count.
- vision: a stage position derived from the camera (the mark's image offset carried through
  the characteristic matrix); its variance — a 2×2 covariance for the stage — is given by the
  caller per measurement, in µm².

``update(z=None)`` and a missing measurement are normal: the prediction stands.

Stateful like filterpy's own filter (the estimate is the state), but with no clock or I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from filterpy.kalman import KalmanFilter
from filterpy.kalman import update as kf_update

from daemon import paper
from daemon.control.steps import StepModel
from daemon.errors import ConfigError

__all__ = ["AxisKalman", "StageKalman", "quantisation_variance_um2"]


def quantisation_variance_um2(um_per_count: float) -> float:
    """Variance of a uniform quantisation error over one count: q²/12 (µm²)."""
    return um_per_count**2 / 12.0


def _check_variance(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ConfigError(f"{name} = {value!r}: expected a finite variance > 0 (µm²)")
    return value


def _set_encoder(obj, um_per_count: float, encoder_noise_um: float, encoder_offset_counts: float,
                 fuse_repeated_counts: bool) -> None:
    """The encoder model both filters share: resolution, offset, measurement variance."""
    if not um_per_count > 0:
        raise ConfigError(f"um_per_count = {um_per_count!r}: expected a value > 0")
    obj.um_per_count = float(um_per_count)
    obj.encoder_offset_counts = float(encoder_offset_counts)
    obj.fuse_repeated_counts = fuse_repeated_counts
    obj.encoder_variance_um2 = quantisation_variance_um2(um_per_count) + float(encoder_noise_um) ** 2


def _random_walk_filter(x0: np.ndarray, p0: np.ndarray, r_um2: float) -> KalmanFilter:
    """x_k+1 = x_k + B u_k (+ process noise set per step); z = x + v, R = r I. x0 (n, 1), p0 (n, n)."""
    n = x0.shape[0]
    kf = KalmanFilter(dim_x=n, dim_z=n, dim_u=n)
    kf.x = x0.copy()
    kf.P = np.array(p0, dtype=float, copy=True)
    kf.F = np.eye(n)
    kf.B = np.eye(n)
    kf.H = np.eye(n)
    kf.Q = np.zeros((n, n))
    kf.R = np.eye(n) * r_um2
    return kf


class AxisKalman:
    """One axis: position (µm) from encoder counts and/or vision positions.

    Args:
        x0_um: initial position estimate, µm.
        p0_um2: its variance, µm².
        um_per_count: encoder resolution q, µm.
        encoder_noise_um: reading noise SD of the encoder beyond quantisation, µm.
        encoder_offset_counts: added to the count before scaling (see the module docstring).
        fuse_repeated_counts: fuse a count equal to the previous fused one (default: no).
    """

    def __init__(
        self,
        x0_um: float,
        p0_um2: float,
        um_per_count: float = paper.ENCODER_UM_PER_COUNT,
        encoder_noise_um: float = 0.0,
        encoder_offset_counts: float = 0.0,
        fuse_repeated_counts: bool = False,
    ):
        _set_encoder(self, um_per_count, encoder_noise_um, encoder_offset_counts, fuse_repeated_counts)
        self._last_counts: int | None = None
        self.kf = _random_walk_filter(np.array([[float(x0_um)]]),
                                      np.array([[_check_variance("p0_um2", p0_um2)]]), self.encoder_variance_um2)

    @property
    def x_um(self) -> float:
        """Position estimate, µm."""
        return float(self.kf.x[0, 0])

    @property
    def P_um2(self) -> float:
        """Variance of the estimate, µm²."""
        return float(self.kf.P[0, 0])

    @property
    def sd_um(self) -> float:
        return math.sqrt(self.P_um2)

    def predict_step(self, step_mean_um: float, step_variance_um2: float) -> None:
        """Predict one pulse with a known step mean (µm) and variance (µm²)."""
        # x⁻ = F x + B u ;  P⁻ = F P Fᵀ + Q
        self.kf.predict(u=np.array([[float(step_mean_um)]]), Q=np.array([[max(float(step_variance_um2), 0.0)]]))

    def predict(self, voltage_v: float, model: StepModel) -> None:
        """Predict one pulse at ``voltage_v`` from the characterised steps (stalls included)."""
        self.predict_step(float(model.expected_step_um(voltage_v)), float(model.step_variance_um2(voltage_v)))

    def update(self, z: float | None = None, R: float | None = None) -> None:
        """Fuse a position measurement z (µm) of variance R (µm²); z=None: no measurement."""
        if z is None:
            return
        # y = z − H x⁻ ; S = H P⁻ Hᵀ + R ; K = P⁻ Hᵀ S⁻¹ ; x = x⁻ + K y ; P = (I − K H) P⁻
        r = self.encoder_variance_um2 if R is None else _check_variance("R", R)
        self.kf.update(np.array([[float(z)]]), R=np.array([[r]]))

    def encoder_position_um(self, counts: int) -> float:
        """The middle of the count cell, µm: (counts + offset) · q."""
        return (int(counts) + self.encoder_offset_counts) * self.um_per_count

    def update_encoder(self, counts: int | None) -> bool:
        """Fuse an encoder count (None: none). Returns whether it was fused."""
        if counts is None:
            return False
        if not self.fuse_repeated_counts and counts == self._last_counts:
            return False
        self._last_counts = int(counts)
        self.update(self.encoder_position_um(counts), self.encoder_variance_um2)
        return True

    def update_vision(self, position_um: float | None, variance_um2: float | None = None) -> None:
        """Fuse a camera-derived position (µm) with its variance (µm²); None: no frame."""
        if position_um is None:
            return
        if variance_um2 is None:
            raise ConfigError("variance_um2 = None: a vision position needs its variance (µm²)")
        self.update(float(position_um), _check_variance("variance_um2", variance_um2))


class StageKalman:
    """Both axes in one filter (state (2,), µm), so a vision covariance can correlate them.

    The encoder and the step model are per axis (diagonal Q and encoder R); the vision
    measurement's 2×2 covariance (stage µm², e.g. the pixel covariance carried through the
    characteristic matrix: Σ_stage = M Σ_px Mᵀ with M = stage_from_image) is used as given.

    Args:
        x0_um: initial estimate (2,), µm.
        p0_um2: initial covariance (2, 2) or variance (scalar, both axes), µm².
        um_per_count, encoder_noise_um, encoder_offset_counts, fuse_repeated_counts: as for
            :class:`AxisKalman`, shared by both scales.
    """

    def __init__(
        self,
        x0_um: Sequence[float],
        p0_um2: float | np.ndarray,
        um_per_count: float = paper.ENCODER_UM_PER_COUNT,
        encoder_noise_um: float = 0.0,
        encoder_offset_counts: float = 0.0,
        fuse_repeated_counts: bool = False,
    ):
        _set_encoder(self, um_per_count, encoder_noise_um, encoder_offset_counts, fuse_repeated_counts)
        self._last_counts: list[int | None] = [None, None]
        p0 = np.asarray(p0_um2, dtype=float)
        p0 = np.eye(2) * _check_variance("p0_um2", float(p0)) if p0.ndim == 0 else p0
        if p0.shape != (2, 2) or not np.allclose(p0, p0.T) or np.any(np.linalg.eigvalsh(p0) <= 0):
            raise ConfigError(f"p0_um2 = {p0_um2!r}: expected a scalar > 0 or a symmetric positive-definite 2×2")
        self.kf = _random_walk_filter(np.asarray(x0_um, dtype=float).reshape(2, 1), p0, self.encoder_variance_um2)

    @property
    def x_um(self) -> np.ndarray:
        """Position estimate (2,), µm."""
        return self.kf.x[:, 0].copy()

    @property
    def P_um2(self) -> np.ndarray:
        """Covariance of the estimate (2, 2), µm²."""
        return self.kf.P.copy()

    @property
    def sd_um(self) -> np.ndarray:
        """Per-axis SD (2,), µm."""
        return np.sqrt(np.diag(self.kf.P))

    def predict_step(self, step_mean_um: Sequence[float], step_variance_um2: Sequence[float]) -> None:
        """Predict one pulse with per-axis step means (2,) µm and variances (2,) µm²."""
        u = np.asarray(step_mean_um, dtype=float).reshape(2, 1)
        # x⁻ = F x + B u ;  P⁻ = F P Fᵀ + Q, with Q = diag(step variances)
        self.kf.predict(u=u, Q=np.diag(np.maximum(np.asarray(step_variance_um2, dtype=float), 0.0)))

    def predict(self, voltages_v: Sequence[float], models: Sequence[StepModel]) -> None:
        """Predict one pulse at (vx, vy) with the two axes' step models."""
        self.predict_step(
            [float(m.expected_step_um(v)) for m, v in zip(models, voltages_v)],
            [float(m.step_variance_um2(v)) for m, v in zip(models, voltages_v)],
        )

    def update(self, z: Sequence[float] | None = None, R: np.ndarray | None = None) -> None:
        """Fuse a 2-D position measurement (µm) with covariance R (2×2, µm²); None: none."""
        if z is None:
            return
        r = self.kf.R if R is None else np.asarray(R, dtype=float)
        if r.shape != (2, 2) or not np.all(np.isfinite(r)) or np.any(np.linalg.eigvalsh((r + r.T) / 2) <= 0):
            raise ConfigError(f"R = {R!r}: expected a positive-definite 2×2 covariance (µm²)")
        # y = z − H x⁻ ; S = H P⁻ Hᵀ + R ; K = P⁻ Hᵀ S⁻¹ ; x = x⁻ + K y ; P = (I − K H) P⁻
        self.kf.update(np.asarray(z, dtype=float).reshape(2, 1), R=r)

    def update_encoder(self, counts: Sequence[int] | None) -> tuple[bool, bool]:
        """Fuse the two counts (None: no reading). Returns which axes were fused."""
        if counts is None:
            return (False, False)
        fuse = [self.fuse_repeated_counts or c != last for c, last in zip(counts, self._last_counts)]
        rows = [i for i in range(2) if fuse[i]]
        if not rows:
            return (False, False)
        for i in rows:
            self._last_counts[i] = int(counts[i])
        z = np.array([[(int(counts[i]) + self.encoder_offset_counts) * self.um_per_count] for i in rows])
        H = np.eye(2)[rows, :]
        R = np.eye(len(rows)) * self.encoder_variance_um2
        # The same equations on the axes that have a new count: H picks those rows.
        x, P = kf_update(self.kf.x, self.kf.P, z, R, H)
        self.kf.x, self.kf.P = x, P
        return (fuse[0], fuse[1])

    def update_vision(self, position_um: Sequence[float] | None, covariance_um2: np.ndarray | None = None) -> None:
        """Fuse a camera-derived stage position (2,) µm with its covariance (2×2) µm²."""
        if position_um is None:
            return
        if covariance_um2 is None:
            raise ConfigError("covariance_um2 = None: a vision position needs its covariance (µm²)")
        self.update(position_um, np.asarray(covariance_um2, dtype=float))
