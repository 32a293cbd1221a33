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
from daemon.control.policy import CONTROLLERS, DPPolicy, StopRule, make_controller
from daemon.control.positioning import Positioner
from daemon.control.rules import Compensator
from daemon.control.steps import StepModel
from daemon.errors import ConfigError


def posterior_sd_um(um_per_count: float, vision_sd_um: float) -> float:
    """SD of the fused estimate right after a pulse: one encoder cell and one camera frame (µm)."""
    return 1.0 / math.sqrt(12.0 / um_per_count**2 + 1.0 / vision_sd_um**2)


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
    """A factory of positioners with ``controller`` ("paper", "greedy", "dp") on both axes.

    Args:
        controller: the voltage rule.
        models: step models (x, y): Table 1, or a characterisation's.
        tolerance_um: positioning stop tolerance (µm).
        stop_on: "encoder" (the paper's published stop, |E| <= tolerance on the raw scale) or
            "estimate" (the Kalman estimate fused with the camera; stop when
            P(|true error| <= tolerance) >= confidence).
        confidence: stop confidence per axis for ``stop_on="estimate"``.
        vision_sd_um: the camera's typical position SD through the matrix (µm), which sets the
            band the better controllers aim at.
        um_per_count: encoder resolution (µm).
        adapt_gain: re-estimate the step gain online from the pulses seen (drift).
    """
    if controller not in CONTROLLERS:
        raise ConfigError(f"controller = {controller!r}: expected one of {', '.join(CONTROLLERS)}")
    if stop_on not in ("encoder", "estimate"):
        raise ConfigError(f"stop_on = {stop_on!r}: expected 'encoder' or 'estimate'")
    models = tuple(models)
    if stop_on == "encoder":
        if controller != "paper":
            raise ConfigError(f"stop_on = 'encoder' is the paper's published rule: controller {controller!r} needs 'estimate'")
        ctrls = [make_controller("paper", m, tolerance_um) for m in models]
        comps: tuple[Compensator, Compensator] = (Compensator(), Compensator())
    else:
        sd = posterior_sd_um(um_per_count, vision_sd_um)
        if controller == "paper":
            ctrls = [make_controller("paper", m, tolerance_um, confidence=confidence) for m in models]
            comps = (Compensator(), Compensator())
        elif controller == "dp":
            band = StopRule(tolerance_um, confidence).band_um(sd)
            policies = [DPPolicy.solve(m, band, expected_sd_um=sd) for m in models]  # once, ~1-3 s per axis
            ctrls = [make_controller("dp", m, tolerance_um, confidence=confidence, expected_sd_um=sd, dp_policy=p)
                     for m, p in zip(models, policies)]
            comps = (Compensator(after_stalls=2), Compensator(after_stalls=2))
        else:
            ctrls = [make_controller(controller, m, tolerance_um, confidence=confidence, expected_sd_um=sd)
                     for m in models]
            # the better controllers already expect stalls; compensate only when they repeat
            comps = (Compensator(after_stalls=2), Compensator(after_stalls=2))

    def rebuild(axis: int, model: StepModel):
        return make_controller(controller, model, tolerance_um,
                               confidence=None if stop_on == "encoder" else confidence,
                               expected_sd_um=0.0 if stop_on == "encoder" else posterior_sd_um(um_per_count, vision_sd_um))

    def factory(target_um: tuple[float, float], max_pulses: int) -> Positioner:
        return Positioner(target_um, ctrls, models, stop_on=stop_on, max_pulses=max_pulses,
                          compensators=comps, um_per_count=um_per_count,
                          controller_factory=rebuild if adapt_gain else None, adapt_gain=adapt_gain)

    return factory
