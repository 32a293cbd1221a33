"""The simulated stage: Table 1 statistics, stalls, dead band, limits, scales, determinism, config."""

from __future__ import annotations

import math

import numpy as np
import pytest

from daemon import paper
from daemon.errors import ConfigError, StageError
from daemon.sim import SimulatedStage

NO_STALL = {"stage": {"x": {"stall_probability": 0.0}, "y": {"stall_probability": 0.0}}}
N_PULSES = 2000


def _steps(stage: SimulatedStage, axis: int, v: float, n: int) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        before = stage.truth().position_um[axis]
        stage.pulse(v if axis == 0 else 0.0, v if axis == 1 else 0.0)
        out[i] = stage.truth().position_um[axis] - before
    return out


@pytest.mark.parametrize("axis_name", ["x", "y"])
def test_table1_mean_and_sd_reproduced(axis_name: str) -> None:
    axis = 0 if axis_name == "x" else 1
    stage = SimulatedStage.from_config(NO_STALL, seed=11)
    for v, (mean, sd) in paper.TABLE1[axis_name].items():
        d = _steps(stage, axis, v, N_PULSES)
        # 4.5 standard errors: a false alarm in ~1e-5 of runs per check
        assert abs(d.mean() - mean) < 4.5 * sd / math.sqrt(N_PULSES), (axis_name, v, d.mean())
        assert abs(d.std(ddof=1) - sd) < 4.5 * sd / math.sqrt(2 * (N_PULSES - 1)), (axis_name, v, d.std())


@pytest.mark.parametrize("axis_name", ["x", "y"])
def test_stall_rate_matches_config(axis_name: str) -> None:
    axis = 0 if axis_name == "x" else 1
    p0, falloff = 0.3, 0.1
    cfg = {"stage": {axis_name: {"stall_probability": p0, "stall_falloff_v": falloff}}}
    stage = SimulatedStage.from_config(cfg, seed=5)
    volts = sorted(paper.TABLE1[axis_name])
    vmin_pos = min(v for v in volts if v > 0)
    vmin_neg = max(v for v in volts if v < 0)
    for v in (vmin_pos, vmin_pos + 0.1, vmin_neg):
        d = _steps(stage, axis, v, N_PULSES)
        vmin = vmin_pos if v > 0 else vmin_neg
        p = p0 * math.exp(-(abs(v) - abs(vmin)) / falloff)
        frac = float(np.mean(d == 0.0))
        assert abs(frac - p) < 4.5 * math.sqrt(p * (1 - p) / N_PULSES) + 1e-9, (v, frac, p)


def test_dead_band_and_interpolation() -> None:
    stage = SimulatedStage.from_config(NO_STALL, seed=1)
    assert np.all(_steps(stage, 0, 0.29, 50) == 0.0)
    assert np.all(_steps(stage, 1, -0.34, 50) == 0.0)
    mean, sd, _ = stage.step_stats(0, 0.55)  # halfway between 0.4 and 0.7
    assert mean == pytest.approx((0.134 + 0.249) / 2)
    assert sd == pytest.approx((0.051 + 0.09) / 2)


def test_voltage_out_of_range_or_nan_rejected_and_nothing_moves() -> None:
    stage = SimulatedStage.from_config(None, seed=1)
    before = stage.read()
    for vx, vy in ((1.01, 0.0), (0.0, -1.5), (math.nan, 0.0), (0.0, math.inf)):
        with pytest.raises(StageError, match="v[xy]"):
            stage.pulse(vx, vy)
    assert stage.read() == before


def test_travel_limits_hold_and_flag() -> None:
    stage = SimulatedStage.from_config({"stage": {"x": {"travel_um": [-5.0, 5.0]}}}, seed=2)
    stage.set_true_position(4.0, 0.0)
    for _ in range(20):
        r = stage.pulse(1.0, 0.0)
    assert stage.truth().position_um[0] == 5.0
    assert r.at_max == (True, False) and r.at_min == (False, False)
    for _ in range(40):
        r = stage.pulse(-1.0, 0.0)
    assert stage.truth().position_um[0] == -5.0 and r.at_min == (True, False)
    with pytest.raises(StageError, match="outside travel"):
        stage.set_true_position(6.0, 0.0)


@pytest.mark.parametrize("phase", [0.0, 0.25, 0.5, 0.9])
def test_encoder_quantisation(phase: float) -> None:
    stage = SimulatedStage.from_config({"stage": {"encoder_phase": [phase, phase]}}, seed=3)
    rng = np.random.default_rng(0)
    for x in rng.uniform(-3, 3, 200):
        r = stage.set_true_position(float(x), float(-x))
        assert r.counts == (math.floor(x / 0.02 + phase), math.floor(-x / 0.02 + phase))


