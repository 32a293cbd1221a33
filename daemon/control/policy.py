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
- ``belief`` — value iteration over the estimate *and its SD* (frames at this standstill): at
  each (error, SD) the choice between a pulse (which voltage) and a hold (one more frame, a
  tighter SD, a wider band the stop rule accepts), minimising the expected number of ticks until
  the stop rule accepts. For tolerances near the motors' smallest step (±5 nm against a
  41 ± 20 nm step), where when to stop looking matters as much as where to aim
  (:meth:`BeliefPolicy.solve`, seconds; each decision a table look-up).
  :func:`deadline_probability` bounds what any controller can do on the same model.

The compensating voltage for repeated stalls (:class:`~daemon.control.rules.Compensator`) is
applied by the positioning loop around any of them.

Pure: numbers and frozen objects in, numbers out; no state changes between calls.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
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
    "BeliefPolicy",
    "BeliefController",
    "deadline_probability",
    "CONTROLLERS",
    "candidate_voltages",
    "make_controller",
]

CONTROLLERS = ("paper", "greedy", "dp", "belief")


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


def _gauss_kernel(sd_um: float, h: float, sds: float = 5.0) -> np.ndarray:
    """Normal(0, sd²) binned on a grid of step h (odd length, sums to 1); [1] for sd 0."""
    if sd_um <= 0:
        return np.ones(1)
    half = max(math.ceil(sds * sd_um / h), 1)
    edges = (np.arange(-half, half + 2) - 0.5) * h
    w = np.diff(ndtr(edges / sd_um))
    return w / w.sum()


