"""Characterisation of the piezo axes (Section 3.1): displacement per pulse, per voltage.

The paper pulsed each drive voltage many times in step mode (10 ms on, 20 ms off) and
summarised the displacement per pulse by its mean μ and SD σ, with μ ± 1.96σ as the 95 % range
(Table 1). Here that procedure is a pure planner (:class:`CharacterizationPlanner`: readings in,
the next pulse out); ``daemon.procedures.CharacterizeProcedure`` drives it, in the daemon over the
wire or in lock-step with ``run_procedure``.

Plan. Per axis, the voltages are taken in (−v, +v) pairs. Pulses go in blocks of ``block`` in
one direction; before each block the direction is chosen *toward the starting position* (while
both voltages of the pair still need pulses), so the stage oscillates about the start instead
of walking off along the travel even though the two directions step differently. After each
pair, unrecorded return pulses bring the axis back near the start. A pulse that ends on a
travel limit is not recorded (its displacement was cut short); unrecorded pulses then bring the
axis back toward the start before recording resumes.

Estimation under encoder quantisation. The scale reads integer counts of q = 20 nm while the
smallest steps are ~40 nm ± 20 nm, so each per-pulse displacement is measured as a count
difference q·k. With the sub-count phase effectively uniform (true whenever σ ≳ q/2, as it is
for every row of Table 1), for a moving pulse of true displacement d:

    E[q·k | d] = d                      (no bias: the readings telescope)
    Var[q·k]   = σ² + q²/6              (two readings, each with quantisation variance q²/12)

so the mean needs no correction and the SD is corrected as σ² = s² − q²/6. Measuring runs of
k pulses between reads would shrink the quantisation term further but loses the per-pulse
distribution (histograms, stalls); since every pulse returns a reading anyway, per-pulse
differences with the variance correction are used.

Stalls. The motor can stall (zero displacement) at the smallest voltages. A stalled pulse reads
k = 0 exactly, but so does a moving pulse that did not cross a count boundary (probability
1 − |d|/q for |d| < q). The result therefore reports two views per voltage:

- *raw*: mean and SD of all recorded pulses (stalls included, SD quantisation-corrected), the
  fraction of zero-count pulses — what a naive Table 1 would show;
- *moving*: a three-moment fit of the mixture "stall with probability p, else Normal(μ, σ)"
  seen through the quantiser, solving
      P(k = 0) = p + (1 − p)·P₀(μ, σ),  E[q·k] = (1 − p)·μ,  E[(q·k)²] = (1 − p)(μ² + σ² + q²/6)
  with P₀(μ, σ) = E[max(0, 1 − |d|/q)], d ~ Normal(μ, σ), by fixed-point iteration.
  μ, σ and p = ``stall_fraction`` are the parameters of a step model (``to_step_model``).

Everything here is pure: no clock, no sockets; the runner only calls stage methods.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np

from daemon import paper
from daemon.errors import CalibrationError

__all__ = [
    "AXES",
    "CharacterizationPlan",
    "CharacterizationPlanner",
    "CharacterizationResult",
    "PlannedPulse",
    "VoltageStats",
    "estimate_voltage_stats",
    "paper_plan",
]

AXES = ("x", "y")
#: two-sided 95 % quantile of the normal distribution, as in the paper
Z95 = 1.96


def _paper_voltages(axis: str) -> tuple[float, ...]:
    return tuple(sorted(paper.TABLE1[axis]))


@dataclass(frozen=True)
class CharacterizationPlan:
    """What to pulse.

    Attributes:
        voltages: per axis ("x", "y"), the drive voltages to characterise, each non-zero in
            [−1, 1]. Default: Table 1's eight voltages per axis.
        repetitions: recorded pulses per voltage (the paper used 50 and 200).
        block: pulses in one direction before the direction is chosen again (≥ 1).
        return_voltage: |voltage| of the unrecorded return pulses after each pair (0 = none).
        max_return_pulses: bound on the return pulses after each pair.
        axes: which axes to characterise, in order.
    """

    voltages: Mapping[str, tuple[float, ...]] = field(
        default_factory=lambda: MappingProxyType({a: _paper_voltages(a) for a in AXES})
    )
    repetitions: int = 50
    block: int = 10
    return_voltage: float = 1.0
    max_return_pulses: int = 200
    axes: tuple[str, ...] = AXES

    def __post_init__(self) -> None:
        if not isinstance(self.repetitions, int) or self.repetitions < 2:
            raise CalibrationError(f"repetitions={self.repetitions!r}: expected an integer ≥ 2")
        if not isinstance(self.block, int) or self.block < 1:
            raise CalibrationError(f"block={self.block!r}: expected an integer ≥ 1")
        if not (0.0 <= self.return_voltage <= 1.0):
            raise CalibrationError(f"return_voltage={self.return_voltage!r}: expected within [0, 1]")
        if not isinstance(self.max_return_pulses, int) or self.max_return_pulses < 0:
            raise CalibrationError(f"max_return_pulses={self.max_return_pulses!r}: expected an integer ≥ 0")
        if not self.axes or any(a not in AXES for a in self.axes) or len(set(self.axes)) != len(self.axes):
            raise CalibrationError(f"axes={self.axes!r}: expected distinct names from {AXES}")
        frozen = {}
        for axis in self.axes:
            if axis not in self.voltages:
                raise CalibrationError(f"voltages: no entry for axis {axis!r}")
            vs = tuple(float(v) for v in self.voltages[axis])
            if not vs:
                raise CalibrationError(f"voltages.{axis}: expected at least one voltage")
            for v in vs:
                if not math.isfinite(v) or v == 0.0 or abs(v) > 1.0:
                    raise CalibrationError(f"voltages.{axis}: {v!r} is not a non-zero voltage in [-1, 1]")
            if len(set(vs)) != len(vs):
                raise CalibrationError(f"voltages.{axis}: {vs!r} has duplicates")
            frozen[axis] = tuple(sorted(vs))
        object.__setattr__(self, "voltages", MappingProxyType(frozen))

    @property
    def recorded_pulses(self) -> int:
        """Number of recorded pulses the plan asks for (return pulses not included)."""
        return self.repetitions * sum(len(self.voltages[a]) for a in self.axes)


def paper_plan(repetitions: int = 50, **kwargs: Any) -> CharacterizationPlan:
    """The paper's procedure: Table 1's voltages on both axes, ``repetitions`` pulses each."""
    return CharacterizationPlan(repetitions=repetitions, **kwargs)


@dataclass(frozen=True)
class PlannedPulse:
    """One pulse to apply: drive voltages (paper units) and whether its displacement counts."""

    vx: float
    vy: float
    #: the (axis, voltage) this pulse characterises, or None for an unrecorded return pulse
    record: tuple[str, float] | None


class _Reading(Protocol):
    counts: tuple[int, int]
    at_min: tuple[bool, bool]
    at_max: tuple[bool, bool]


def _pairs(voltages: Sequence[float]) -> list[tuple[float, ...]]:
    """Group voltages into (−v, +v) pairs by rank of |v| (smallest first); leftovers alone."""
    neg = sorted((v for v in voltages if v < 0), key=abs)
    pos = sorted(v for v in voltages if v > 0)
    groups: list[tuple[float, ...]] = []
    for i in range(max(len(neg), len(pos))):
        groups.append(tuple(g[i] for g in (neg, pos) if i < len(g)))
    return groups


class CharacterizationPlanner:
    """The Section 3.1 procedure as a deterministic stepper: readings in, pulses out.

    Usage (what ``daemon.procedures.CharacterizeProcedure`` does, step by step)::

        planner = CharacterizationPlanner(plan, um_per_count)
        planner.start(stage.read())
        while (cmd := planner.next_command()) is not None:
            planner.observe(stage.pulse(cmd.vx, cmd.vy))
        result = planner.result()

    It holds its own state (counts recorded so far) but does no I/O and reads no clock.
    """

    def __init__(self, plan: CharacterizationPlan, um_per_count: float = paper.ENCODER_UM_PER_COUNT):
        if not (math.isfinite(um_per_count) and um_per_count > 0):
            raise CalibrationError(f"um_per_count={um_per_count!r}: expected a positive number")
        self.plan = plan
        self.um_per_count = float(um_per_count)
        self._steps: dict[tuple[str, float], list[int]] = {
            (a, v): [] for a in plan.axes for v in plan.voltages[a]
        }
        self._limited: dict[tuple[str, float], int] = {k: 0 for k in self._steps}
        self._groups = [(a, g) for a in plan.axes for g in _pairs(plan.voltages[a])]
        self._group_index = 0
        self._block_left = 0
        self._block_voltage = 0.0
        self._returning = False
        self._return_pulses = 0
        self._recover_left = 0
        self._recover_v = 0.0
        self._start_counts: tuple[int, int] | None = None
        self._last: _Reading | None = None
        self._pending: PlannedPulse | None = None
        self.return_pulses_total = 0

    # -- stepping -------------------------------------------------------------------------
    @property
    def started(self) -> bool:
        return self._start_counts is not None

    def start(self, reading: _Reading) -> None:
        """Begin from the stage's current reading; its position is the one to return toward."""
        self._start_counts = tuple(reading.counts)  # type: ignore[assignment]
        self._last = reading

    def _axis_offset_counts(self, axis: str) -> int:
        i = AXES.index(axis)
        assert self._last is not None and self._start_counts is not None
        return int(self._last.counts[i]) - int(self._start_counts[i])

    def _command(self, axis: str, v: float, record: bool) -> PlannedPulse:
        vx, vy = (v, 0.0) if axis == "x" else (0.0, v)
        return PlannedPulse(vx=vx, vy=vy, record=(axis, v) if record else None)

    def next_command(self) -> PlannedPulse | None:
        """The next pulse to apply, or None when the plan is complete."""
        if self._start_counts is None:
            raise CalibrationError("characterisation: start(reading) must be called first")
        if self._pending is not None:
            raise CalibrationError("characterisation: observe(reading) the previous pulse first")
        plan = self.plan
        while self._group_index < len(self._groups):
            axis, group = self._groups[self._group_index]
            if self._recover_left > 0:
                # After a pulse cut short by a travel limit: unrecorded pulses back toward the
                # start, so the next recorded pulses have room.
                off = self._axis_offset_counts(axis)
                if abs(off) * self.um_per_count > 2.0:
                    self._recover_left -= 1
                    self.return_pulses_total += 1
                    self._pending = self._command(axis, -math.copysign(self._recover_v, off), False)
                    return self._pending
                self._recover_left = 0
            if self._returning:
                off = self._axis_offset_counts(axis)
                if (
                    plan.return_voltage > 0
                    and self._return_pulses < plan.max_return_pulses
                    and abs(off) * self.um_per_count > 2.0  # near enough: within a couple of µm
                ):
                    self._return_pulses += 1
                    self.return_pulses_total += 1
                    self._pending = self._command(axis, -math.copysign(plan.return_voltage, off), False)
                    return self._pending
                self._returning = False
                self._group_index += 1
                continue
            remaining = {v: plan.repetitions - len(self._steps[(axis, v)]) for v in group}
            if self._block_left <= 0 or remaining.get(self._block_voltage, 0) <= 0:
                open_v = [v for v in group if remaining[v] > 0]
                if not open_v:
                    self._returning = True
                    self._return_pulses = 0
                    continue
                if len(open_v) == 1:
                    v = open_v[0]
                else:
                    # Toward the start: a positive offset asks for the negative voltage.
                    off = self._axis_offset_counts(axis)
                    want_negative = off > 0 or (off == 0 and self._block_voltage > 0)
                    v = min(open_v) if want_negative else max(open_v)
                self._block_voltage = v
                self._block_left = min(plan.block, remaining[v])
            self._block_left -= 1
            self._pending = self._command(axis, self._block_voltage, True)
            return self._pending
        return None

    def observe(self, reading: _Reading) -> None:
        """Take the reading after the pulse from :meth:`next_command`."""
        cmd, self._pending = self._pending, None
        if cmd is None:
            raise CalibrationError("characterisation: observe() without a pulse from next_command()")
        prev, self._last = self._last, reading
        if cmd.record is None:
            return
        axis, v = cmd.record
        i = AXES.index(axis)
        assert prev is not None
        if reading.at_min[i] or reading.at_max[i]:
            # Cut short by the end of travel: not a sample of the motor's step.
            self._limited[(axis, v)] += 1
            self._block_left = 0
            self._recover_left = max(self.plan.max_return_pulses, 1)
            self._recover_v = max(self.plan.return_voltage, abs(v))
            # Do not count it; the planner will ask for another pulse at this voltage, but
            # bound the retries so a stage parked at a limit cannot loop forever.
            if self._limited[(axis, v)] > self.plan.repetitions:
                raise CalibrationError(
                    f"characterisation of {axis} at {v:+.3g} V: the stage keeps hitting the end of "
                    "travel; move it away from the limit first"
                )
            return
        self._steps[(axis, v)].append(int(reading.counts[i]) - int(prev.counts[i]))

    @property
    def done(self) -> bool:
        return self._group_index >= len(self._groups)

    def result(self) -> CharacterizationResult:
        """The characterisation from all recorded pulses (the plan must be complete)."""
        if not self.done:
            raise CalibrationError("characterisation: the plan is not complete")
        return CharacterizationResult.from_counts(
            {k: tuple(v) for k, v in self._steps.items()},
            um_per_count=self.um_per_count,
            limited={k: n for k, n in self._limited.items()},
            return_pulses=self.return_pulses_total,
        )