def test_encoder_noise_spreads_counts() -> None:
    stage = SimulatedStage.from_config({"stage": {"encoder_noise_um": 0.02}}, seed=3)
    counts = {stage.set_true_position(0.011, 0.0).counts[0] for _ in range(200)}
    assert len(counts) >= 3


def test_home_finds_reference_within_one_count() -> None:
    stage = SimulatedStage.from_config({"stage": {"start_um": [12.3, -4.5]}}, seed=4)
    assert not stage.read().homed
    r = stage.home()
    assert r.homed and abs(r.counts[0]) <= 1 and abs(r.counts[1]) <= 1
    assert all(abs(p) <= 0.01 for p in stage.truth().position_um)


def test_drift_changes_step_size() -> None:
    stage = SimulatedStage.from_config({**NO_STALL, "stage": {**NO_STALL["stage"], "x": {
        "stall_probability": 0.0, "drift_rate_per_pulse": 0.001}}}, seed=6)
    early = _steps(stage, 0, 1.0, 300).mean()
    _steps(stage, 0, -1.0, 400)
    late = _steps(stage, 0, 1.0, 300).mean()
    assert late > early * 1.5


def test_same_seed_same_trajectory_and_frames_bit_for_bit() -> None:
    def run(seed: int, with_frames: bool) -> tuple[list, list]:
        stage = SimulatedStage.from_config({"camera": {"dust_count": 3, "vibration_sd_px": 0.1}}, seed=seed)
        rng = np.random.default_rng(42)
        traj, frames = [], []
        for v in rng.choice([-1.0, -0.4, 0.3, 0.7, 1.0], size=(30, 2)):  # 30 pulses and frames a run
            traj.append((stage.pulse(float(v[0]), float(v[1])), stage.truth()))
            if with_frames:
                frames.append(stage.frame()[0].tobytes())
        return traj, frames

    a, fa = run(7, True)
    b, fb = run(7, True)
    c, _ = run(7, False)
    d, _ = run(8, False)
    assert a == b and fa == fb
    assert [t for t in a] == [t for t in c]  # rendering frames does not change the trajectory
    assert a != d


def test_frame_truth_follows_the_image_from_stage_matrix() -> None:
    stage = SimulatedStage.from_config({"camera": {"read_noise": 0.0, "shot_noise_gain": 0.0,
                                                   "illumination_falloff": 0.0}}, seed=1)
    stage.set_true_position(10.0, -20.0)
    img, ft = stage.frame()
    a = np.asarray(paper.TABLE4_CASE_I)
    expect = np.array([383.5, 246.5]) + a @ np.array([10.0, -20.0])
    assert ft.center_px == pytest.approx(tuple(expect), abs=1e-9)
    assert stage.truth().mark_center_px == pytest.approx(tuple(expect), abs=1e-9)
    # the rendered image is centred where the truth says (intensity-weighted centroid)
    w = 190.0 - img.astype(float)
    ys, xs = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    assert (w * xs).sum() / w.sum() == pytest.approx(expect[0], abs=2e-3)
    assert (w * ys).sum() / w.sum() == pytest.approx(expect[1], abs=2e-3)
    assert w.sum() / 150.0 == pytest.approx(math.pi * ft.radius_px**2, rel=2e-3)


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ({"stage": {"x": {"stall_probability": 2.0}}}, "stage.x.stall_probability"),
        ({"stage": {"y": {"profile": "wrong"}}}, "stage.y.profile"),
        ({"stage": {"x": {"profile": [[0.3, -0.1, 0.01], [-0.3, -0.1, 0.01]]}}}, "profile"),
        ({"stage": {"x": {"travel_um": [5.0, -5.0]}}}, "travel_um"),
        ({"stage": {"um_per_count": -1}}, "stage.um_per_count"),
        ({"stage": {"bogus": 1}}, "stage.bogus"),
        ({"camera": {"polarity": "green"}}, "camera.polarity"),
        ({"camera": {"blur_sigma_px": "wide"}}, "camera.blur_sigma_px"),
        ({"camera": {"image_from_stage": [[1.0, 2.0], [2.0, 4.0]]}}, "image_from_stage"),
        ({"station": "a/b"}, "station"),
        ({"process": {"state_rate_hz": 0}}, "process.state_rate_hz"),
    ],
)
def test_bad_config_rejected_naming_the_key(override: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.").replace("[", r"\[")):
        SimulatedStage.from_config(override, seed=0)


def test_corrupt_toml_file_rejected(tmp_path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[stage\nx = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        SimulatedStage.from_config(p)
    with pytest.raises(ConfigError, match="not found"):
        SimulatedStage.from_config(tmp_path / "missing.toml")


def test_shipped_config_equals_defaults() -> None:
    from pathlib import Path

    from daemon.sim.stage import load_sim_config

    shipped = load_sim_config(Path(__file__).parents[2] / "configs" / "sim.toml")
    default = load_sim_config(None)
    assert shipped.stage == default.stage and shipped.camera == default.camera
    assert shipped.process == default.process