class _BeliefModel:
    """The transitions of the belief state (ê, k) of one axis on a grid, for the belief DP and
    the deadline bound: the stop bands, the pulse kernels (FFT), the stall and hold kernels."""

    def __init__(self, model: StepModel, stop: StopRule, sd_levels_um: Sequence[float], range_um: float,
                 grid_step_um: float | None, voltage_step_v: float, kernel_sds: float = 5.0):
        sds = np.asarray(sd_levels_um, dtype=float)
        if sds.ndim != 1 or sds.size < 1 or np.any(sds <= 0) or np.any(np.diff(sds) >= 0):
            raise ConfigError(f"sd_levels_um = {sd_levels_um!r}: expected positive, strictly decreasing SDs (µm)")
        bands = np.array([stop.band_um(float(x)) for x in sds])
        if not bands[-1] > 0:
            raise ConfigError(f"sd_levels_um = {sd_levels_um!r}: the stop rule (tolerance {stop.tolerance_um}, "
                              f"confidence {stop.confidence}) accepts no estimate even at the smallest SD")
        h = float(grid_step_um) if grid_step_um is not None else min(0.0005, stop.tolerance_um / 10.0)
        if not 0 < h <= stop.tolerance_um:
            raise ConfigError(f"grid_step_um = {grid_step_um!r}: expected a value in (0, tolerance]")
        if not range_um > 10 * h:
            raise ConfigError(f"range_um = {range_um!r}: expected a value > 10 grid steps")
        c = _Candidates.of(model, candidate_voltages(model, voltage_step_v))
        fit = np.abs(c.mean_um) <= range_um
        if not np.any(fit[c.voltages_v > 0]) or not np.any(fit[c.voltages_v < 0]):
            raise ConfigError(f"range_um = {range_um!r}: smaller than the smallest mean step of a direction")
        self.c = c = _Candidates(c.voltages_v[fit], c.mean_um[fit], c.sd_um[fit], c.stall[fit])
        self.sds, self.bands, self.h = sds, bands, h
        n_half = math.ceil(range_um / h)
        self.grid = grid = np.arange(-n_half, n_half + 1) * h
        s1 = float(sds[0])
        # Moving steps: the step's own spread and the estimate's before and after (σ_k ≤ σ_1).
        ksd = np.sqrt(c.sd_um**2 + 2.0 * s1**2)
        self.k_max = k_max = math.ceil(float(np.max(np.abs(c.mean_um) + kernel_sds * ksd)) / h) + 1
        edges = (np.arange(-k_max, k_max + 2) - 0.5) * h
        kern = np.diff(ndtr((edges[None, :] - c.mean_um[:, None]) / ksd[:, None]), axis=1)
        kern /= kern.sum(axis=1, keepdims=True)
        self.n_fft = 1 << math.ceil(math.log2(grid.size + 2 * k_max + kern.shape[1] - 1))
        self.kern_f = np.fft.rfft(kern, self.n_fft, axis=1)
        self.e_ext = np.arange(-(n_half + k_max), n_half + k_max + 1) * h
        self.lo, self.hi = k_max, k_max + grid.size
        # A stall re-measures the same position: its frame's spread (σ_k² + σ_1²) barely depends
        # on k, so one pulse value (from k = 1) serves every level.
        self.stall_k = _gauss_kernel(math.sqrt(2.0) * s1, h)
        self.hold_k = [_gauss_kernel(math.sqrt(max(float(a) ** 2 - float(b) ** 2, 0.0)), h) for a, b in itertools.pairwise(sds)]
        self.done = np.abs(grid)[None, :] <= bands[:, None] + 1e-12

    def pulse_values(self, v_ext: np.ndarray) -> np.ndarray:
        """(n_v, n): per voltage, E f(next state at level 1) for f on the extended grid (no tick cost)."""
        lo, hi, k = self.lo, self.hi, self.k_max
        conv = np.fft.irfft(self.kern_f * np.fft.rfft(v_ext, self.n_fft)[None, :], self.n_fft, axis=1)
        moved = conv[:, lo + k : hi + k]  # E f(ê − s + n)
        stayed = np.convolve(v_ext, self.stall_k, mode="same")[lo:hi]  # E f(ê + n)
        c = self.c
        return (1.0 - c.stall)[:, None] * moved + c.stall[:, None] * stayed[None, :]

    def hold_value(self, k: int, f_next: np.ndarray) -> np.ndarray:
        """(n,): E f(ê', k + 1) after one more frame at level k (f_next: level k + 1 on the grid)."""
        w = self.hold_k[k]
        return np.convolve(np.pad(f_next, w.size // 2, mode="edge"), w, mode="valid")


@dataclass(frozen=True, eq=False)
class BeliefPolicy:
    """A solved dynamic programme over the estimate and its SD: pulse (which voltage) or hold.

    The state is the estimated error ê and the number k of frames seen since the last pulse
    (its SD σ_k, shrinking as frames add up; ``sd_levels_um``). The stop rule accepts at level k
    inside ±b_k (b_k = ``stop.band_um(σ_k)``, wider as σ_k shrinks). Per tick (one frame each),
    with V the expected ticks still needed (0 inside the band):

        hold:        1 + E V(ê', k + 1),   ê' ~ Normal(ê, σ_k² − σ_{k+1}²)   (the next frame)
        pulse at v:  1 + (1 − p_v)·E V(ê − s + n, 1) + p_v·E V(ê + n, 1),
                     s ~ Normal(μ_v, sd_v²),  n ~ Normal(0, σ_k² + σ_1²)

    (after a pulse only that pulse's frame describes the new position; a stall leaves the
    position but, as for the filter, not the frames' certainty). The better of the two at each
    (ê, k) is the policy: hold where one more frame is more likely to certify a landing than a
    step of tens of nm is to make a better one, pulse where the estimate is surely outside.
    With ``risk_per_tick`` λ > 0 it minimises E exp(λ·ticks) instead (weighs the tail more).
    Value iteration on a grid of ``grid_step_um`` over ±``range_um`` with the voltages whose
    mean step fits the grid (the smallest ones, where it matters); beyond the grid an
    expected-pulses :class:`DPPolicy` (``outer``) brings the error in.

    Attributes:
        grid_um: error grid (n,), µm.
        sd_levels_um: SD of the estimate after 1 … K frames at one standstill (K,), µm.
        voltage_v: (K, n) voltage per level and error; 0 = hold (or done).
        value: (K, n) expected ticks to an accepted stop (certainty equivalent with λ > 0).
        band_um: (K,) the stop rule's band at each level, µm.
        grid_step_um, range_um, iterations: as solved.
        outer: the policy beyond ±range_um.
        risk_per_tick: λ.
    """

    grid_um: np.ndarray
    sd_levels_um: np.ndarray
    voltage_v: np.ndarray
    value: np.ndarray
    band_um: np.ndarray
    grid_step_um: float
    range_um: float
    iterations: int
    outer: DPPolicy
    risk_per_tick: float = 0.0

    @classmethod
    def solve(
        cls,
        model: StepModel,
        stop: StopRule,
        sd_levels_um: Sequence[float],
        *,
        range_um: float = 0.3,
        grid_step_um: float | None = None,
        voltage_step_v: float = 0.01,
        outer: DPPolicy | None = None,
        max_iterations: int = 3000,
        tol_ticks: float = 1e-5,
        risk_per_tick: float = 0.0,
    ) -> BeliefPolicy:
        if not 0.0 <= risk_per_tick < 0.5:
            raise ConfigError(f"risk_per_tick = {risk_per_tick!r}: expected a value in [0, 0.5)")
        b = _BeliefModel(model, stop, sd_levels_um, range_um, grid_step_um, voltage_step_v)
        c, grid, done, lo, hi = b.c, b.grid, b.done, b.lo, b.hi
        if outer is None:
            # It only has to bring the error inside the grid: a coarse band and grid will do.
            outer = DPPolicy.solve(model, range_um / 4, range_um=2.0, grid_step_um=0.004, voltage_step_v=voltage_step_v)
        n, n_lev = grid.size, b.sds.size
        # Beyond the grid: linear in distance at the largest expected step toward the target.
        step_pos = float((1 - c.stall[-1]) * c.mean_um[-1])
        step_neg = float(-(1 - c.stall[0]) * c.mean_um[0])
        lam = float(risk_per_tick)
        growth = math.exp(lam)
        # Additive ticks (λ = 0) or E exp(λ·ticks) (λ > 0): the same sweep in another unit.
        dist = np.abs(grid)[None, :] / min(step_pos, step_neg) + 1.0
        value = np.where(done, 0.0, dist) if lam == 0 else np.where(done, 1.0, np.exp(lam * dist))
        v_ext = np.empty(b.e_ext.size)
        best = np.zeros(n, dtype=int)
        hold = np.zeros((n_lev, n), dtype=bool)
        it = 0
        for it in range(1, max_iterations + 1):
            v1 = value[0]
            v_ext[lo:hi] = v1
            d_neg, d_pos = (grid[0] - b.e_ext[:lo]) / step_neg, (b.e_ext[hi:] - grid[-1]) / step_pos
            if lam == 0:
                v_ext[:lo], v_ext[hi:] = v1[0] + d_neg, v1[-1] + d_pos
            else:
                v_ext[:lo], v_ext[hi:] = v1[0] * np.exp(lam * d_neg), v1[-1] * np.exp(lam * d_pos)
            q = b.pulse_values(v_ext)
            q = 1.0 + q if lam == 0 else growth * q
            best = np.argmin(q, axis=0)
            q_pulse = q[best, np.arange(n)]
            new = np.empty_like(value)
            for k in range(n_lev - 1, -1, -1):
                if k < n_lev - 1:
                    q_hold = b.hold_value(k, new[k + 1])
                    q_hold = 1.0 + q_hold if lam == 0 else growth * q_hold
                else:
                    q_hold = np.full(n, np.inf)
                hold[k] = q_hold < q_pulse
                new[k] = np.where(done[k], 0.0 if lam == 0 else 1.0, np.minimum(q_pulse, q_hold))
            delta = float(np.max(np.abs(new - value) if lam == 0 else np.abs(np.log(new / value)) / lam))
            value = new
            if delta < tol_ticks:
                break
        volts = np.where(done | hold, 0.0, c.voltages_v[best][None, :])
        ticks = value if lam == 0 else np.log(value) / lam
        return cls(grid, b.sds, volts, ticks, b.bands, b.h, float(grid[-1]), it, outer, lam)

    def level(self, error_sd_um: float) -> int:
        """The frame level whose SD is nearest ``error_sd_um`` (log scale); 0 above the first."""
        if not error_sd_um > 0 or error_sd_um >= self.sd_levels_um[0]:
            return 0
        return int(np.argmin(np.abs(np.log(self.sd_levels_um) - math.log(error_sd_um))))

    def voltage(self, error_um: float, error_sd_um: float) -> float:
        """Voltage at (ê, σ); 0 = hold and take another frame. The outer policy beyond the grid."""
        if abs(error_um) > self.range_um:
            return self.outer.voltage(error_um)
        i = round((error_um + self.range_um) / self.grid_step_um)
        return float(self.voltage_v[self.level(error_sd_um), i])

    def expected_ticks(self, error_um: float, error_sd_um: float) -> float:
        """Expected ticks to an accepted stop from (ê, σ) (within the grid)."""
        i = round((min(max(error_um, -self.range_um), self.range_um) + self.range_um) / self.grid_step_um)
        return float(self.value[self.level(error_sd_um), i])


@dataclass(frozen=True, eq=False)
class BeliefController:
    """Pulse or hold on the estimate and its SD (a solved :class:`BeliefPolicy`)."""

    policy: BeliefPolicy
    stop: StopRule
    name: str = "belief"

    def done(self, error_um: float, error_sd_um: float = 0.0) -> bool:
        return self.stop.done(error_um, error_sd_um)

    def choose(self, error_um: float, error_sd_um: float = 0.0) -> float:
        if self.done(error_um, error_sd_um):
            return 0.0
        return self.policy.voltage(error_um, error_sd_um)


def deadline_probability(
    model: StepModel,
    stop: StopRule,
    sd_levels_um: Sequence[float],
    horizon_ticks: int,
    *,
    range_um: float = 0.7,
    grid_step_um: float | None = None,
    voltage_step_v: float = 0.01,
) -> tuple[np.ndarray, np.ndarray]:
    """The best chance ANY policy has that the stop rule accepts within N ticks, N = 0 … horizon.

    A finite-horizon dynamic programme over the same belief state as :class:`BeliefPolicy`
    (estimate ê, frames k since the last pulse; one frame per tick), maximising instead of
    an expectation the probability of an accepted stop by the deadline:

        W_0 = 1 inside the band, else 0;   W_N(ê, k) = max(hold, best pulse) of E W_{N−1}

    For each N separately, so the result bounds every policy, time-dependent ones included:
    no controller on this step model, camera and stop rule does better. A pulse that leaves
    the grid (±``range_um``) counts as a failure (it hardly happens within ±0.7 µm).

    Returns:
        grid_um (n,) and W (horizon + 1, n): the chance from (ê, k = 1 frame), per deadline.
    """
    if not (isinstance(horizon_ticks, int) and horizon_ticks >= 0):
        raise ConfigError(f"horizon_ticks = {horizon_ticks!r}: expected an integer >= 0")
    b = _BeliefModel(model, stop, sd_levels_um, range_um, grid_step_um, voltage_step_v)
    w = b.done.astype(float)
    out = [w[0].copy()]
    v_ext = np.zeros(b.e_ext.size)
    for _ in range(horizon_ticks):
        v_ext[b.lo : b.hi] = w[0]
        q_pulse = b.pulse_values(v_ext).max(axis=0)
        new = np.empty_like(w)
        for k in range(b.sds.size):
            q_hold = b.hold_value(k, w[k + 1]) if k < b.sds.size - 1 else 0.0
            new[k] = np.where(b.done[k], 1.0, np.maximum(q_pulse, q_hold))
        w = new
        out.append(w[0].copy())
    return b.grid, np.array(out)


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
    sd_levels_um: Sequence[float] | None = None,
    belief_policy: BeliefPolicy | None = None,
    **dp_options: float,
) -> AxisController:
    """A controller by name (one of ``CONTROLLERS``).

    Args:
        name: "paper", "greedy", "dp" or "belief".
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
        sd_levels_um: belief only: the estimate's SD after 1, 2, … frames at a standstill (µm);
            default just ``expected_sd_um`` (then it never holds for a tighter SD).
        belief_policy: a policy solved before (belief); solved here if None.
        dp_options: passed to :meth:`DPPolicy.solve` (dp) or :meth:`BeliefPolicy.solve` (belief).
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
    if name == "belief":
        if belief_policy is None:
            levels = sd_levels_um if sd_levels_um is not None else (expected_sd_um,)
            belief_policy = BeliefPolicy.solve(model, stop, levels, voltage_step_v=voltage_step_v, **dp_options)
        return BeliefController(belief_policy, stop)
    raise ConfigError(f"controller = {name!r}: expected one of {CONTROLLERS!r}")
