"""Step models and the controllers: paper, greedy, dynamic programming."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon import paper
from daemon.control import (
    DPPolicy,
    GreedyController,
    OnlineGainEstimator,
    PaperController,
    RuleTable,
    StepModel,
    StopRule,
    candidate_voltages,
    make_controller,
)
from daemon.errors import CalibrationError, ConfigError

# A mirror-symmetric axis (so that controllers must be odd functions of the error).
SYMMETRIC = StepModel.from_table(
    [(s * v, s * m, sd, p) for s in (-1, 1) for v, m, sd, p in ((0.3, 0.04, 0.02, 0.2), (0.4, 0.13, 0.05, 0.07), (0.7, 0.25, 0.09, 0.004), (1.0, 1.2, 0.45, 0.0002))],
    axis="sym",
)


@pytest.fixture(scope="module")
def dp_sym() -> DPPolicy:
    # A coarse grid keeps the solve well under a second.
    return DPPolicy.solve(SYMMETRIC, 0.014, range_um=1.0, grid_step_um=0.002, voltage_step_v=0.05)


# -- step model -----------------------------------------------------------------------------
@pytest.mark.parametrize("axis", ["x", "y"])
def test_paper_model_reproduces_table1(axis):
    model = StepModel.paper(axis)
    for v, (m, s) in paper.TABLE1[axis].items():
        assert model.mean(v) == pytest.approx(m)
        assert model.sd(v) == pytest.approx(s)
        assert model.stall(v) == 0.0


def test_dead_band_interpolation_and_saturation():
    model = StepModel.paper("x", stall_probability=0.2, stall_falloff_v=0.1)
    assert model.mean(0.0) == 0.0 and model.stall(0.0) == 1.0
    assert model.mean(0.29) == 0.0 and model.mean(-0.29) == 0.0 and model.sd(0.2) == 0.0
    assert model.mean(0.35) == pytest.approx((0.041 + 0.134) / 2)
    assert model.sd(-0.55) == pytest.approx((0.05 + 0.094) / 2)
    # log-linear stall interpolation reproduces the exponential fall exactly
    assert model.stall(0.35) == pytest.approx(0.2 * np.exp(-0.5))
    v = np.array([-1.0, -0.3, 0.3, 1.0])
    assert np.all(np.sign(model.mean(v)) == np.sign(v))
    assert model.expected_step_um(0.3) == pytest.approx(0.8 * 0.041)
    assert model.step_variance_um2(0.3) == pytest.approx(0.8 * 0.02**2 + 0.2 * 0.8 * 0.041**2)


@pytest.mark.parametrize(
    ("rows", "field"),
    [
        ([(-1.0, 1.0, 0.1), (1.0, 1.0, 0.1)], "mean_um"),
        ([(-1.0, -1.0, -0.1), (1.0, 1.0, 0.1)], "sd_um"),
        ([(-1.0, -1.0, 0.1, 1.5), (1.0, 1.0, 0.1)], "stall_probability"),
        ([(0.5, 1.0, 0.1), (1.0, 1.0, 0.1)], "voltages_v"),
        ([(-1.0, -1.0, 0.1), (1.5, 1.0, 0.1)], "voltages_v"),
        ([(-1.0, -1.0), (1.0, 1.0, 0.1)], "row 0"),
    ],
)
def test_from_table_refuses_bad_rows(rows, field):
    with pytest.raises(CalibrationError, match=field):
        StepModel.from_table(rows)


def test_scaled_and_updated():
    model = StepModel.paper("y", stall_probability=0.1)
    assert model.scaled(1.1).mean(1.0) == pytest.approx(1.1 * 1.567)
    moved = model.updated(0.5, 0.2, weight=0.5)
    assert moved.mean(0.5) > model.mean(0.5)
    stalled = model.updated(0.5, 0.0, weight=0.5)
    assert stalled.stall(0.5) > model.stall(0.5) and stalled.mean(0.5) == model.mean(0.5)
    assert model.updated(0.1, 0.3) is model  # dead band: nothing learnt
    with pytest.raises(CalibrationError, match="gain"):
        model.scaled(0.0)


def test_online_gain_follows_a_drift():
    rng = np.random.default_rng(3)
    model = StepModel.paper("x")
    est = OnlineGainEstimator(weight=0.05)
    for _ in range(300):
        v = float(rng.choice([0.4, 0.7, 1.0, -0.4, -0.7, -1.0]))
        step = 1.25 * (model.mean(v) + model.sd(v) * rng.standard_normal())
        est = est.observe(model, v, step)
    assert est.gain == pytest.approx(1.25, rel=0.12)
    assert est.model(model).mean(1.0) == pytest.approx(est.gain * 1.212)


def test_candidate_voltages():
    model = StepModel.paper("y")
    v = candidate_voltages(model, 0.01)
    assert set(paper.TABLE1["y"]).issubset(set(v.tolist()))
    assert np.all(np.abs(v) <= 1.0) and np.all(np.abs(v) >= 0.35 - 1e-12)
    assert np.all(np.diff(v) > 0)


# -- stop rule -------------------------------------------------------------------------------
def test_stop_rule():
    published = StopRule(0.02)
    assert published.done(0.02) and published.done(-0.02) and not published.done(0.0201)
    sure = StopRule(0.02, confidence=0.999)
    assert sure.done(0.0, 0.002) and not sure.done(0.015, 0.002) and not sure.done(0.0, 0.02)
    assert sure.band_um(0.002) == pytest.approx(0.02 - 3.090 * 0.002, abs=1e-4)
    assert sure.done(sure.band_um(0.002) - 1e-6, 0.002)
    with pytest.raises(ConfigError, match="confidence"):
        StopRule(0.02, confidence=1.0)


# -- paper controller ------------------------------------------------------------------------
def test_paper_controller_is_table2_outside_the_band():
    ctrl = make_controller("paper", StepModel.paper("x"), 0.02)
    assert isinstance(ctrl, PaperController)
    table = RuleTable.paper("x")
    for e in np.linspace(-2, 2, 401):
        if abs(e) > 0.02:
            assert ctrl.choose(float(e)) == table.voltage(float(e))
        else:
            assert ctrl.choose(float(e)) == 0.0 and ctrl.done(float(e))


def test_paper_controller_below_its_band_uses_the_smallest_voltage():
    ctrl = make_controller("paper", StepModel.paper("x"), 0.01)
    assert ctrl.choose(0.015) == 0.3 and ctrl.choose(-0.015) == -0.3 and ctrl.choose(0.005) == 0.0


# -- greedy and DP ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def greedy_sym() -> GreedyController:
    return make_controller("greedy", SYMMETRIC, 0.02, confidence=0.99, expected_sd_um=0.002)  # type: ignore[return-value]


@settings(deadline=None, max_examples=60)
@given(e=st.floats(-3.0, 3.0))
def test_greedy_is_symmetric(greedy_sym, e):
    assert greedy_sym.choose(-e, 0.002) == pytest.approx(-greedy_sym.choose(e, 0.002))


@settings(deadline=None, max_examples=60)
@given(e=st.floats(-3.0, 3.0))
def test_dp_is_symmetric(dp_sym, e):
    # The grid is symmetric; an exact midpoint may round either way, so stay off them.
    i = (e + dp_sym.range_um) / dp_sym.grid_step_um
    if abs(i - round(i)) > 0.49:
        return
    assert dp_sym.voltage(-e) == pytest.approx(-dp_sym.voltage(e))


@pytest.mark.parametrize("name", ["greedy", "dp"])
def test_zero_inside_tolerance_and_toward_the_target_outside(name, dp_sym):
    ctrl = make_controller(name, SYMMETRIC, 0.02, confidence=0.99, expected_sd_um=0.002, dp_policy=dp_sym)
    for e in np.linspace(-0.012, 0.012, 25):
        assert ctrl.choose(float(e), 0.002) == 0.0
        assert ctrl.done(float(e), 0.002)
    for e in np.concatenate([np.linspace(-3, -0.02, 60), np.linspace(0.02, 3, 60)]):
        v = ctrl.choose(float(e), 0.002)
        assert np.sign(v) == np.sign(e) and abs(v) >= 0.3


@pytest.mark.parametrize("name", ["greedy", "dp"])
def test_mean_step_grows_with_the_error(name, dp_sym):
    """Monotone-ish: the chosen voltage's mean step follows the error, within one SD."""
    ctrl = make_controller(name, SYMMETRIC, 0.02, confidence=0.99, expected_sd_um=0.002, dp_policy=dp_sym)
    errors = np.linspace(0.03, 1.5, 150)
    steps = np.array([SYMMETRIC.mean(ctrl.choose(float(e), 0.002)) for e in errors])
    sds = np.array([SYMMETRIC.sd(ctrl.choose(float(e), 0.002)) for e in errors])
    assert np.all(np.diff(steps) >= -2 * sds[1:])
    assert steps[-1] > 5 * steps[0]
    # Far away: the largest voltage toward the target.
    assert ctrl.choose(3.0, 0.002) == 1.0 and ctrl.choose(-3.0, 0.002) == -1.0


