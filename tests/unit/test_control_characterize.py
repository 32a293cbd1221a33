"""Characterisation (Section 3.1): the planner, the estimator under quantisation, the simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from daemon.control.characterize import (
    CharacterizationPlan,
    CharacterizationPlanner,
    CharacterizationResult,
    estimate_voltage_stats,
)
from daemon.procedures import CharacterizeProcedure, run_procedure
from daemon.errors import CalibrationError
from daemon.paper import TABLE1
from daemon.sim import SimulatedStage

Q_UM = 0.02


def _quantised_counts(steps_um: np.ndarray, rng: np.random.Generator) -> list[int]:
    """Per-pulse count differences of a 20 nm scale with a random grid phase."""
    pos_um = np.concatenate([[rng.uniform(0, Q_UM)], np.cumsum(steps_um) + 0.0])
    pos_um[1:] += pos_um[0]
    counts = np.floor(pos_um / Q_UM)
    return [int(c) for c in np.diff(counts)]


@pytest.mark.parametrize(("mean_um", "sd_um"), [(0.041, 0.02), (0.134, 0.051), (-0.055, 0.022), (1.212, 0.48)])
def test_estimator_corrects_quantisation(mean_um: float, sd_um: float) -> None:
    rng = np.random.default_rng(7)
    n = 20000
    counts = _quantised_counts(rng.normal(mean_um, sd_um, n), rng)
    s = estimate_voltage_stats("x", 0.3, counts, Q_UM)
    assert s.mean_um == pytest.approx(mean_um, abs=4 * sd_um / math.sqrt(n))
    assert s.sd_um == pytest.approx(sd_um, abs=5 * sd_um / math.sqrt(2 * n) + 5e-4)
    assert s.stall_fraction < 0.01
    # Without the correction the SD of the 40 nm steps would read ~18 % high.
    assert s.raw_sd_um == pytest.approx(s.sd_um, rel=0.05)


def _characterize(stage, plan) -> CharacterizationResult:
    planner = CharacterizationPlanner(plan, getattr(stage, "um_per_count", 0.02))
    return run_procedure(stage, CharacterizeProcedure(planner)).artifact


def test_estimator_separates_stalls() -> None:
    rng = np.random.default_rng(8)
    n = 20000
    steps = rng.normal(0.041, 0.02, n)
    steps[rng.random(n) < 0.2] = 0.0
    s = estimate_voltage_stats("x", 0.3, _quantised_counts(steps, rng), Q_UM)
    assert s.stall_fraction == pytest.approx(0.2, abs=0.015)
    assert s.mean_um == pytest.approx(0.041, abs=0.002)
    assert s.sd_um == pytest.approx(0.02, abs=0.002)
    # The raw mean includes the stalls: (1 - p) * mean.
    assert s.raw_mean_um == pytest.approx(0.8 * 0.041, abs=0.002)
    assert s.zero_fraction > s.stall_fraction  # some moving pulses read no count change
    assert s.low_um == pytest.approx(s.mean_um - 1.96 * s.sd_um)
    assert s.high_um == pytest.approx(s.mean_um + 1.96 * s.sd_um)


def test_estimator_refuses_too_few_pulses() -> None:
    with pytest.raises(CalibrationError, match="at least 2"):
        estimate_voltage_stats("x", 0.3, [1], Q_UM)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"repetitions": 1}, "repetitions"),
        ({"block": 0}, "block"),
        ({"voltages": {"x": (0.0,), "y": (0.5,)}}, "voltages.x"),
        ({"voltages": {"x": (1.5,), "y": (0.5,)}}, "voltages.x"),
        ({"voltages": {"x": (0.5,)}}, "no entry for axis 'y'"),
        ({"axes": ("z",)}, "axes"),
        ({"return_voltage": 2.0}, "return_voltage"),
    ],
)
def test_plan_validates(kwargs: dict, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        CharacterizationPlan(**kwargs)


class _RecordingStage:
    """Wraps a simulated stage and records every commanded pulse."""

    def __init__(self, stage: SimulatedStage) -> None:
        self.stage = stage
        self.um_per_count = stage.um_per_count
        self.pulses: list[tuple[float, float]] = []

    def read(self):
        return self.stage.read()

    def pulse(self, vx: float, vy: float):
        self.pulses.append((vx, vy))
        return self.stage.pulse(vx, vy)


def test_planner_pulses_one_axis_at_a_time_and_stays_near_start() -> None:
    stage = _RecordingStage(SimulatedStage.from_config(None, seed=5))
    plan = CharacterizationPlan(repetitions=30, block=5)
    result = _characterize(stage, plan)
    assert all(vx == 0.0 or vy == 0.0 for vx, vy in stage.pulses)
    for axis in ("x", "y"):
        assert [r.voltage for r in result.stats[axis]] == sorted(TABLE1[axis])
        assert all(r.n == 30 for r in result.stats[axis])
    assert len(stage.pulses) == plan.recorded_pulses + result.return_pulses
    # Blocks alternate toward the start: the stage never wanders more than a few blocks away.
    x_um, y_um = stage.stage.truth().position_um
    assert abs(x_um) < 10 and abs(y_um) < 10


def test_planner_protocol_errors() -> None:
    stage = SimulatedStage.from_config(None, seed=1)
    planner = CharacterizationPlanner(CharacterizationPlan(repetitions=2))
    with pytest.raises(CalibrationError, match="start"):
        planner.next_command()
    planner.start(stage.read())
    cmd = planner.next_command()
    assert cmd is not None and cmd.record is not None
    with pytest.raises(CalibrationError, match="observe"):
        planner.next_command()
    planner.observe(stage.pulse(cmd.vx, cmd.vy))
    with pytest.raises(CalibrationError, match="not complete"):
        planner.result()


def test_pulses_ending_on_a_limit_are_not_recorded() -> None:
    config = {"stage": {"x": {"travel_um": [-4.0, 4.0]}, "y": {"travel_um": [-4.0, 4.0]}}}
    stage = SimulatedStage.from_config(config, seed=2)
    plan = CharacterizationPlan(
        voltages={"x": (-1.0, 1.0), "y": (-1.0, 1.0)}, repetitions=40, block=10, return_voltage=0.0
    )
    result = _characterize(stage, plan)
    assert sum(result.limited.values()) > 0
    assert all(r.n == 40 for rows in result.stats.values() for r in rows)


@pytest.mark.parametrize("stall_probability", [0.0, 0.2])
def test_simulator_reproduces_table1_within_sampling_error(stall_probability: float) -> None:
    config = {"stage": {a: {"stall_probability": stall_probability} for a in ("x", "y")}}
    stage = SimulatedStage.from_config(config, seed=11)
    n = 60
    result = _characterize(stage, CharacterizationPlan(repetitions=n))
    for axis in ("x", "y"):
        for row in result.stats[axis]:
            mean_um, sd_um = TABLE1[axis][row.voltage]
            p_true = stage.step_stats(0 if axis == "x" else 1, row.voltage)[2]
            # Loose bounds: 4.5 standard errors, widened where stalls are mixed in.
            widen = 1.0 + 3.0 * p_true
            assert abs(row.mean_um - mean_um) < widen * 4.5 * sd_um / math.sqrt(n), (axis, row)
            assert abs(row.sd_um - sd_um) < widen * 4.5 * sd_um / math.sqrt(2 * n) + 0.004, (axis, row)
            assert abs(row.stall_fraction - p_true) < 4.5 * math.sqrt(max(p_true, 0.02) / n) + 0.02, (axis, row)


def test_to_step_model() -> None:
    stage = SimulatedStage.from_config(None, seed=3)
    result = _characterize(stage, CharacterizationPlan(repetitions=20))
    model = result.to_step_model("y")
    assert model.voltages_v == tuple(sorted(TABLE1["y"]))
    assert model.axis == "y"
    for (v, m, s, p), row in zip(model.rows(), result.stats["y"]):
        assert (v, m, s, p) == (row.voltage, row.mean_um, row.sd_um, row.stall_fraction)
    assert set(result.to_step_models()) == {"x", "y"}
    with pytest.raises(KeyError, match="'z'"):
        result.to_step_model("z")
    # Rules derived from the measured 95 % ranges: the 0 V band is the tolerance.
    rules = result.to_rule_table("y")
    assert rules.thresholds_um[3:5] == (-0.02, 0.02)
    assert rules.voltage(0.0) == 0.0 and rules.voltage(5.0) == 1.0


def test_result_rows_and_displacements() -> None:
    result = CharacterizationResult.from_counts({("x", 0.5): (2, 3, 0, 4), ("x", -0.5): (-2, -3, -2, -1)}, Q_UM)
    assert [r.voltage for r in result.stats["x"]] == [-0.5, 0.5]
    np.testing.assert_allclose(result.displacements_um("x", 0.5), [0.04, 0.06, 0.0, 0.08])
    with pytest.raises(KeyError, match="0.7"):
        result.row("x", 0.7)
