"""Kalman smoothing: consistency (NEES within chi-square bounds) and the measurement paths."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from daemon.control import AxisKalman, StageKalman, StepModel, quantisation_variance_um2
from daemon.errors import ConfigError

Q_UM = 0.02
VOLTAGES = np.array([-1.0, -0.7, -0.5, -0.4, -0.3, 0.3, 0.4, 0.5, 0.7, 1.0])


def _draw_step(model: StepModel, v: float, rng: np.random.Generator) -> float:
    """One pulse of the mixture the model describes (what a stage like the simulator does)."""
    if rng.random() < model.stall(v):
        return 0.0
    return float(model.mean(v) + model.sd(v) * rng.standard_normal())


def _encoder(x_um: float, phase: float) -> int:
    # counts = floor(x / q + phase): with phase 0.5, counts · q is the middle of the cell.
    return math.floor(x_um / Q_UM + phase)


def _nees_runs(use_encoder: bool, vision_sd_um: float | None, runs: int = 150, steps: int = 20, seed: int = 7):
    """Per-step NEES (runs, steps) of the per-axis filter on simulated pulses."""
    rng = np.random.default_rng(seed)
    model = StepModel.paper("x", stall_probability=0.2)
    nees = np.empty((runs, steps))
    for r in range(runs):
        x_true = rng.uniform(-1, 1)
        kf = AxisKalman(x0_um=x_true + rng.normal(0, 0.05), p0_um2=0.05**2, um_per_count=Q_UM)
        for k in range(steps):
            v = float(rng.choice(VOLTAGES))
            x_true += _draw_step(model, v, rng)
            kf.predict(v, model)
            if use_encoder:
                kf.update_encoder(_encoder(x_true, 0.5))
            if vision_sd_um is not None:
                kf.update_vision(x_true + rng.normal(0, vision_sd_um), vision_sd_um**2)
            else:
                kf.update(None)
            nees[r, k] = (x_true - kf.x_um) ** 2 / kf.P_um2
    return nees


@pytest.mark.parametrize(
    ("use_encoder", "vision_sd_um"),
    [(True, None), (False, 0.002), (True, 0.002), (True, 0.005)],
    ids=["encoder", "vision", "fused-2nm", "fused-5nm"],
)
def test_nees_within_chi_square_bounds(use_encoder, vision_sd_um):
    nees = _nees_runs(use_encoder, vision_sd_um)
    runs, steps = nees.shape
    # At each step, the sum over independent runs is chi-square with `runs` dof if consistent.
    lo, hi = chi2.ppf([0.005, 0.995], runs) / runs
    per_step = nees.mean(axis=0)
    inside = np.mean((per_step >= lo) & (per_step <= hi))
    # The quantised encoder and the stall mixture are not Gaussian: allow a few misses,
    # but the average over all steps must be close to 1 (not over- or under-confident).
    assert inside >= 0.85, (per_step, lo, hi)
    assert 0.85 <= nees.mean() <= 1.15


def test_stage_filter_nees_with_correlated_vision():
    rng = np.random.default_rng(11)
    models = (StepModel.paper("x", 0.2), StepModel.paper("y", 0.2))
    # A vision covariance carried through a characteristic matrix: correlated axes.
    m = np.linalg.inv(np.array([[3.50084, 0.00076], [0.10049, 3.60154]]))
    cov_px = np.array([[0.01**2, 0.3 * 0.01**2], [0.3 * 0.01**2, 0.012**2]])
    cov_um2 = m @ cov_px @ m.T
    chol = np.linalg.cholesky(cov_um2)
    runs, steps = 120, 15
    nees = np.empty((runs, steps))
    for r in range(runs):
        x = rng.uniform(-1, 1, 2)
        kf = StageKalman(x + rng.normal(0, 0.05, 2), 0.05**2)
        for k in range(steps):
            v = rng.choice(VOLTAGES, 2)
            x = x + np.array([_draw_step(models[i], float(v[i]), rng) for i in range(2)])
            kf.predict(v, models)
            kf.update_encoder([_encoder(x[0], 0.5), _encoder(x[1], 0.5)])
            kf.update_vision(x + chol @ rng.standard_normal(2), cov_um2)
            e = x - kf.x_um
            nees[r, k] = e @ np.linalg.solve(kf.P_um2, e)
    lo, hi = chi2.ppf([0.005, 0.995], 2 * runs) / runs
    per_step = nees.mean(axis=0)
    assert np.mean((per_step >= lo) & (per_step <= hi)) >= 0.85
    assert 2 * 0.85 <= nees.mean() <= 2 * 1.15


def test_no_measurement_is_a_prediction():
    kf = AxisKalman(0.0, 1e-4)
    model = StepModel.paper("x")
    kf.predict(1.0, model)
    x, p = kf.x_um, kf.P_um2
    assert x == pytest.approx(1.212) and p == pytest.approx(1e-4 + 0.48**2)
    kf.update(None)
    kf.update_encoder(None)
    kf.update_vision(None)
    assert (kf.x_um, kf.P_um2) == (x, p)


def test_encoder_variance_and_repeated_counts():
    kf = AxisKalman(0.0, 1.0, um_per_count=Q_UM, encoder_noise_um=0.001)
    assert kf.encoder_variance_um2 == pytest.approx(Q_UM**2 / 12 + 0.001**2)
    assert quantisation_variance_um2(0.02) == pytest.approx(0.02**2 / 12)
    assert kf.update_encoder(5)
    p = kf.P_um2
    assert kf.x_um == pytest.approx(0.1, abs=1e-3)
    # The same count again carries no new information about its quantisation error.
    assert not kf.update_encoder(5)
    assert kf.P_um2 == p
    assert kf.update_encoder(6)


def test_encoder_offset_for_a_truncating_scale():
    kf = AxisKalman(0.0, 1.0, um_per_count=Q_UM, encoder_offset_counts=0.5)
    kf.update_encoder(10)
    assert kf.x_um == pytest.approx(10.5 * Q_UM, abs=1e-4)


def test_stage_filter_partial_encoder_update():
    kf = StageKalman([0.0, 0.0], 1.0)
    assert kf.update_encoder([3, 4]) == (True, True)
    p = kf.P_um2
    kf.predict([0.3, 0.0], (StepModel.paper("x"), StepModel.paper("y")))
    assert kf.update_encoder([5, 4]) == (True, False)
    assert kf.P_um2[1, 1] == pytest.approx(p[1, 1])
    assert kf.x_um[0] == pytest.approx(0.1, abs=0.01)


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda: AxisKalman(0.0, 0.0), "p0_um2"),
        (lambda: AxisKalman(0.0, 1.0).update_vision(0.1), "variance_um2"),
        (lambda: AxisKalman(0.0, 1.0).update_vision(0.1, -1.0), "variance_um2"),
        (lambda: StageKalman([0, 0], 1.0).update_vision([0.1, 0.1], np.zeros((2, 2))), "R"),
        (lambda: StageKalman([0, 0], np.ones((2, 2))), "p0_um2"),
        (lambda: AxisKalman(0.0, 1.0, um_per_count=0.0), "um_per_count"),
    ],
)
def test_invalid_inputs_name_the_field(call, field):
    with pytest.raises(ConfigError, match=field):
        call()


@pytest.mark.parametrize("axis", ["x", "y"])
def test_step_model_answers_one_voltage_as_it_answers_an_array(axis):
    # the controllers ask one voltage at a time (a plain-float path); it must agree with the
    # array path everywhere: both directions, between and beyond rows, the dead band, 0, NaN
    m = StepModel.paper(axis).scaled(1.07)
    rng = np.random.default_rng(1)
    vs = [*np.round(rng.uniform(-1.2, 1.2, 2000), 4), 0.0, -0.0, 0.3, -0.3, 0.35, -0.35, 1.0, -1.0, 1.5, -1.5,
          0.29, -0.29, 0.7, 0.4, -0.4, math.nan]
    for name in ("mean", "sd", "stall", "expected_step_um", "step_variance_um2"):
        a = getattr(m, name)(np.asarray(vs, dtype=float))
        b = np.array([getattr(m, name)(float(v)) for v in vs])
        assert all(isinstance(getattr(m, name)(float(v)), float) for v in vs[:5])
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=0, err_msg=name)