def test_greedy_honours_stalls():
    # Same steps, one direction stalls half the time: the landing chance must drop there.
    rows = [(-1.0, -1.0, 0.3, 0.0), (-0.3, -0.05, 0.02, 0.5), (0.3, 0.05, 0.02, 0.0), (1.0, 1.0, 0.3, 0.0)]
    model = StepModel.from_table(rows)
    g = GreedyController(model, StopRule(0.02), 0.02)
    _, p_neg = g.landing_probability(-0.05)
    _, p_pos = g.landing_probability(0.05)
    assert p_pos.max() == pytest.approx(2 * p_neg.max(), rel=0.02)


def test_dp_value_grows_away_from_the_band(dp_sym):
    e = np.array([0.02, 0.1, 0.5, 1.0])
    vals = [dp_sym.expected_pulses(float(x)) for x in e]
    assert vals[0] >= 1.0
    assert vals[1] <= vals[2] <= vals[3]
    assert dp_sym.expected_pulses(0.0) == 0.0


def test_make_controller_refuses():
    with pytest.raises(ConfigError, match="controller"):
        make_controller("pid", SYMMETRIC)
    with pytest.raises(ConfigError, match="never"):
        make_controller("greedy", SYMMETRIC, 0.01, confidence=0.999, expected_sd_um=0.01)
