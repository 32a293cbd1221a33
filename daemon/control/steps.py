"""The characterised step distribution of one piezo axis (Section 3.1, Table 1).

One pulse of the driving time (10 ms on, 20 ms off) at drive voltage v moves the axis by a
random displacement. The model per table voltage is a two-part mixture:

- with probability ``stall_probability(v)`` friction holds the axis: the step is 0;
- otherwise the step is Normal(``mean(v)``, ``sd(v)``²), in µm.

Between table voltages of one direction, the mean and SD are interpolated linearly (as the
paper's table is read); the stall probability log-linearly, so that an exponential fall with
|v| (the usual friction picture) is reproduced exactly between rows. Inside the smallest
characterised |v| of a direction there is no motion at all (dead band: mean 0, SD 0, stall 1).
Beyond the largest characterised |v| the last row holds (the drive saturates at ±1 V).

Drift (wear, temperature) shows as a common gain on every step; :class:`OnlineGainEstimator`
follows it from observed pulses and :meth:`StepModel.scaled` applies it, and
:meth:`StepModel.updated` nudges the rows themselves toward what the pulses show.

Everything here is pure: frozen dataclasses, numbers or numpy arrays in, new objects out.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from daemon import paper
from daemon.errors import CalibrationError

__all__ = ["StepModel", "OnlineGainEstimator"]


def _as_array(v: float | np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=float)


def _scalar_or_array(out: float | np.ndarray) -> float | np.ndarray:
    return out if isinstance(out, float) else float(out) if out.ndim == 0 else out


@dataclass(frozen=True)
class StepModel:
    """Step distribution per drive voltage of one axis.

    Attributes:
        voltages_v: table voltages, strictly increasing, non-zero, within [-1, 1], with at least
            one of each sign (shape (n,)).
        mean_um: mean displacement per pulse when the axis moves, µm, same sign as its voltage.
        sd_um: SD of the displacement per pulse when the axis moves, µm (>= 0).
        stall_probability: chance that a pulse at that voltage does not move the axis (0..1).
        axis: a name for messages ("x", "y", ...), optional.
    """

    voltages_v: tuple[float, ...]
    mean_um: tuple[float, ...]
    sd_um: tuple[float, ...]
    stall_probability: tuple[float, ...]
    axis: str = ""

    def __post_init__(self) -> None:
        n = len(self.voltages_v)
        where = f"step model {self.axis!r}" if self.axis else "step model"
        for name in ("mean_um", "sd_um", "stall_probability"):
            if len(getattr(self, name)) != n:
                raise CalibrationError(f"{where}: {name} has {len(getattr(self, name))} values, expected {n} (one per voltage)")
        v = self.voltages_v
        if not all(math.isfinite(x) for x in (*v, *self.mean_um, *self.sd_um, *self.stall_probability)):
            raise CalibrationError(f"{where}: expected finite numbers, got rows {self.rows()!r}")
        if list(v) != sorted(v) or len(set(v)) != n:
            raise CalibrationError(f"{where}: voltages_v = {v!r}, expected strictly increasing")
        if any(x == 0.0 or abs(x) > 1.0 for x in v):
            raise CalibrationError(f"{where}: voltages_v = {v!r}, expected non-zero values within [-1, 1]")
        if not any(x > 0 for x in v) or not any(x < 0 for x in v):
            raise CalibrationError(f"{where}: voltages_v = {v!r}, expected both directions")
        for vi, m in zip(v, self.mean_um):
            # A mean against its voltage's sign would turn the loop into positive feedback.
            if m == 0.0 or math.copysign(1.0, m) != math.copysign(1.0, vi):
                raise CalibrationError(f"{where}: mean_um = {m!r} at {vi!r} V, expected a non-zero step of the voltage's sign")
        if any(s < 0.0 for s in self.sd_um):
            raise CalibrationError(f"{where}: sd_um = {self.sd_um!r}, expected values >= 0")
        if any(not 0.0 <= p < 1.0 for p in self.stall_probability):
            raise CalibrationError(f"{where}: stall_probability = {self.stall_probability!r}, expected values in [0, 1)")

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_table(cls, rows: Iterable[Sequence[float]], axis: str = "") -> "StepModel":
        """Build from rows (voltage V, mean µm, SD µm[, stall probability]) in any order."""
        parsed = []
        for i, r in enumerate(rows):
            if len(r) not in (3, 4):
                raise CalibrationError(f"step table row {i} = {tuple(r)!r}: expected (voltage, mean_um, sd_um[, stall_probability])")
            try:
                vals = tuple(float(x) for x in r)
            except (TypeError, ValueError) as exc:
                raise CalibrationError(f"step table row {i} = {tuple(r)!r}: expected numbers") from exc
            parsed.append(vals if len(vals) == 4 else (*vals, 0.0))
        parsed.sort(key=lambda r: r[0])
        return cls(
            voltages_v=tuple(r[0] for r in parsed),
            mean_um=tuple(r[1] for r in parsed),
            sd_um=tuple(r[2] for r in parsed),
            stall_probability=tuple(r[3] for r in parsed),
            axis=axis,
        )

    @classmethod
    def paper(cls, axis: str, stall_probability: float = 0.0, stall_falloff_v: float = 0.1) -> "StepModel":
        """Table 1 for ``axis`` ("x" or "y").

        The paper gives no stall statistics; ``stall_probability`` is the chance at the smallest
        |v| of each direction, falling as exp(-(|v| - v_min) / ``stall_falloff_v``) above it.
        """
        if axis not in paper.TABLE1:
            raise CalibrationError(f"axis = {axis!r}: expected one of {sorted(paper.TABLE1)!r}")
        if not 0.0 <= stall_probability < 1.0:
            raise CalibrationError(f"stall_probability = {stall_probability!r}: expected a value in [0, 1)")
        if not stall_falloff_v > 0.0:
            raise CalibrationError(f"stall_falloff_v = {stall_falloff_v!r}: expected a value > 0")
        table = paper.TABLE1[axis]
        v_min_pos = min(v for v in table if v > 0)
        v_min_neg = max(v for v in table if v < 0)
        rows = []
        for v, (m, s) in table.items():
            v_min = v_min_pos if v > 0 else v_min_neg
            p = stall_probability * math.exp(-(abs(v) - abs(v_min)) / stall_falloff_v)
            rows.append((v, m, s, p))
        return cls.from_table(rows, axis=axis)

    def rows(self) -> tuple[tuple[float, float, float, float], ...]:
        """The table: (voltage V, mean µm, SD µm, stall probability) per row."""
        return tuple(zip(self.voltages_v, self.mean_um, self.sd_um, self.stall_probability))

    # -- the distribution ----------------------------------------------------------------
    @property
    def min_positive_v(self) -> float:
        """Smallest characterised positive voltage (the dead band ends here)."""
        return min(v for v in self.voltages_v if v > 0)

    @property
    def min_negative_v(self) -> float:
        """Characterised negative voltage closest to zero."""
        return max(v for v in self.voltages_v if v < 0)

    @cached_property
    def _sides(self) -> dict[bool, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        # Computed once per (immutable) model: interpolation is on the hot path of the controllers.
        out = {}
        for positive in (True, False):
            rows = np.array([r for r in self.rows() if (r[0] > 0) == positive], dtype=float)
            rows = rows[np.argsort(np.abs(rows[:, 0]))]
            out[positive] = (np.abs(rows[:, 0]), rows[:, 1], rows[:, 2], rows[:, 3])
        return out

    def _side(self, positive: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(|v|, mean, sd, stall) of one direction, sorted by |v| ascending."""
        return self._sides[positive]

    @cached_property
    def _scalar_sides(self) -> dict[bool, tuple[list[float], list[float], list[float], list[float], bool]]:
        # the same rows as plain floats, for one voltage at a time (the controllers ask thousands
        # of times per alignment; numpy's per-call cost is ~100x the arithmetic)
        out = {}
        for positive, (mag, m, sd, p) in self._sides.items():
            out[positive] = (mag.tolist(), m.tolist(), sd.tolist(), p.tolist(), bool(np.all(p > 0)))
        return out

    def _interp(self, v: float | np.ndarray, column: int) -> np.ndarray | float:
        if isinstance(v, (float, int)) and not isinstance(v, bool):
            return self._interp_scalar(float(v), column)
        return self._interp_array(v, column)

    def _interp_scalar(self, v: float, column: int) -> float:
        """``_interp_array`` for one voltage, with numpy's interpolation formula (the same bits)."""
        if not v > 0 and not v < 0:  # 0, or NaN (0 on every column, as the array path gives it)
            return 1.0 if column == 2 and v == 0 else 0.0
        mag, *cols, all_pos = self._scalar_sides[v > 0]
        a = abs(v)
        if a < mag[0]:
            return 1.0 if column == 2 else 0.0  # dead band
        log = column == 2 and all_pos
        col = cols[column]
        if a >= mag[-1]:
            y = col[-1] if not log else math.log(col[-1])
        else:
            j = bisect.bisect_right(mag, a) - 1
            y0, y1 = (col[j], col[j + 1]) if not log else (math.log(col[j]), math.log(col[j + 1]))
            y = (y1 - y0) / (mag[j + 1] - mag[j]) * (a - mag[j]) + y0
        return math.exp(y) if log else y

    def _interp_array(self, v: float | np.ndarray, column: int) -> np.ndarray:
        va = _as_array(v)
        out = np.zeros(va.shape)
        for positive in (True, False):
            mag, *cols = self._side(positive)
            sel = (va > 0) if positive else (va < 0)
            a = np.abs(va[sel])
            col = cols[column]
            if column == 2 and np.all(col > 0):
                # log-linear: exact between rows for a stall chance falling exponentially with |v|
                vals = np.exp(np.interp(a, mag, np.log(col)))
            else:
                vals = np.interp(a, mag, col)
            # Dead band: below the smallest characterised |v| the axis does not move.
            dead = a < mag[0]
            vals = np.where(dead, 1.0 if column == 2 else 0.0, vals)
            out[sel] = vals
        if column == 2:
            out[va == 0] = 1.0
        return out

    def mean(self, v: float | np.ndarray) -> np.ndarray | float:
        """Mean step when the axis moves (µm) at drive voltage(s) v; 0 in the dead band."""
        return _scalar_or_array(self._interp(v, 0))

    def sd(self, v: float | np.ndarray) -> np.ndarray | float:
        """SD of the step when the axis moves (µm) at v; 0 in the dead band."""
        return _scalar_or_array(self._interp(v, 1))

    def stall(self, v: float | np.ndarray) -> np.ndarray | float:
        """Chance that a pulse at v leaves the axis where it is (1 in the dead band)."""
        return _scalar_or_array(self._interp(v, 2))

    def expected_step_um(self, v: float | np.ndarray) -> np.ndarray | float:
        """Mean of the whole mixture (stalls included), µm: (1 - p) · mean."""
        return _scalar_or_array((1.0 - self._interp(v, 2)) * self._interp(v, 0))

    def step_variance_um2(self, v: float | np.ndarray) -> np.ndarray | float:
        """Variance of the whole mixture (stalls included), µm².

        Var = (1 - p)(sd² + mean²) - ((1 - p) mean)²  =  (1 - p) sd² + p (1 - p) mean².
        """
        p, m, s = self._interp(v, 2), self._interp(v, 0), self._interp(v, 1)
        return _scalar_or_array((1.0 - p) * s**2 + p * (1.0 - p) * m**2)

    def range95_um(self, v: float) -> tuple[float, float]:
        """The paper's 95 % range of a moving step at v: mean ± 1.96 SD (µm)."""
        m, s = self.mean(v), self.sd(v)
        return (m - 1.96 * s, m + 1.96 * s)

    # -- adaptation ----------------------------------------------------------------------
    def scaled(self, gain: float) -> "StepModel":
        """The same model with every step multiplied by ``gain`` (> 0): mean and SD scale."""
        if not (math.isfinite(gain) and gain > 0.0):
            raise CalibrationError(f"gain = {gain!r}: expected a finite value > 0")
        return StepModel(
            voltages_v=self.voltages_v,
            mean_um=tuple(m * gain for m in self.mean_um),
            sd_um=tuple(s * gain for s in self.sd_um),
            stall_probability=self.stall_probability,
            axis=self.axis,
        )

    def _weights(self, v: float) -> dict[int, float]:
        """Interpolation weights of the rows that define the model at v (row index -> weight)."""
        idx = [i for i, x in enumerate(self.voltages_v) if (x > 0) == (v > 0)]
        idx.sort(key=lambda i: abs(self.voltages_v[i]))
        mags = [abs(self.voltages_v[i]) for i in idx]
        a = abs(v)
        if a <= mags[0]:
            return {idx[0]: 1.0}
        if a >= mags[-1]:
            return {idx[-1]: 1.0}
        k = int(np.searchsorted(mags, a)) - 1
        t = (a - mags[k]) / (mags[k + 1] - mags[k])
        return {idx[k]: 1.0 - t, idx[k + 1]: t}

    def updated(
        self,
        v: float,
        observed_step_um: float,
        weight: float = 0.05,
        stall_threshold_um: float = 0.005,
        measurement_variance_um2: float = 0.0,
    ) -> "StepModel":
        """A new model nudged toward one observed pulse at v (exponential forgetting).

        A step smaller in magnitude than ``stall_threshold_um`` counts as a stall and moves only
        the stall probability; otherwise the mean moves by ``weight`` × (observed − mean) and the
        variance by ``weight`` × ((observed − mean)² − measurement variance − variance), shared
        between the two rows that bracket v in proportion to their interpolation weights.
        Voltages inside the dead band leave the model unchanged.
        """
        if not 0.0 < weight <= 1.0:
            raise CalibrationError(f"weight = {weight!r}: expected a value in (0, 1]")
        if v == 0.0 or self.mean(v) == 0.0:
            return self
        stalled = abs(observed_step_um) < stall_threshold_um
        m_v, s_v, p_v = self.mean(v), self.sd(v), self.stall(v)
        means, sds, stalls = list(self.mean_um), list(self.sd_um), list(self.stall_probability)
        for i, w in self._weights(v).items():
            a = weight * w
            # Keep a floor above 0 and below 1 so the log-linear interpolation stays defined.
            stalls[i] = min(max(stalls[i] + a * ((1.0 if stalled else 0.0) - p_v), 0.0), 0.99)
            if stalled:
                continue
            innovation = observed_step_um - m_v
            new_mean = means[i] + a * innovation
            # Never let an update flip a row's sign: that would be positive feedback.
            means[i] = new_mean if new_mean * means[i] > 0 else means[i] * 0.5
            var = sds[i] ** 2 + a * (innovation**2 - measurement_variance_um2 - s_v**2)
            sds[i] = math.sqrt(max(var, 0.0))
        return StepModel(self.voltages_v, tuple(means), tuple(sds), tuple(stalls), self.axis)


