"""Positioners by name: the paper's controller as published, or the better ones.

One place that turns configuration (controller name, tolerance, stop confidence, the camera's
expected precision) into a :data:`PositionerFactory` for the alignment stepper, so the daemon and
the benchmarks build the same thing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from daemon import paper
from daemon.control.alignment import PositionerFactory
from daemon.control.policy import (
    CONTROLLERS,
    AxisController,
    BeliefController,
    BeliefPolicy,
    DPPolicy,
    StopRule,
    make_controller,
)
from daemon.control.positioning import Positioner
from daemon.control.rules import Compensator
from daemon.control.steps import StepModel
from daemon.errors import ConfigError


def posterior_sd_um(um_per_count: float, vision_sd_um: float, frames: int = 1) -> float:
    """SD of the fused estimate at one standstill: one encoder cell and ``frames`` camera frames
    (µm; one frame: right after a pulse)."""
    return 1.0 / math.sqrt(12.0 / um_per_count**2 + frames / vision_sd_um**2)


#: most frames a standstill may average to certify a landing (each is a 0 V hold, one tick)
MAX_CERTIFY_FRAMES = 8


#: frame levels the belief controller plans over (SD after 1 .. n frames at a standstill)
BELIEF_LEVELS = (16, 32)


def belief_sd_levels(um_per_count: float, vision_sd_um: float, levels: int) -> list[float]:
    """SD of the fused estimate after 1 .. ``levels`` frames at one standstill (µm)."""
    return [posterior_sd_um(um_per_count, vision_sd_um, k) for k in range(1, levels + 1)]


def belief_levels(tolerance_um: float, confidence: float, um_per_count: float, vision_sd_um: float) -> list[float]:
    """The frame levels to plan over: 16 where that many frames let the stop rule accept 80 % of
    the tolerance (±5 nm with a 1.4 nm camera), else 32 (±2 nm: holding longer pays there)."""
    stop = StopRule(tolerance_um, confidence)
    for n in BELIEF_LEVELS:
        sds = belief_sd_levels(um_per_count, vision_sd_um, n)
        if stop.band_um(sds[-1]) >= 0.8 * tolerance_um:
            break
    return sds


def solve_belief(models: Sequence[StepModel], tolerance_um: float, confidence: float, um_per_count: float,
                 vision_sd_um: float) -> list[BeliefPolicy]:
    """The belief controller's policies, one per axis (seconds each, minutes at ±2 nm: solve off
    the loop's thread)."""
    stop = StopRule(tolerance_um, confidence)
    levels = belief_levels(tolerance_um, confidence, um_per_count, vision_sd_um)
    return [BeliefPolicy.solve(m, stop, levels) for m in models]


def certify_frames(tolerance_um: float, confidence: float, um_per_count: float, vision_sd_um: float,
                   aim_fraction: float = 0.7) -> int:
    """Frames at standstill the better controllers plan to certify a landing with: the fewest
    (1 .. MAX_CERTIFY_FRAMES) whose fused SD lets the stop rule accept ``aim_fraction`` of the
    tolerance. 1 at ±20 nm with a 2 nm camera (nothing changes there); several at ±5 nm, where
    one frame's SD would shrink the band to aim at to a third of the tolerance and every
    attempt with the motors' smallest step (~40 ± 20 nm) would be three times less likely to land.
    """
    z = StopRule(tolerance_um, confidence)
    for k in range(1, MAX_CERTIFY_FRAMES + 1):
        if z.band_um(posterior_sd_um(um_per_count, vision_sd_um, k)) >= aim_fraction * tolerance_um:
            return k
    return MAX_CERTIFY_FRAMES


