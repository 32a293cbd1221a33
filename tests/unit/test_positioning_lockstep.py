"""Closed-loop positioning on the simulated stage, seeded, in lock-step (no processes)."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.control import (
    Compensator,
    DPPolicy,
    Positioner,
    StepModel,
    StopRule,
    VisionMeasurement,
    make_controller,
    run_positioning,
)
from daemon.sim import SimulatedStage

VISION_SD_UM = 0.002  # the camera-derived position is simulated as truth + this Gaussian noise
TOLERANCE_UM = 0.02


def _models(stage: SimulatedStage) -> tuple[StepModel, StepModel]:
    """The step models a perfect characterisation of this simulated stage would give."""
    cfg = stage.config.stage
    return tuple(  # type: ignore[return-value]
        StepModel.paper(a, stall_probability=c.stall_probability, stall_falloff_v=c.stall_falloff_v)
        for a, c in (("x", cfg.x), ("y", cfg.y))
    )


def _vision(stage: SimulatedStage, rng: np.random.Generator):
    cov = ((VISION_SD_UM**2, 0.0), (0.0, VISION_SD_UM**2))

    def measure() -> VisionMeasurement:
        p = stage.truth().position_um
        return VisionMeasurement((p[0] + rng.normal(0, VISION_SD_UM), p[1] + rng.normal(0, VISION_SD_UM)), cov)

    return measure


def _run(name: str, trials: int, seed: int):
    stage = SimulatedStage.from_config(None, seed=seed)
    rng = np.random.default_rng(seed)
    models = _models(stage)
    if name == "paper":
        ctrls = [make_controller("paper", m, TOLERANCE_UM) for m in models]
        stop_on, vision, comps = "encoder", None, (Compensator(), Compensator())
    else:
        opts = {"confidence": 0.995, "expected_sd_um": 0.0019}
        if name == "dp":
            # A coarser grid than the benchmark's keeps the solve short.
            band = StopRule(TOLERANCE_UM, 0.995).band_um(0.0019)
            ctrls = [
                make_controller(
                    "dp",
                    m,
                    TOLERANCE_UM,
                    confidence=0.995,
                    expected_sd_um=0.0019,
                    dp_policy=DPPolicy.solve(m, band, range_um=1.5, grid_step_um=0.002, voltage_step_v=0.02, expected_sd_um=0.0019),
                )
                for m in models
            ]
        else:
            ctrls = [make_controller(name, m, TOLERANCE_UM, **opts) for m in models]
        stop_on, vision, comps = "estimate", _vision(stage, rng), (Compensator(after_stalls=2), Compensator(after_stalls=2))
    finals, results = [], []
    for _ in range(trials):
        target = np.array([100.0, -50.0]) + rng.uniform(0, 0.02, 2)
        stage.set_true_position(*(target + rng.uniform(-0.5, 0.5, 2)))
        pos = Positioner(tuple(target), ctrls, models, stop_on=stop_on, compensators=comps, max_pulses=80)
        results.append(run_positioning(stage, pos, vision))
        finals.append(target - np.array(stage.truth().position_um))
    return np.array(finals), results


@pytest.mark.parametrize("name", ["greedy", "dp"])
def test_better_controllers_land_truly_within_tolerance(name):
    finals, results = _run(name, trials=60, seed=5)
    assert all(r.success for r in results)
    assert np.all(np.abs(finals) <= TOLERANCE_UM)
    assert np.median([r.pulses for r in results]) <= 8


def test_paper_controller_converges_on_its_encoder():
    finals, results = _run("paper", trials=60, seed=6)
    assert all(r.success and r.reason == "within tolerance" for r in results)
    # As published it stops on the 20 nm scale: truly within one count and a half, not ±20 nm.
    assert np.all(np.abs(finals) <= 0.03 + 1e-9)


def test_same_seed_same_trajectory():
    a, ra = _run("greedy", trials=5, seed=9)
    b, rb = _run("greedy", trials=5, seed=9)
    assert np.array_equal(a, b) and [r.pulses for r in ra] == [r.pulses for r in rb]
