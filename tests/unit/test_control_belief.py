"""The belief controller (pulse or hold on the estimate and its SD) and the deadline bound."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.control import (
    BeliefController,
    BeliefPolicy,
    Positioner,
    StepModel,
    StopRule,
    VisionMeasurement,
    deadline_probability,
    make_controller,
    run_positioning,
)
from daemon.control.factory import belief_levels, belief_sd_levels, build_controllers
from daemon.errors import ConfigError
from daemon.sim import SimulatedStage

# A mirror-symmetric axis (so that the policy must be an odd function of the error).
SYMMETRIC = StepModel.from_table(
    [(s * v, s * m, sd, p) for s in (-1, 1) for v, m, sd, p in ((0.3, 0.04, 0.02, 0.2), (0.4, 0.13, 0.05, 0.07), (0.7, 0.25, 0.09, 0.004), (1.0, 1.2, 0.45, 0.0002))],
    axis="sym",
)
STOP = StopRule(0.005, 0.99)
LEVELS = belief_sd_levels(0.02, 0.0014, 8)
# A coarse grid keeps each solve well under a second.
COARSE = {"range_um": 0.2, "grid_step_um": 0.001, "voltage_step_v": 0.05}


@pytest.fixture(scope="module")
def policy() -> BeliefPolicy:
    return BeliefPolicy.solve(SYMMETRIC, STOP, LEVELS, **COARSE)


@settings(deadline=None, max_examples=60)
@given(e=st.floats(-1.0, 1.0), k=st.integers(0, 7))
def test_belief_is_symmetric(policy, e, k):
    i = (e + policy.range_um) / policy.grid_step_um
    if abs(e) <= policy.range_um and abs(i - round(i)) > 0.49:
        return  # an exact midpoint of the grid may round either way
    assert policy.voltage(-e, LEVELS[k]) == pytest.approx(-policy.voltage(e, LEVELS[k]))


def test_holds_where_more_frames_can_certify_and_pulses_where_surely_out(policy):
    ctrl = BeliefController(policy, STOP)
    b1, b8 = STOP.band_um(LEVELS[0]), STOP.band_um(LEVELS[-1])
    e = 0.5 * (b1 + b8)  # inside the tolerance, outside what one frame can certify
    assert not ctrl.done(e, LEVELS[0]) and ctrl.choose(e, LEVELS[0]) == 0.0
    assert ctrl.done(e, LEVELS[-1]) and ctrl.choose(e, LEVELS[-1]) == 0.0
    for err in np.concatenate([np.linspace(-1.0, -0.012, 40), np.linspace(0.012, 1.0, 40)]):
        for sd in (LEVELS[0], LEVELS[-1]):
            v = ctrl.choose(float(err), sd)
            assert np.sign(v) == np.sign(err) and abs(v) >= 0.3


def test_values_are_zero_in_the_band_and_grow_away_from_it(policy):
    inside = np.abs(policy.grid_um)[None, :] <= policy.band_um[:, None]
    assert np.all(policy.value[inside] == 0.0) and np.all(policy.value[~inside] >= 1.0)
    assert np.all(np.diff(policy.band_um) > 0)  # more frames, a wider band the stop rule accepts
    ticks = [policy.expected_ticks(e, LEVELS[0]) for e in (0.01, 0.1, 0.19)]
    assert 1.0 <= ticks[0] and ticks[1] <= ticks[2]


def test_risk_weighs_the_tail():
    # Certainty-equivalent ticks exceed the mean once the spread is charged.
    risky = BeliefPolicy.solve(SYMMETRIC, STOP, LEVELS, risk_per_tick=0.03, **COARSE)
    plain = BeliefPolicy.solve(SYMMETRIC, STOP, LEVELS, **COARSE)
    assert risky.expected_ticks(0.1, LEVELS[0]) > plain.expected_ticks(0.1, LEVELS[0])


def test_deadline_bound_is_a_probability_and_bounds_the_policy(policy):
    grid, w = deadline_probability(SYMMETRIC, STOP, LEVELS, 150, **COARSE)
    assert w.shape == (151, grid.size)
    assert np.all((w >= 0) & (w <= 1 + 1e-9))
    assert np.all(np.diff(w, axis=0) >= -1e-9)  # a later deadline is never harder
    inside = np.abs(grid) <= STOP.band_um(LEVELS[0])
    assert np.all(w[0, inside] == 1.0) and np.all(w[0, ~inside] == 0.0)
    # No policy beats the bound: E[T] = Σ_N P(T > N) >= Σ_N (1 − W_N) for the solved policy too.
    for e in (0.02, 0.05, 0.1):
        i = int(np.argmin(np.abs(grid - e)))
        assert policy.expected_ticks(e, LEVELS[0]) >= float(np.sum(1.0 - w[:, i])) - 0.05


def test_make_controller_and_refusals(policy):
    ctrl = make_controller("belief", SYMMETRIC, 0.005, confidence=0.99, belief_policy=policy)
    assert isinstance(ctrl, BeliefController) and ctrl.name == "belief"
    with pytest.raises(ConfigError, match="decreasing"):
        BeliefPolicy.solve(SYMMETRIC, STOP, [0.001, 0.002], **COARSE)
    with pytest.raises(ConfigError, match="accepts no estimate"):
        BeliefPolicy.solve(SYMMETRIC, StopRule(0.001, 0.99), [0.002, 0.0015], **COARSE)
    with pytest.raises(ConfigError, match="risk_per_tick"):
        BeliefPolicy.solve(SYMMETRIC, STOP, LEVELS, risk_per_tick=0.7, **COARSE)


def test_positions_within_5_nm_on_the_simulated_stage():
    stage = SimulatedStage.from_config(None, seed=5)
    cfg = stage.config.stage
    models = tuple(StepModel.from_table([(v, m, s, stage.step_stats(i, v)[2]) for v, m, s in ax.profile], axis=n)
                   for i, (n, ax) in enumerate((("x", cfg.x), ("y", cfg.y))))
    policies = [BeliefPolicy.solve(m, STOP, belief_sd_levels(0.02, 0.0014, 16), range_um=0.2, grid_step_um=0.0005,
                                   voltage_step_v=0.02) for m in models]
    ctrls, comps = build_controllers("belief", models, 0.005, confidence=0.99, vision_sd_um=0.0014,
                                     dp_policies=policies)
    assert all(isinstance(c, BeliefController) for c in ctrls) and comps[0].after_stalls == 4
    rng = np.random.default_rng(1)
    cov = ((0.0014**2, 0.0), (0.0, 0.0014**2))

    def vision() -> VisionMeasurement:
        p = stage.truth().position_um
        return VisionMeasurement((p[0] + rng.normal(0, 0.0014), p[1] + rng.normal(0, 0.0014)), cov)

    for _ in range(3):
        target = np.array([100.0, -50.0]) + rng.uniform(0, 0.02, 2)
        stage.set_true_position(*(target + rng.uniform(-0.3, 0.3, 2)))
        r = run_positioning(stage, Positioner(tuple(target), ctrls, models, compensators=comps, max_pulses=300), vision)
        assert r.success, r
        assert np.all(np.abs(target - np.array(stage.truth().position_um)) <= 0.005)


def test_belief_levels_hold_longer_at_finer_tolerances():
    assert len(belief_levels(0.005, 0.99, 0.02, 0.0014)) == 16
    assert len(belief_levels(0.002, 0.99, 0.02, 0.0014)) == 32