def build_controllers(
    controller: str,
    models: Sequence[StepModel],
    tolerance_um: float = paper.TOLERANCE_UM,
    *,
    stop_on: str = "estimate",
    confidence: float = 0.995,
    vision_sd_um: float = 0.002,
    um_per_count: float = paper.ENCODER_UM_PER_COUNT,
    dp_policies: Sequence[DPPolicy] | Sequence[BeliefPolicy] | None = None,
) -> tuple[list[AxisController], tuple[Compensator, Compensator]]:
    """Per-axis controllers and compensators for ``controller`` ("paper", "greedy", "dp", "belief").

    ``stop_on="encoder"`` is the paper's published stop (|E| <= tolerance on the raw scale, only
    with the paper's rule table); ``"estimate"`` stops when P(|true error| <= tolerance) >=
    ``confidence`` on the Kalman estimate fused with the camera, whose typical SD after a pulse
    (from ``vision_sd_um`` and the encoder cell) sets the band the better controllers aim at.
    ``dp_policies``: policies solved before (dp, belief); solved here (seconds per axis) when None.
    """
    if controller not in CONTROLLERS:
        raise ConfigError(f"controller = {controller!r}: expected one of {', '.join(CONTROLLERS)}")
    if stop_on not in ("encoder", "estimate"):
        raise ConfigError(f"stop_on = {stop_on!r}: expected 'encoder' or 'estimate'")
    models = tuple(models)
    if stop_on == "encoder":
        if controller != "paper":
            raise ConfigError(f"stop_on = 'encoder' is the paper's published rule: controller {controller!r} needs 'estimate'")
        # below half a count (tolerance < q / 2) no reading satisfies |E| <= tolerance for many
        # targets and the loop dithers to its budget: the daemon's config refuses it, benchmarks
        # may still measure it
        return [make_controller("paper", m, tolerance_um) for m in models], (Compensator(), Compensator())
    if controller == "paper":
        return ([make_controller("paper", m, tolerance_um, confidence=confidence) for m in models],
                (Compensator(), Compensator()))
    if controller == "belief":
        policies = dp_policies or solve_belief(models, tolerance_um, confidence, um_per_count, vision_sd_um)
        stop = StopRule(tolerance_um, confidence)
        ctrls = [BeliefController(p, stop) for p in policies]  # type: ignore[arg-type]
        # The policy plans for stalls at their characterised chance; the compensating voltage
        # (+0.05 V: about twice the mean step at 0.3 V) only for runs of stalls that chance does
        # not explain (four in a row: 0.2⁴ = 0.16 % on the simulated stage), as a sticking point makes.
        return ctrls, (Compensator(after_stalls=4), Compensator(after_stalls=4))
    k = certify_frames(tolerance_um, confidence, um_per_count, vision_sd_um)
    sd = posterior_sd_um(um_per_count, vision_sd_um, k)
    hold_sd = sd if k > 1 else 0.0
    if controller == "dp":
        if dp_policies is None:
            band = StopRule(tolerance_um, confidence).band_um(sd)
            dp_policies = [DPPolicy.solve(m, band, expected_sd_um=sd) for m in models]
        ctrls = [make_controller("dp", m, tolerance_um, confidence=confidence, expected_sd_um=sd, dp_policy=p)
                 for m, p in zip(models, dp_policies)]
    else:
        ctrls = [make_controller(controller, m, tolerance_um, confidence=confidence, expected_sd_um=sd,
                                 hold_sd_um=hold_sd) for m in models]
    # the better controllers already expect stalls; compensate only when they repeat
    return ctrls, (Compensator(after_stalls=2), Compensator(after_stalls=2))


def make_positioner_factory(
    controller: str,
    models: Sequence[StepModel],
    tolerance_um: float = paper.TOLERANCE_UM,
    *,
    stop_on: str = "estimate",
    confidence: float = 0.995,
    vision_sd_um: float = 0.002,
    um_per_count: float = paper.ENCODER_UM_PER_COUNT,
    adapt_gain: bool = False,
) -> PositionerFactory:
    """A factory of positioners with ``controller`` on both axes (see :func:`build_controllers`).

    ``adapt_gain``: re-estimate the step gain online from the pulses seen (drift), rebuilding
    the controllers for the new gain.
    """
    if adapt_gain and controller in ("dp", "belief"):
        raise ConfigError(f"adapt_gain with controller {controller!r} would re-solve the policy (seconds) inside a control "
                          "tick at every gain change: use controller 'greedy', or adapt_gain = false")
    models = tuple(models)
    ctrls, comps = build_controllers(controller, models, tolerance_um, stop_on=stop_on, confidence=confidence,
                                     vision_sd_um=vision_sd_um, um_per_count=um_per_count)
    fused = stop_on == "estimate"

    k = certify_frames(tolerance_um, confidence, um_per_count, vision_sd_um) if fused else 1
    sd_k = posterior_sd_um(um_per_count, vision_sd_um, k)

    def rebuild(axis: int, model: StepModel) -> AxisController:
        return make_controller(controller, model, tolerance_um, confidence=confidence if fused else None,
                               expected_sd_um=sd_k if fused else 0.0,
                               hold_sd_um=sd_k if fused and k > 1 and controller == "greedy" else 0.0)

    def factory(target_um: tuple[float, float], max_pulses: int) -> Positioner:
        return Positioner(target_um, ctrls, models, stop_on=stop_on, max_pulses=max_pulses,
                          compensators=comps, um_per_count=um_per_count,
                          controller_factory=rebuild if adapt_gain else None, adapt_gain=adapt_gain)

    return factory
