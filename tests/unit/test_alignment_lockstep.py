"""Characteristic-matrix search and alignment on the simulated stage, with real vision, seeded."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from daemon.control.alignment import (
    AlignmentConfig,
    AlignmentResult,
    AlignmentStepper,
    AwaitFrame,
    IdentificationStepper,
    paper_positioner_factory,
)
from daemon.procedures import AlignProcedure, CalibrationCheck, Done, Failed, IdentifyProcedure, run_procedure
from daemon.control.characteristic import CharacteristicMatrix, default_move_pattern
from daemon.control.policy import make_controller
from daemon.control.positioning import Positioner
from daemon.control.steps import StepModel
from daemon.errors import CalibrationError
from daemon.paper import TABLE4_CASE_I, TABLE4_CASE_II, TABLE5
from daemon.sim import SimulatedStage
from daemon.vision import find_fiducial

A_I = np.array(TABLE4_CASE_I)


def _stage(seed: int, matrix=TABLE4_CASE_I, **stage: object) -> SimulatedStage:
    config = {"camera": {"image_from_stage": [list(r) for r in matrix]}}
    if stage:
        config["stage"] = stage
    return SimulatedStage.from_config(config, seed=seed)


def _identify(stage: SimulatedStage, **kwargs: object) -> CharacteristicMatrix:
    stepper = IdentificationStepper(paper_positioner_factory(0.05), **kwargs)
    out = run_procedure(stage, IdentifyProcedure(stepper), find_fiducial)
    if isinstance(out, Failed):
        raise CalibrationError(out.reason)
    return out.artifact


@pytest.mark.parametrize(("seed", "a_true"), [(1, TABLE4_CASE_I), (2, TABLE4_CASE_II)], ids=["case I", "case II"])
def test_identification_recovers_table4_within_0p1_percent(seed: int, a_true) -> None:
    a_true = np.array(a_true)
    stage = _stage(seed, a_true)
    start_um = stage.truth().position_um
    matrix = _identify(stage)
    # Every element within 0.1 % of the matrix's scale (|A|max ~ 3.5 px/µm): relative to the
    # 0.00076 off-diagonal element itself, 0.1 % would be 3e-6 px, far below any camera.
    error = np.abs(matrix.matrix - a_true) / np.abs(a_true).max()
    assert error.max() < 1e-3, matrix.matrix
    assert matrix.n_moves == len(default_move_pattern()) + 1
    assert matrix.condition_number == pytest.approx(np.linalg.cond(a_true), rel=1e-3)
    # The search ends back near where it started.
    assert np.allclose(stage.truth().position_um, start_um, atol=0.1)


def test_identification_refuses_a_mirrored_camera() -> None:
    stage = _stage(3, A_I @ np.diag([1.0, -1.0]))
    with pytest.raises(CalibrationError, match="det"):
        _identify(stage, moves_um=default_move_pattern(sizes_um=(5.0,)))


@pytest.mark.parametrize("case", list(TABLE5))
def test_alignment_converges_from_the_papers_worked_cases(case: str) -> None:
    stage = _stage(4)
    matrix = CharacteristicMatrix.from_matrix(A_I)
    target_px = stage.camera.center_px_for((0.0, 0.0))
    x0_um, y0_um = TABLE5[case]["start_um"]
    stage.set_true_position(x0_um, y0_um)
    config = AlignmentConfig(tolerance_um=0.020, margin_um=0.003)
    stepper = AlignmentStepper(matrix, target_px, paper_positioner_factory(0.020, stop_on="estimate"), config)
    result = run_procedure(stage, AlignProcedure(stepper), find_fiducial).artifact
    assert result.success, result
    assert result.reason == "within tolerance"
    assert all(abs(e) <= 0.017 for e in result.residual_um)
    # Ground truth agrees with what the camera measured (to a few nm).
    true_error_um = np.array(stage.truth().position_um)
    assert np.all(np.abs(true_error_um) <= 0.020)
    assert np.allclose(true_error_um, -np.array(result.residual_um), atol=0.005)
    assert result.iterations == len(result.history) >= 2
    assert result.pulses == sum(it.pulses for it in result.history) > 0


def test_identified_matrix_then_seeded_alignments_converge() -> None:
    """Fig. 15: search the matrix, then align several masks with a better controller."""
    stage = _stage(5)
    matrix = _identify(stage, moves_um=default_move_pattern(sizes_um=(10.0, 20.0)))
    target_px = stage.camera.center_px_for((0.0, 0.0))
    models = (StepModel.paper("x"), StepModel.paper("y"))
    controllers = [make_controller("greedy", m, 0.020, expected_sd_um=0.002) for m in models]

    def factory(target_um, max_pulses):
        return Positioner(target_um, controllers, models, stop_on="estimate", max_pulses=max_pulses)

    rng = np.random.default_rng(5)
    for _ in range(4):
        stage.set_true_position(*rng.uniform(-0.5, 0.5, 2))
        stepper = AlignmentStepper(matrix, target_px, factory, AlignmentConfig(margin_um=0.003))
        result = run_procedure(stage, AlignProcedure(stepper), find_fiducial).artifact
        assert result.success, result
        assert np.all(np.abs(stage.truth().position_um) <= 0.020)
        assert result.pulses <= 40


# -- the stepper's bounds, with a stand-in for vision that reads the simulator's truth ----------
@dataclass(frozen=True)
class _Mark:
    found: bool
    reason: str = ""
    center_px: tuple[float, float] = (float("nan"), float("nan"))
    covariance_px2: object = None


def _truth_locate(stage: SimulatedStage, found: bool = True):
    # A test double for the failure paths: the mark's true centre, or "not found".
    def locate(_image: np.ndarray) -> _Mark:
        if not found:
            return _Mark(False, "no circle")
        return _Mark(True, "", stage.truth().mark_center_px, np.eye(2) * 1e-4)

    return locate


def test_alignment_reports_a_lost_mark() -> None:
    stage = _stage(6)
    stepper = AlignmentStepper(CharacteristicMatrix.from_matrix(A_I), (383.5, 246.5), paper_positioner_factory())
    result = run_procedure(stage, AlignProcedure(stepper), _truth_locate(stage, found=False)).artifact
    assert not result.success
    assert result.reason == "mark not found: no circle"
    assert result.pulses == 0 and result.iterations == 0
    assert np.all(np.isnan(result.residual_um))


def test_alignment_stops_after_bounded_pulses() -> None:
    stage = _stage(7)
    stage.set_true_position(20.0, -15.0)  # far: needs many more pulses than allowed
    config = AlignmentConfig(max_pulses=5, positioning_max_pulses=5)
    stepper = AlignmentStepper(CharacteristicMatrix.from_matrix(A_I), stage.camera.center_px_for((0, 0)), paper_positioner_factory(), config)
    result = run_procedure(stage, AlignProcedure(stepper), _truth_locate(stage)).artifact
    assert not result.success
    assert result.reason == "max pulses"
    assert result.pulses == 5
    assert abs(result.residual_um[0]) > 1.0


def test_alignment_stops_after_bounded_iterations() -> None:
    stage = _stage(8)
    stage.set_true_position(0.3, 0.3)
    # A matrix 3x too large makes every move a third of what is needed: many iterations.
    stepper = AlignmentStepper(
        CharacteristicMatrix.from_matrix(A_I * 3.0),
        stage.camera.center_px_for((0, 0)),
        paper_positioner_factory(),
        AlignmentConfig(max_iterations=1),
    )
    unchecked = CalibrationCheck(stepper.matrix, stage.um_per_count, sigmas=float("inf"))  # the bound alone
    result = run_procedure(stage, AlignProcedure(stepper, unchecked), _truth_locate(stage)).artifact
    assert not result.success and result.reason == "max iterations"
    assert result.iterations == 2


@pytest.mark.parametrize("scale", [10.0, 3.0, 0.1])
def test_a_matrix_that_does_not_describe_the_stage_is_caught_not_a_false_success(scale: float) -> None:
    stage = _stage(12)
    stage.set_true_position(0.4, -0.3)
    stepper = AlignmentStepper(CharacteristicMatrix.from_matrix(A_I * scale), stage.camera.center_px_for((0, 0)),
                               paper_positioner_factory(0.020, stop_on="estimate"), AlignmentConfig(margin_um=0.003))
    out = run_procedure(stage, AlignProcedure(stepper), find_fiducial)
    assert isinstance(out, Failed) and out.reason.startswith("calibration does not match this stage"), out


def test_the_right_matrix_passes_the_check_on_every_alignment() -> None:
    stage = _stage(13)
    matrix = CharacteristicMatrix.from_matrix(A_I)
    rng = np.random.default_rng(13)
    for _ in range(10):
        stage.set_true_position(*rng.uniform(-0.5, 0.5, 2))
        stepper = AlignmentStepper(matrix, stage.camera.center_px_for((0, 0)),
                                   paper_positioner_factory(0.020, stop_on="estimate"), AlignmentConfig(margin_um=0.003))
        out = run_procedure(stage, AlignProcedure(stepper), find_fiducial)
        assert isinstance(out, Done), out.reason


def test_stepper_protocol_measure_first() -> None:
    stage = _stage(9)
    stage.set_true_position(0.2, 0.0)
    config = AlignmentConfig(frames_per_measurement=3, adaptive_frames=False)  # a fixed count
    stepper = AlignmentStepper(CharacteristicMatrix.from_matrix(A_I), stage.camera.center_px_for((0, 0)), paper_positioner_factory(), config)
    locate = _truth_locate(stage)
    counts = stage.read().counts
    assert isinstance(stepper.next(counts, None), AwaitFrame)
    assert isinstance(stepper.next(counts, locate(None)), AwaitFrame)
    assert isinstance(stepper.next(counts, locate(None)), AwaitFrame)
    out = stepper.next(counts, locate(None))  # third frame: measured, first pulse
    assert not isinstance(out, (AwaitFrame, AlignmentResult))
    assert out.voltages_v[0] < 0 and out.voltages_v[1] == 0.0  # the stage is at +0.2 µm, the target at 0
    assert stepper.abort("stopped").reason == "stopped"
