"""Pulse-voltage controllers for one axis, behind one small interface, selectable by name.

Every controller answers two questions about the error E = target − position (µm), given an
estimate ``error_um`` and its standard deviation ``error_sd_um`` (0 for "taken as exact", the
paper's reading of the encoder):

- ``done(error_um, error_sd_um)`` — may the axis stop here? (its :class:`StopRule`)
- ``choose(error_um, error_sd_um)`` — drive voltage of the next pulse, in [-1, 1]; 0.0 when
  done, and 0.0 ("hold and measure again") when the estimate is inside the band the controller
  aims for but not yet certain enough to stop.

Controllers (``make_controller(name, ...)``):

- ``paper``  — Table 2 (:class:`~daemon.control.rules.RuleTable`), stopping as published
  (|E| ≤ tolerance) or on a confidence rule.
- ``greedy`` — the voltage, from a fine grid over [-1, 1], that maximises the chance of landing
  inside the aim band with this pulse, from the step model (stalls included); where no voltage
  has a useful chance, the one minimising the expected |error| after the pulse.
- ``dp``     — value iteration over a discretised error grid: the voltage minimising the
  expected number of pulses to land inside the aim band. Solved once per step model and band
  (:meth:`DPPolicy.solve`, ~1 s); each decision is a table look-up.

The compensating voltage for repeated stalls (:class:`~daemon.control.rules.Compensator`) is
applied by the positioning loop around any of them.

Pure: numbers and frozen objects in, numbers out; no state changes between calls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.special import ndtr, ndtri

from daemon import paper
from daemon.control.rules import RuleTable
from daemon.control.steps import StepModel
from daemon.errors import ConfigError

__all__ = [
    "AxisController",
    "StopRule",
    "PaperController",
    "GreedyController",
    "DPPolicy",
    "DPController",
    "CONTROLLERS",
    "candidate_voltages",
    "make_controller",
]

CONTROLLERS = ("paper", "greedy", "dp")


def _phi(x: float) -> float:
    """Standard normal CDF (scalar)."""
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


@dataclass(frozen=True)
class StopRule:
    """When an axis may stop.

    Without ``confidence``, or for an exact estimate (SD 0): |E| ≤ ``tolerance_um`` (the paper).
    With it: the chance that the true error lies within ±tolerance, for E ~ Normal(error_um,
    error_sd_um²), is at least ``confidence``.
    """

    tolerance_um: float = paper.TOLERANCE_UM
    confidence: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tolerance_um) and self.tolerance_um > 0):
            raise ConfigError(f"tolerance_um = {self.tolerance_um!r}: expected a value > 0")
        if self.confidence is not None and not 0.5 < self.confidence < 1.0:
            raise ConfigError(f"confidence = {self.confidence!r}: expected a value in (0.5, 1) or None")

    def done(self, error_um: float, error_sd_um: float = 0.0) -> bool:
        if self.confidence is None or error_sd_um <= 0.0:
            return abs(error_um) <= self.tolerance_um
        tol = self.tolerance_um
        p_in = _phi((tol - error_um) / error_sd_um) - _phi((-tol - error_um) / error_sd_um)
        return p_in >= self.confidence

    def band_um(self, error_sd_um: float) -> float:
        """Largest |E| at which ``done`` holds for this SD (µm); 0 if it never does.

        tolerance − z·SD with z the one-sided normal quantile of the confidence: the far tail's
        share is negligible whenever the band is not (it is below 1e-9 at the default figures).
        """
        if self.confidence is None or error_sd_um <= 0.0:
            return self.tolerance_um
        return max(self.tolerance_um - float(ndtri(self.confidence)) * error_sd_um, 0.0)


class AxisController(Protocol):
    """What the positioning loop needs from a controller (per axis)."""

    name: str
    stop: StopRule

    def done(self, error_um: float, error_sd_um: float = 0.0) -> bool: ...

    def choose(self, error_um: float, error_sd_um: float = 0.0) -> float: ...


def candidate_voltages(model: StepModel, step_v: float = 0.01) -> np.ndarray:
    """Candidate drive voltages: a grid of ``step_v`` from each direction's smallest
    characterised |v| to 1.0 V, plus the table voltages themselves (shape (n,), sorted)."""
    if not 0.0 < step_v <= 0.5:
        raise ConfigError(f"voltage_step_v = {step_v!r}: expected a value in (0, 0.5]")
    out = set(float(v) for v in model.voltages_v)
    for sign, lo in ((1.0, model.min_positive_v), (-1.0, -model.min_negative_v)):
        n = int(math.floor((1.0 - lo) / step_v + 1e-9))
        out.update(round(sign * (lo + k * step_v), 6) for k in range(n + 1))
        out.add(sign * 1.0)
    return np.array(sorted(v for v in out if abs(v) <= 1.0), dtype=float)


@dataclass(frozen=True)
class PaperController:
    """Table 2 as published, with a stop rule.

    Where the rule says 0 V but the stop rule does not allow stopping (a tolerance or a
    certainty stricter than the table's ±20 nm band), the smallest voltage toward the target is
    used (V3 or V5), as the table would just outside its band.
    """

    rule_table: RuleTable
    stop: StopRule = StopRule()
    name: str = "paper"

    def done(self, error_um: float, error_sd_um: float = 0.0) -> bool:
        return self.stop.done(error_um, error_sd_um)

    def choose(self, error_um: float, error_sd_um: float = 0.0) -> float:
        if self.done(error_um, error_sd_um):
            return 0.0
        v = self.rule_table.voltage(error_um)
        if v == 0.0:
            neg, pos = self.rule_table.smallest_voltages
            v = pos if error_um > 0 else neg
        return v


@dataclass(frozen=True, eq=False)
class _Candidates:
    """Step statistics at each candidate voltage, precomputed (arrays of shape (n,))."""

    voltages_v: np.ndarray
    mean_um: np.ndarray
    sd_um: np.ndarray
    stall: np.ndarray

    @classmethod
    def of(cls, model: StepModel, voltages_v: np.ndarray) -> "_Candidates":
        v = np.asarray(voltages_v, dtype=float)
        mean = np.asarray(model.mean(v))
        keep = mean != 0.0  # dead-band voltages do nothing
        v = v[keep]
        return cls(v, np.asarray(model.mean(v)), np.asarray(model.sd(v)), np.asarray(model.stall(v)))


def _folded_mean(m: np.ndarray, s: np.ndarray) -> np.ndarray:
    """E|X| for X ~ Normal(m, s²) (s may be 0)."""
    s_safe = np.where(s > 0, s, 1.0)
    fm = s_safe * math.sqrt(2.0 / math.pi) * np.exp(-0.5 * (m / s_safe) ** 2) + m * (1.0 - 2.0 * ndtr(-m / s_safe))
    return np.where(s > 0, fm, np.abs(m))


@dataclass(frozen=True, eq=False)
class GreedyController:
    """Maximise P(|E after the pulse| ≤ aim band), stalls included.

    For a voltage v with moving step Normal(μ, sd²) and stall chance p, and E ~ Normal(ê, σ²):

        P(v) = (1 − p)·P(|N(ê − μ, σ² + sd²)| ≤ b) + p·P(|N(ê, σ²)| ≤ b)

    The voltage with the largest P is chosen; if even that is below ``min_probability`` (far
    from the target), the voltage minimising E|E after the pulse| instead, which drives toward
    the target with the largest useful step.

    Attributes:
        model: the axis' step model.
        stop: when to stop.
        aim_band_um: b, the band in which ``stop`` will accept the estimate (µm).
        voltage_step_v: spacing of the candidate voltage grid.
        min_probability: below this best P, minimise expected |error| instead.
        hold_sd_um: while the estimate's SD is above this and the estimate is inside the
            tolerance, hold (0 V) and measure again rather than pulse: a pulse's smallest step
            (tens of nm) would throw away a landing that more frames could certify. 0: never.
    """

    model: StepModel
    stop: StopRule
    aim_band_um: float
    voltage_step_v: float = 0.01
    min_probability: float = 1e-4
    hold_sd_um: float = 0.0
    name: str = "greedy"
    _c: _Candidates = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0 < self.aim_band_um <= self.stop.tolerance_um:
            raise ConfigError(f"aim_band_um = {self.aim_band_um!r}: expected a value in (0, tolerance {self.stop.tolerance_um}]")
        object.__setattr__(self, "_c", _Candidates.of(self.model, candidate_voltages(self.model, self.voltage_step_v)))

    def done(self, error_um: float, error_sd_um: float = 0.0) -> bool:
        return self.stop.done(error_um, error_sd_um)

    def landing_probability(self, error_um: float, error_sd_um: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(candidate voltages (n,), P(land inside the aim band) for each (n,))."""
        c, b = self._c, self.aim_band_um
        s = np.sqrt(error_sd_um**2 + c.sd_um**2)
        s = np.where(s > 0, s, 1e-12)
        m = error_um - c.mean_um
        p_move = ndtr((b - m) / s) - ndtr((-b - m) / s)
        if error_sd_um > 0:
            p_stay = _phi((b - error_um) / error_sd_um) - _phi((-b - error_um) / error_sd_um)
        else:
            p_stay = 1.0 if abs(error_um) <= b else 0.0
        return c.voltages_v, (1.0 - c.stall) * p_move + c.stall * p_stay

    def choose(self, error_um: float, error_sd_um: float = 0.0) -> float:
        if self.done(error_um, error_sd_um) or abs(error_um) <= self.aim_band_um:
            return 0.0
        if error_sd_um > self.hold_sd_um > 0 and abs(error_um) <= self.stop.tolerance_um:
            return 0.0  # maybe inside already: measure again before a step throws it away
        v, p = self.landing_probability(error_um, error_sd_um)
        i = int(np.argmax(p))
        if p[i] >= self.min_probability:
            return float(v[i])
        c = self._c
        e_abs = (1.0 - c.stall) * _folded_mean(error_um - c.mean_um, np.sqrt(error_sd_um**2 + c.sd_um**2))
        e_abs = e_abs + c.stall * _folded_mean(np.array(error_um), np.array(error_sd_um))
        return float(v[int(np.argmin(e_abs))])


@dataclass(frozen=True, eq=False)
class DPPolicy:
    """A solved dynamic programme: the best voltage for each error on a grid.

    The error after a pulse at v is E − s with s = 0 (stall, chance p) or s ~ Normal(μ, sd²).
    With V(E) the expected number of pulses still needed, V = 0 inside the aim band and

        V(E) = min_v [ 1/(1 − p_v) + E_s V(E − s) ]

    (a stall returns to the same E, where the same voltage is chosen again: the geometric number
    of tries gives 1/(1 − p)). Solved by value iteration on a grid of ``grid_step_um`` over
    ±``range_um``; the expectation is a convolution with each voltage's step kernel, all
    voltages at once with one FFT per iteration. Beyond the grid the saturation voltage toward
    the target is taken (the value is extended linearly, by pulses of the largest mean step).
    The action values Q(E, v) are smoothed over the estimate's expected SD before the argmin, so
    the choice is best on average over where the true error may be.

    Attributes:
        grid_um: error grid (n,), µm.
        voltage_v: best voltage at each grid point (n,); 0 inside the band.
        value: expected pulses to land in the band from each grid point (n,).
        band_um, range_um, grid_step_um: as solved.
        iterations: value-iteration sweeps used.
        saturation_v: (negative, positive) voltages used beyond the grid.
    """

    grid_um: np.ndarray
    voltage_v: np.ndarray
    value: np.ndarray
    band_um: float
    range_um: float
    grid_step_um: float
    iterations: int
    saturation_v: tuple[float, float]

    @classmethod
    def solve(
        cls,
        model: StepModel,
        band_um: float,
        *,
        range_um: float = 2.0,
        grid_step_um: float | None = None,
        voltage_step_v: float = 0.01,
        expected_sd_um: float = 0.0,
        kernel_sds: float = 5.0,
        max_iterations: int = 1000,
        tol_pulses: float = 1e-6,
    ) -> "DPPolicy":
        if not band_um > 0:
            raise ConfigError(f"band_um = {band_um!r}: expected a value > 0")
        if not range_um > band_um:
            raise ConfigError(f"range_um = {range_um!r}: expected a value > band_um {band_um!r}")
        # Resolve the band edge with at least ~5 grid points across the half-band.
        h = float(grid_step_um) if grid_step_um is not None else min(0.001, band_um / 5.0)
        if not 0 < h <= band_um:
            raise ConfigError(f"grid_step_um = {grid_step_um!r}: expected a value in (0, band_um]")
        c = _Candidates.of(model, candidate_voltages(model, voltage_step_v))
        n_half = int(math.ceil(range_um / h))
        grid = np.arange(-n_half, n_half + 1) * h
        k_max = int(math.ceil(float(np.max(np.abs(c.mean_um) + kernel_sds * c.sd_um)) / h)) + 1
        # Step kernels w_v[k] = P(s in ((k - ½)h, (k + ½)h]), k = -k_max..k_max, moving part only.
        edges = (np.arange(-k_max, k_max + 2) - 0.5) * h
        sd = np.maximum(c.sd_um, 1e-9)[:, None]
        cdf = ndtr((edges[None, :] - c.mean_um[:, None]) / sd)
        kern = np.diff(cdf, axis=1)
        kern /= kern.sum(axis=1, keepdims=True)
        n_ext = grid.size + 2 * k_max
        n_fft = 1 << int(math.ceil(math.log2(n_ext + kern.shape[1] - 1)))
        kern_f = np.fft.rfft(kern, n_fft, axis=1)
        e_ext = np.arange(-(n_half + k_max), n_half + k_max + 1) * h
        inside = np.abs(grid) <= band_um + 1e-12
        lo, hi = k_max, k_max + grid.size
        # Off-grid value: linear in distance, at the largest expected step toward the target.
        sat_neg = float(c.voltages_v[0])
        sat_pos = float(c.voltages_v[-1])
        step_pos = (1 - c.stall[-1]) * c.mean_um[-1]
        step_neg = -(1 - c.stall[0]) * c.mean_um[0]
        stall_cost = 1.0 / (1.0 - c.stall)
        v_ext = np.abs(e_ext) / min(step_pos, step_neg)
        v_ext[lo:hi][inside] = 0.0
        q = None
        it = 0
        for it in range(1, max_iterations + 1):
            # Linear extension beyond the grid from the current edge values.
            v_ext[:lo] = v_ext[lo] + (grid[0] - e_ext[:lo]) / step_neg
            v_ext[hi:] = v_ext[hi - 1] + (e_ext[hi:] - grid[-1]) / step_pos
            conv = np.fft.irfft(kern_f * np.fft.rfft(v_ext, n_fft)[None, :], n_fft, axis=1)
            # conv[j + k_max] = sum_k w[k] V(e_ext[j - k])  → the grid's j = lo..hi-1
            q = stall_cost[:, None] + conv[:, lo + k_max : hi + k_max]
            new = np.where(inside, 0.0, q.min(axis=0))
            delta = float(np.max(np.abs(new - v_ext[lo:hi])))
            v_ext[lo:hi] = new
            if delta < tol_pulses:
                break
        assert q is not None
        if expected_sd_um > 0:
            # Average Q over where the true error may be, given the estimate's SD.
            half = int(math.ceil(4 * expected_sd_um / h))
            g = np.exp(-0.5 * (np.arange(-half, half + 1) * h / expected_sd_um) ** 2)
            g /= g.sum()
            padded = np.pad(q, ((0, 0), (half, half)), mode="edge")
            q = np.stack([np.convolve(row, g, mode="valid") for row in padded])
        best = c.voltages_v[np.argmin(q, axis=0)]
        best = np.where(inside, 0.0, best)
        return cls(
            grid_um=grid,
            voltage_v=best,
            value=v_ext[lo:hi].copy(),
            band_um=band_um,
            range_um=float(grid[-1]),
            grid_step_um=h,
            iterations=it,
            saturation_v=(sat_neg, sat_pos),
        )

    def voltage(self, error_um: float) -> float:
        """Best voltage at ``error_um`` (nearest grid point; saturation beyond the grid)."""
        if error_um > self.range_um:
            return self.saturation_v[1]
        if error_um < -self.range_um:
            return self.saturation_v[0]
        i = int(round((error_um + self.range_um) / self.grid_step_um))
        return float(self.voltage_v[i])

    def expected_pulses(self, error_um: float) -> float:
        """Expected pulses to land in the band from ``error_um`` (within the grid)."""
        i = int(round((min(max(error_um, -self.range_um), self.range_um) + self.range_um) / self.grid_step_um))
        return float(self.value[i])


@dataclass(frozen=True, eq=False)
class DPController:
    """Minimise the expected number of pulses (a solved :class:`DPPolicy`)."""

    policy: DPPolicy
    stop: StopRule
    name: str = "dp"

    def done(self, error_um: float, error_sd_um: float = 0.0) -> bool:
        return self.stop.done(error_um, error_sd_um)

    def choose(self, error_um: float, error_sd_um: float = 0.0) -> float:
        if self.done(error_um, error_sd_um) or abs(error_um) <= self.policy.band_um:
            return 0.0
        return self.policy.voltage(error_um)


def make_controller(
    name: str,
    model: StepModel,
    tolerance_um: float = paper.TOLERANCE_UM,
    *,
    confidence: float | None = None,
    expected_sd_um: float = 0.0,
    rule_table: RuleTable | None = None,
    voltage_step_v: float = 0.01,
    dp_policy: DPPolicy | None = None,
    hold_sd_um: float = 0.0,
    **dp_options: float,
) -> AxisController:
    """A controller by name (one of ``CONTROLLERS``).

    Args:
        name: "paper", "greedy" or "dp".
        model: the axis' step model (``paper`` uses it only when ``rule_table`` is None and the
            axis name is not "x"/"y": then the table is derived from it).
        tolerance_um: stop tolerance, µm.
        confidence: stop confidence on a fused estimate (None: |E| ≤ tolerance, as published).
        expected_sd_um: the SD an estimate typically has after a pulse (µm); sets the aim band
            of greedy/dp to the band the stop rule accepts at that SD.
        rule_table: the paper controller's table (default: Table 2 for the model's axis).
        voltage_step_v: candidate-voltage grid spacing (greedy, dp).
        dp_policy: a policy solved before (dp); solved here if None.
        hold_sd_um: greedy only: hold and re-measure above this SD inside the tolerance.
        dp_options: passed to :meth:`DPPolicy.solve`.
    """
    stop = StopRule(tolerance_um, confidence)
    band = stop.band_um(expected_sd_um)
    if name == "paper":
        if rule_table is None:
            rule_table = RuleTable.paper(model.axis) if model.axis in ("x", "y") else RuleTable.from_step_model(model, tolerance_um)
        return PaperController(rule_table, stop)
    if band <= 0:
        raise ConfigError(
            f"tolerance_um = {tolerance_um!r} with confidence {confidence!r} and expected_sd_um {expected_sd_um!r}: "
            "the stop rule can never be met"
        )
    if name == "greedy":
        return GreedyController(model, stop, band, voltage_step_v=voltage_step_v, hold_sd_um=hold_sd_um)
    if name == "dp":
        if dp_policy is None:
            dp_policy = DPPolicy.solve(model, band, voltage_step_v=voltage_step_v, expected_sd_um=expected_sd_um, **dp_options)
        return DPController(dp_policy, stop)
    raise ConfigError(f"controller = {name!r}: expected one of {CONTROLLERS!r}")
