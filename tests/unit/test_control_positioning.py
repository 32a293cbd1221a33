"""The positioning loop (Fig. 9) as a pure stepper, against a tiny in-test stage."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from daemon.control import (
    Compensator,
    OnlineGainEstimator,
    Positioner,
    PositioningResult,
    PulseCommand,
    StepModel,
    VisionMeasurement,
    make_controller,
    run_positioning,
)
from daemon.errors import ConfigError

Q_UM = 0.02
MODELS = (StepModel.paper("x"), StepModel.paper("y"))


@dataclass(frozen=True)
class Reading:
    counts: tuple[int, int]
    at_min: tuple[bool, bool] = (False, False)
    at_max: tuple[bool, bool] = (False, False)


class TinyStage:
    """Moves each axis by exactly the model's mean step; friction holds an axis below
    ``breakaway_v``; the scale rounds to 20 nm counts; ``travel_um`` sets the limit flags."""

    def __init__(self, x_um, y_um, breakaway_v=(0.0, 0.0), travel_um=1e9):
        self.pos = np.array([x_um, y_um], dtype=float)
        self.breakaway_v = breakaway_v
        self.travel_um = travel_um
        self.pulses: list[tuple[float, float]] = []

    def read(self) -> Reading:
        c = tuple(int(math.floor(p / Q_UM + 0.5)) for p in self.pos)
        hit = tuple(bool(abs(p) >= self.travel_um) for p in self.pos)
        return Reading(c, at_min=(False, False), at_max=hit)  # type: ignore[arg-type]

    def pulse(self, vx: float, vy: float) -> Reading:
        self.pulses.append((vx, vy))
        for i, v in enumerate((vx, vy)):
            if abs(v) >= self.breakaway_v[i]:
                self.pos[i] += MODELS[i].mean(v)
        return self.read()

    def vision(self) -> VisionMeasurement:
        return VisionMeasurement((float(self.pos[0]), float(self.pos[1])), ((1e-6, 0.0), (0.0, 1e-6)))


def _paper():
    return [make_controller("paper", m, 0.02) for m in MODELS]


def test_already_on_target_needs_no_pulse():
    stage = TinyStage(0.0, 0.0)
    result = run_positioning(stage, Positioner((0.0, 0.0), _paper(), MODELS, stop_on="encoder"))
    assert result.success and result.pulses == 0 and result.reason == "within tolerance"
    assert stage.pulses == []


def test_paper_loop_on_the_encoder_converges():
    stage = TinyStage(1000.0, -200.0)
    pos = Positioner((1001.3, -199.6), _paper(), MODELS, stop_on="encoder")
    result = run_positioning(stage, pos)
    assert result.success and 1 <= result.pulses < 30
    assert all(abs(e) <= 0.02 for e in result.error_um)
    assert result.error_sd_um == (0.0, 0.0)
    # First pulse is Table 2's: E = +1.3 µm on X → +1.0 V, +0.4 µm on Y → 0.8 V.
    assert stage.pulses[0] == (1.0, 0.8)


def test_stepper_returns_commands_then_the_result():
    pos = Positioner((0.1, 0.0), _paper(), MODELS, stop_on="encoder", max_pulses=3)
    out = pos.next((0, 0))
    assert isinstance(out, PulseCommand) and out.voltages_v == (0.4, 0.0) and out.pulse == 1
    assert out.error_um == pytest.approx((0.1, 0.0))
    # The stage never moves: the loop gives up after max_pulses with a clear reason.
    for _ in range(2):
        assert isinstance(pos.next((0, 0)), PulseCommand)
    end = pos.next((0, 0))
    assert isinstance(end, PositioningResult)
    assert not end.success and end.reason == "max pulses" and end.pulses == 3
    assert pos.next((0, 0)) is end


def test_compensator_frees_a_stalled_axis():
    stage = TinyStage(0.0, 0.0, breakaway_v=(0.42, 0.0))
    pos = Positioner((0.05, 0.0), _paper(), MODELS, stop_on="encoder", compensators=(Compensator(step_v=0.05), Compensator()))
    result = run_positioning(stage, pos)
    xs = [p[0] for p in stage.pulses]
    assert xs[:3] == pytest.approx([0.3, 0.35, 0.4])
    assert xs[3] == pytest.approx(0.45)  # the first pulse past the breakaway voltage
    assert result.success


def test_without_compensation_a_stalled_axis_never_arrives():
    stage = TinyStage(0.0, 0.0, breakaway_v=(0.42, 0.0))
    pos = Positioner((0.05, 0.0), _paper(), MODELS, stop_on="encoder", compensators=None, max_pulses=10)
    result = run_positioning(stage, pos)
    assert not result.success and result.reason == "max pulses"
    assert {p[0] for p in stage.pulses} == {0.3}


def test_estimate_stop_with_vision():
    stage = TinyStage(0.0, 0.0)
    ctrls = [make_controller("greedy", m, 0.01, confidence=0.99, expected_sd_um=0.001) for m in MODELS]
    pos = Positioner((0.3, -0.25), ctrls, MODELS, stop_on="estimate")
    result = run_positioning(stage, pos, vision=stage.vision)
    assert result.success
    assert np.all(np.abs(np.array([0.3, -0.25]) - stage.pos) <= 0.01)
    assert all(0 < s < 0.002 for s in result.error_sd_um)


def test_travel_limit_aborts():
    stage = TinyStage(0.0, 0.0, travel_um=0.5)
    pos = Positioner((3.0, 0.0), _paper(), MODELS, stop_on="encoder")
    result = run_positioning(stage, pos)
    assert not result.success and result.reason == "travel limit"


def test_online_gain_adapts_to_a_weaker_motor():
    built = []

    def factory(i, model):
        built.append((i, model))
        return make_controller("greedy", model, 0.02, confidence=0.99, expected_sd_um=0.001)

    ctrls = [factory(i, m) for i, m in enumerate(MODELS)]
    built.clear()
    pos = Positioner(
        (0.0, 0.0), ctrls, MODELS, controller_factory=factory, adapt_gain=True, gain_estimators=(OnlineGainEstimator(weight=0.3),) * 2
    )
    x = 2.0
    for _ in range(30):
        out = pos.next((round(x / Q_UM), 0), VisionMeasurement((x, 0.0), ((1e-6, 0), (0, 1e-6))))
        if isinstance(out, PositioningResult):
            break
        x += 0.6 * MODELS[0].mean(out.voltages_v[0])  # the motor gives 60 % of its table
    assert pos.gains[0].gain < 0.9
    assert built and built[-1][0] == 0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"stop_on": "truth"}, "stop_on"), ({"max_pulses": 0}, "max_pulses"), ({"adapt_gain": True}, "controller_factory")],
)
def test_validation(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        Positioner((0.0, 0.0), _paper(), MODELS, **kwargs)