# -- estimation --------------------------------------------------------------------------------
def _p_zero_moving(mean_um: float, sd_um: float, q_um: float) -> float:
    """P(count difference = 0 | the stage moved d ~ Normal(mean, sd)) for a uniform grid phase.

    E[max(0, 1 − |d|/q)], by quadrature over the triangle's support [−q, q].
    """
    t = np.linspace(-q_um, q_um, 401)
    w = 1.0 - np.abs(t) / q_um
    if sd_um <= 1e-12:
        return float(max(0.0, 1.0 - abs(mean_um) / q_um))
    pdf = np.exp(-0.5 * ((t - mean_um) / sd_um) ** 2) / (sd_um * math.sqrt(2 * math.pi))
    f = w * pdf
    return float(np.sum((f[1:] + f[:-1]) * 0.5 * np.diff(t)))


@dataclass(frozen=True)
class VoltageStats:
    """Displacement per pulse at one drive voltage on one axis (µm per 30 ms pulse).

    Attributes:
        axis: "x" or "y".
        voltage: drive voltage (paper units).
        n: recorded pulses.
        mean_um, sd_um: mean and SD of the moving pulses (stalls removed, SD corrected for
            quantisation) — the parameters of a step model.
        stall_fraction: estimated probability that a pulse does not move at all.
        raw_mean_um, raw_sd_um: mean and SD over all pulses, stalls included (SD corrected for
            quantisation) — what a plain average over the pulses gives.
        zero_fraction: fraction of pulses that read no change of the scale.
        mean_se_um: standard error of mean_um (µm), from the raw spread.
    """

    axis: str
    voltage: float
    n: int
    mean_um: float
    sd_um: float
    stall_fraction: float
    raw_mean_um: float
    raw_sd_um: float
    zero_fraction: float
    mean_se_um: float

    @property
    def low_um(self) -> float:
        """Lower end of the 95 % range μ − 1.96σ (µm)."""
        return self.mean_um - Z95 * self.sd_um

    @property
    def high_um(self) -> float:
        """Upper end of the 95 % range μ + 1.96σ (µm)."""
        return self.mean_um + Z95 * self.sd_um

    @property
    def sd_se_um(self) -> float:
        """Approximate standard error of sd_um (µm), normal theory: σ/√(2(n−1))."""
        return self.sd_um / math.sqrt(2.0 * max(self.n - 1, 1))