@dataclass(frozen=True)
class OnlineGainEstimator:
    """Follows a common gain on every step (drift), from observed moving pulses.

    ``gain`` is an exponentially weighted least-squares estimate of observed / characterised
    step: g ← g + w·m·(s − g·m) / m̄² per moving pulse, where m is the characterised mean at the
    commanded voltage, s the observed step and m̄² a running mean of m² (so a small step counts
    less than a large one, as its relative noise is larger). Stalls (|s| below the threshold)
    are skipped: they say nothing about the gain. So are pulses whose characterised mean is
    below ``min_step_um``: at the smallest voltages a stall and a short step cannot be told
    apart through the measurement noise, and either way of guessing biases the gain.

    Attributes:
        gain: current estimate (dimensionless, starts at 1).
        weight: forgetting weight per pulse (0..1]; 0.05 follows drift over ~20 pulses.
        stall_threshold_um: a smaller observed |step| counts as a stall.
        min_step_um: pulses with a smaller characterised |mean| are not used.
        mean_m2_um2: running mean of m², µm² (0 before the first observation).
    """

    gain: float = 1.0
    weight: float = 0.05
    stall_threshold_um: float = 0.005
    min_step_um: float = 0.1
    mean_m2_um2: float = 0.0

    def observe(self, model: StepModel, v: float, observed_step_um: float) -> "OnlineGainEstimator":
        """The estimator after one pulse at v that moved the axis by ``observed_step_um`` µm."""
        m = float(model.mean(v))
        if abs(m) < max(self.min_step_um, 1e-12) or abs(observed_step_um) < self.stall_threshold_um:
            return self
        w = self.weight
        m2 = m * m if self.mean_m2_um2 == 0.0 else (1 - w) * self.mean_m2_um2 + w * m * m
        g = self.gain + w * m * (observed_step_um - self.gain * m) / m2
        # A gain outside [0.2, 5] is a fault of the measurement, not drift: clamp it.
        g = min(max(g, 0.2), 5.0)
        return replace(self, gain=g, mean_m2_um2=m2)

    def model(self, base: StepModel) -> StepModel:
        """``base`` scaled by the current gain."""
        return base.scaled(self.gain)
