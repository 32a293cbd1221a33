"""The paper's rule-based controller (Sections 3.2-3.3, Table 2) and its compensating voltage.

Per axis, with E = target − current position (µm) and thresholds P1 < … < P8:

    E < P1            → −1.0 V
    Pi ≤ E < Pi+1     → Vi        (i = 1 … 7)
    E ≥ P8            → +1.0 V

(V8 is printed in Table 2 but the rules never select it: E ≥ P8 gives +1.0 V, which is V8.)

When friction stalls the axis, the published controller adds a "compensating voltage" so that
it moves again: :class:`Compensator` raises the magnitude step by step while pulses at a
non-zero voltage leave the encoder unchanged, and resets once the axis moves.

Pure: numbers in, numbers and frozen dataclasses out.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

from daemon import paper
from daemon.control.steps import StepModel
from daemon.errors import ConfigError

__all__ = ["RuleTable", "Compensator"]

_N = 8
# Module-level alias: inside RuleTable the name ``paper`` is the classmethod.
_TOLERANCE_UM = paper.TOLERANCE_UM


@dataclass(frozen=True)
class RuleTable:
    """Error (µm) → drive voltage, by thresholds, exactly as the paper's Table 2.

    Attributes:
        thresholds_um: P1 … P8, strictly increasing, µm.
        voltages: V1 … V8, non-decreasing, within [-1, 1] (drive units).
        below_v: voltage for E < P1 (the paper: −1.0 V).
        above_v: voltage for E ≥ P8 (the paper: +1.0 V).
    """

    thresholds_um: tuple[float, ...]
    voltages: tuple[float, ...]
    below_v: float = paper.TABLE2_BELOW_P1_V
    above_v: float = paper.TABLE2_ABOVE_P8_V

    def __post_init__(self) -> None:
        object.__setattr__(self, "thresholds_um", tuple(float(p) for p in self.thresholds_um))
        object.__setattr__(self, "voltages", tuple(float(v) for v in self.voltages))
        p, v = self.thresholds_um, self.voltages
        if len(p) != _N:
            raise ConfigError(f"thresholds_um = {p!r}: expected {_N} values P1..P8")
        if len(v) != _N:
            raise ConfigError(f"voltages = {v!r}: expected {_N} values V1..V8")
        if not all(math.isfinite(x) for x in (*p, *v, self.below_v, self.above_v)):
            raise ConfigError(f"rule table {p!r} / {v!r}: expected finite numbers")
        if any(b <= a for a, b in zip(p, p[1:])):
            raise ConfigError(f"thresholds_um = {p!r}: expected strictly increasing P1 < ... < P8")
        allv = (self.below_v, *v, self.above_v)
        if any(b < a for a, b in zip(allv, allv[1:])):
            raise ConfigError(f"voltages = {v!r} (below_v {self.below_v!r}, above_v {self.above_v!r}): expected non-decreasing")
        if any(abs(x) > 1.0 for x in allv):
            raise ConfigError(f"voltages = {allv!r}: expected values within [-1.0, 1.0]")

    @classmethod
    def paper(cls, axis: str) -> "RuleTable":
        """Table 2 for ``axis`` ("x" or "y")."""
        if axis not in paper.TABLE2_THRESHOLDS_UM:
            raise ConfigError(f"axis = {axis!r}: expected one of {sorted(paper.TABLE2_THRESHOLDS_UM)!r}")
        return cls(paper.TABLE2_THRESHOLDS_UM[axis], paper.TABLE2_VOLTAGES[axis])

    def voltage(self, error_um: float) -> float:
        """Drive voltage for the error E = target − position (µm)."""
        if not math.isfinite(error_um):
            raise ConfigError(f"error_um = {error_um!r}: expected a finite number")
        # bisect_right counts thresholds <= E: 0 → E < P1, i → Pi <= E < Pi+1, 8 → E >= P8.
        i = bisect.bisect_right(self.thresholds_um, error_um)
        if i == 0:
            return self.below_v
        if i == _N:
            return self.above_v
        return self.voltages[i - 1]

    @property
    def smallest_voltages(self) -> tuple[float, float]:
        """(negative, positive) non-zero voltages closest to zero (the paper: V3 and V5)."""
        allv = (self.below_v, *self.voltages, self.above_v)
        neg = max((x for x in allv if x < 0), default=self.below_v)
        pos = min((x for x in allv if x > 0), default=self.above_v)
        return neg, pos

    @classmethod
    def from_step_model(
        cls,
        model: StepModel,
        tolerance_um: float = _TOLERANCE_UM,
        voltages_v: Sequence[float] | None = None,
        z: float = 1.96,
    ) -> "RuleTable":
        """Derive thresholds from the characterised 95 % ranges (the paper chose them by hand).

        Derivation. Per direction take four voltages sorted by |v|: u1 < u2 < u3 < u4 (u4 is the
        saturation voltage used beyond the last threshold, the paper's ±1.0 V). The band around
        the target is P4 = −tolerance, P5 = +tolerance (0 V inside). Then each voltage is used
        until the error exceeds the far end of its own 95 % range, mean + z·SD in the direction
        of motion: beyond that, the voltage would fall short 97.5 % of the time, so the next
        larger one takes over. On the positive side

            P6 = mean(u1) + z·sd(u1),  P7 = mean(u2) + z·sd(u2),  P8 = mean(u3) + z·sd(u3),

        with V5 = u1, V6 = u2, V7 = u3, V8 = above_v = u4, and mirrored on the negative side
        (P3 = mean(−u1) − z·sd(−u1), …; V1..V3 = −u3, −u2, −u1, below_v = −u4). With Table 1
        this gives X: P3 = −0.104, P6 = 0.080 (the paper: −0.11, 0.08) and Y: P3 = −0.098,
        P6 = 0.073 (−0.09, 0.08); the paper's outer thresholds are looser than the rule
        (it switches to larger voltages later than strictly needed, by hand).

        Args:
            model: the axis' characterised steps.
            tolerance_um: half-width of the 0 V band, µm.
            voltages_v: the eight non-zero voltages to use (four per sign); default: the model's
                own table voltages, which must then be four per sign.
            z: range half-width in SDs (1.96 for the paper's 95 % range).
        """
        if not tolerance_um > 0:
            raise ConfigError(f"tolerance_um = {tolerance_um!r}: expected a value > 0")
        vs = tuple(model.voltages_v if voltages_v is None else (float(v) for v in voltages_v))
        pos = sorted(v for v in vs if v > 0)
        neg = sorted((v for v in vs if v < 0), reverse=True)  # by |v| ascending
        if len(pos) != 4 or len(neg) != 4:
            raise ConfigError(f"voltages_v = {vs!r}: expected four positive and four negative voltages")
        far_pos = [float(model.mean(u)) + z * float(model.sd(u)) for u in pos[:3]]
        far_neg = [float(model.mean(u)) - z * float(model.sd(u)) for u in neg[:3]]
        thresholds = (far_neg[2], far_neg[1], far_neg[0], -tolerance_um, tolerance_um, *far_pos)
        voltages = (neg[2], neg[1], neg[0], 0.0, pos[0], pos[1], pos[2], pos[3])
        try:
            return cls(thresholds, voltages, below_v=neg[3], above_v=pos[3])
        except ConfigError as exc:
            raise ConfigError(f"derived rule table from {model.axis or 'step model'!r} with tolerance {tolerance_um} µm: {exc}") from exc

    def with_band(self, band_um: float) -> "RuleTable":
        """The same table with the 0 V band P4/P5 set to ∓band_um (µm)."""
        p = list(self.thresholds_um)
        p[3], p[4] = -band_um, band_um
        return replace(self, thresholds_um=tuple(p))


@dataclass(frozen=True)
class Compensator:
    """The compensating voltage for a stalled axis, as a pure state machine.

    After ``after_stalls`` consecutive pulses at a non-zero voltage that left the encoder
    unchanged, the magnitude of the next non-zero command is raised by ``step_v``, and by another
    ``step_v`` after each further such pulse, up to ``limit_v`` extra; the first pulse that moves
    the axis resets it. A 0 V command (hold) changes nothing.

    Attributes:
        step_v: increase per stalled pulse (drive units).
        limit_v: largest total extra magnitude (drive units).
        after_stalls: consecutive stalled pulses before the first increase (>= 1).
        extra_v: current extra magnitude (state).
        stalls: consecutive stalled pulses so far (state).
    """

    step_v: float = 0.05
    limit_v: float = 0.3
    after_stalls: int = 1
    extra_v: float = 0.0
    stalls: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.step_v) and self.step_v >= 0):
            raise ConfigError(f"step_v = {self.step_v!r}: expected a value >= 0")
        if not (math.isfinite(self.limit_v) and 0 <= self.limit_v <= 2.0):
            raise ConfigError(f"limit_v = {self.limit_v!r}: expected a value in [0, 2]")
        if not (isinstance(self.after_stalls, int) and self.after_stalls >= 1):
            raise ConfigError(f"after_stalls = {self.after_stalls!r}: expected an integer >= 1")

    def next(self, voltage_v: float, moved: bool) -> "Compensator":
        """State after a pulse commanded at ``voltage_v`` that did (``moved``) or did not move."""
        if moved:
            return replace(self, extra_v=0.0, stalls=0)
        if voltage_v == 0.0:
            return self
        stalls = self.stalls + 1
        extra = self.extra_v
        if stalls >= self.after_stalls:
            extra = min(extra + self.step_v, self.limit_v)
        return replace(self, extra_v=extra, stalls=stalls)

    def apply(self, voltage_v: float) -> float:
        """``voltage_v`` with the compensating voltage added to its magnitude, within [-1, 1]."""
        if voltage_v == 0.0 or self.extra_v == 0.0:
            return voltage_v
        return math.copysign(min(abs(voltage_v) + self.extra_v, 1.0), voltage_v)

    def reset(self) -> "Compensator":
        """No compensation, as after motion."""
        return replace(self, extra_v=0.0, stalls=0)