def estimate_voltage_stats(
    axis: str, voltage: float, counts: Sequence[int], um_per_count: float, *, max_iterations: int = 100
) -> VoltageStats:
    """Estimate :class:`VoltageStats` from per-pulse count differences (see the module doc).

    Args:
        axis: "x" or "y".
        voltage: the drive voltage the pulses used.
        counts: per-pulse count differences, length n ≥ 2.
        um_per_count: the scale's resolution q (µm).
    """
    k = np.asarray(counts, dtype=float)
    n = int(k.size)
    if n < 2:
        raise CalibrationError(f"{axis} at {voltage:+.3g} V: need at least 2 pulses, got {n}")
    q = float(um_per_count)
    d = k * q
    m1 = float(d.mean())
    m2 = float(np.mean(d**2))
    quant_var = q * q / 6.0
    raw_var = float(d.var(ddof=1)) - quant_var
    raw_sd = math.sqrt(max(raw_var, 0.0))
    z = float(np.mean(k == 0))

    # Fixed point for (p, μ, σ): start from "all zero readings are stalls". p is *not* clipped
    # at 0 inside the fit: on a row without stalls it scatters around 0, and clipping it would
    # bias μ up and σ down (by ~0.3 standard errors on Table 1's rows). Only the reported stall
    # fraction is clipped to [0, 1).
    def moments(p: float) -> tuple[float, float]:
        mean = m1 / (1.0 - p)
        n_moving = max(n * (1.0 - p), 2.0)
        # m2 is a population moment; n/(n−1) makes the variance unbiased, as ddof=1 would.
        var = (m2 / (1.0 - p) - mean * mean) * n_moving / (n_moving - 1.0) - quant_var
        return mean, math.sqrt(max(var, 0.0))

    p = z
    for _ in range(max_iterations):
        if p >= 1.0 - 1e-9:
            break
        mean, sd = moments(p)
        p0 = _p_zero_moving(mean, sd, q)
        p_new = 0.0 if p0 >= 1.0 else min(max((z - p0) / (1.0 - p0), -0.5), z)
        if abs(p_new - p) < 1e-10:
            p = p_new
            break
        p = p_new
    if p >= 1.0 - 1e-9:
        mean, sd, p = 0.0, 0.0, 1.0
    else:
        mean, sd = moments(p)  # consistent with the final p
    return VoltageStats(
        axis=axis,
        voltage=float(voltage),
        n=n,
        mean_um=float(mean),
        sd_um=float(sd),
        stall_fraction=float(min(max(p, 0.0), 1.0)),
        raw_mean_um=m1,
        raw_sd_um=raw_sd,
        zero_fraction=z,
        mean_se_um=float(d.std(ddof=1) / math.sqrt(n)),
    )


@dataclass(frozen=True)
class CharacterizationResult:
    """A Table 1-like characterisation: per axis, per voltage, displacement per pulse.

    Attributes:
        stats: per axis, the :class:`VoltageStats` rows in increasing voltage.
        counts: per (axis, voltage), the recorded per-pulse count differences (for plots and
            re-analysis).
        um_per_count: the scale resolution the counts are in (µm).
        limited: per (axis, voltage), pulses not recorded because they ended on a limit.
        return_pulses: unrecorded return pulses the run used.
    """

    stats: Mapping[str, tuple[VoltageStats, ...]]
    counts: Mapping[tuple[str, float], tuple[int, ...]]
    um_per_count: float
    limited: Mapping[tuple[str, float], int] = field(default_factory=lambda: MappingProxyType({}))
    return_pulses: int = 0

    @classmethod
    def from_counts(
        cls,
        counts: Mapping[tuple[str, float], Sequence[int]],
        um_per_count: float,
        limited: Mapping[tuple[str, float], int] | None = None,
        return_pulses: int = 0,
    ) -> CharacterizationResult:
        """Estimate every row from per-pulse count differences keyed by (axis, voltage)."""
        frozen_counts = {(str(a), float(v)): tuple(int(c) for c in cs) for (a, v), cs in counts.items()}
        stats: dict[str, list[VoltageStats]] = {}
        for (axis, v), cs in sorted(frozen_counts.items()):
            if axis not in AXES:
                raise CalibrationError(f"counts: unknown axis {axis!r}, expected one of {AXES}")
            stats.setdefault(axis, []).append(estimate_voltage_stats(axis, v, cs, um_per_count))
        return cls(
            stats=MappingProxyType({a: tuple(rows) for a, rows in stats.items()}),
            counts=MappingProxyType(frozen_counts),
            um_per_count=float(um_per_count),
            # Every recorded (axis, voltage) gets an entry, so equal runs compare equal.
            limited=MappingProxyType({k: int((limited or {}).get(k, 0)) for k in sorted(frozen_counts)}),
            return_pulses=int(return_pulses),
        )

    @property
    def axes(self) -> tuple[str, ...]:
        return tuple(a for a in AXES if a in self.stats)

    def row(self, axis: str, voltage: float) -> VoltageStats:
        """The row for (axis, voltage); KeyError naming both if absent."""
        for r in self.stats.get(axis, ()):
            if math.isclose(r.voltage, voltage, abs_tol=1e-9):
                return r
        raise KeyError(f"no characterisation row for axis {axis!r} at {voltage!r} V")

    def displacements_um(self, axis: str, voltage: float) -> np.ndarray:
        """Per-pulse measured displacements (µm) at (axis, voltage), shape (n,)."""
        r = self.row(axis, voltage)
        return np.asarray(self.counts[(axis, r.voltage)], dtype=float) * self.um_per_count

    def table_rows(self, axis: str) -> tuple[tuple[float, float, float, float], ...]:
        """(voltage, mean_um, sd_um, stall_fraction) per voltage: StepModel.from_table's rows."""
        return tuple((r.voltage, r.mean_um, r.sd_um, r.stall_fraction) for r in self.stats[axis])

    def to_step_model(self, axis: str) -> Any:
        """A StepModel for one axis from this characterisation (``StepModel.from_table``)."""
        from daemon.control.steps import StepModel  # the step model module is optional here

        if axis not in self.stats:
            raise KeyError(f"axis {axis!r} was not characterised (have {self.axes})")
        return StepModel.from_table(self.table_rows(axis), axis=axis)

    def to_rule_table(self, axis: str, tolerance_um: float = paper.TOLERANCE_UM) -> Any:
        """Table 2-like rules for one axis derived from these 95 % ranges
        (``RuleTable.from_step_model``; needs four voltages per direction)."""
        from daemon.control.rules import RuleTable

        return RuleTable.from_step_model(self.to_step_model(axis), tolerance_um)

    def to_step_models(self) -> dict[str, Any]:
        """StepModels for every characterised axis, keyed by axis name."""
        return {a: self.to_step_model(a) for a in self.axes}
