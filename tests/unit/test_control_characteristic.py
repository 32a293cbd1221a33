"""Identification of the characteristic matrix (Section 4) and its refusals."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from daemon.control.characteristic import (
    CharacteristicMatrix,
    IdentificationLimits,
    default_move_pattern,
    identify_characteristic_matrix,
)
from daemon.errors import CalibrationError
from daemon.paper import TABLE4_CASE_I, TABLE4_CASE_II

A_I = np.array(TABLE4_CASE_I)
A_II = np.array(TABLE4_CASE_II)


@pytest.mark.parametrize("a_true", [A_I, A_II], ids=["case I", "case II"])
def test_exact_moves_recover_matrix(a_true: np.ndarray) -> None:
    moves_um = default_move_pattern()
    result = identify_characteristic_matrix(moves_um, moves_um @ a_true.T)
    np.testing.assert_allclose(result.matrix, a_true, rtol=0, atol=1e-12)
    assert result.residual_rms_px < 1e-12
    assert result.n_moves == len(moves_um)
    assert result.residuals_px.shape == (len(moves_um), 2)
    assert result.condition_number == pytest.approx(np.linalg.cond(a_true))


def test_two_moves_are_enough() -> None:
    moves_um = np.array([[3.0, 0.0], [0.0, 4.0]])
    result = identify_characteristic_matrix(moves_um, moves_um @ A_I.T)
    np.testing.assert_allclose(result.matrix, A_I, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_noisy_moves_within_0p1_percent(seed: int) -> None:
    # Encoder quantisation (20 nm) on the stage moves and 0.01 px of vision noise on the image.
    rng = np.random.default_rng(seed)
    moves_true_um = default_move_pattern(sizes_um=(5.0, 10.0, 20.0))
    image_px = moves_true_um @ A_I.T + rng.normal(0.0, 0.01, moves_true_um.shape)
    phase_um = rng.uniform(0, 0.02, 2)
    moves_meas_um = np.round((moves_true_um + phase_um) / 0.02) * 0.02 - np.round(phase_um / 0.02) * 0.02
    result = identify_characteristic_matrix(moves_meas_um, image_px)
    err = np.abs(result.matrix - A_I) / np.abs(A_I).max()
    assert err.max() < 1e-3
    assert 0 < result.residual_rms_px < 0.1


def test_refuses_rank_deficient_moves() -> None:
    moves_um = np.array([[1.0, 0.0], [2.0, 0.0], [-3.0, 0.0]])
    with pytest.raises(CalibrationError, match="span both stage axes"):
        identify_characteristic_matrix(moves_um, moves_um @ A_I.T)


def test_refuses_ill_conditioned_moves() -> None:
    moves_um = np.array([[1.0, 0.0], [1.0, 0.001]])
    with pytest.raises(CalibrationError, match="max_moves_condition_number"):
        identify_characteristic_matrix(moves_um, moves_um @ A_I.T)


def test_refuses_ill_conditioned_matrix() -> None:
    a = np.array([[3.5, 3.4], [3.4, 3.5]])
    moves_um = default_move_pattern()
    with pytest.raises(CalibrationError, match="condition_number"):
        identify_characteristic_matrix(moves_um, moves_um @ a.T)
    # The limit is configurable.
    result = identify_characteristic_matrix(
        moves_um, moves_um @ a.T, IdentificationLimits(max_condition_number=100.0)
    )
    assert result.condition_number > 10


def test_refuses_singular_matrix() -> None:
    moves_um = default_move_pattern()
    image_px = np.zeros_like(moves_um)
    image_px[:, 0] = moves_um[:, 0] * 3.5
    with pytest.raises(CalibrationError, match="singular"):
        identify_characteristic_matrix(moves_um, image_px)


def test_refuses_mirrored_matrix() -> None:
    mirrored = A_I @ np.diag([1.0, -1.0])  # d < 0 and det < 0
    moves_um = default_move_pattern()
    with pytest.raises(CalibrationError, match="det"):
        identify_characteristic_matrix(moves_um, moves_um @ mirrored.T)
    # A setup that really is mirrored is accepted once configured so.
    limits = IdentificationLimits(expected_handedness=-1, expected_diagonal_signs=(1, -1))
    result = identify_characteristic_matrix(moves_um, moves_um @ mirrored.T, limits)
    assert result.determinant < 0


def test_refuses_sign_flipped_diagonal() -> None:
    flipped = -A_I  # det > 0 but both axes reversed: positive feedback on both
    moves_um = default_move_pattern()
    with pytest.raises(CalibrationError, match="wrong sign"):
        identify_characteristic_matrix(moves_um, moves_um @ flipped.T)


def test_refuses_large_residual_when_limited() -> None:
    moves_um = default_move_pattern()
    image_px = moves_um @ A_I.T
    image_px[3] += (5.0, -4.0)  # one wrong detection
    limits = IdentificationLimits(max_residual_rms_px=0.1)
    with pytest.raises(CalibrationError, match="residual_rms_px"):
        identify_characteristic_matrix(moves_um, image_px, limits)


@pytest.mark.parametrize(
    ("stage", "image", "match"),
    [
        (np.ones((4, 3)), np.ones((4, 2)), "stage_moves_um: expected shape"),
        (np.ones((4, 2)), np.ones(4), "image_moves_px: expected shape"),
        (np.ones((4, 2)), np.ones((5, 2)), "one image motion per stage move"),
        (np.ones((1, 2)), np.ones((1, 2)), "at least 2"),
        (np.array([[1.0, 0.0], [0.0, np.nan]]), np.eye(2), "stage_moves_um: 1 value"),
        (np.eye(2), np.array([[np.inf, 0.0], [0.0, 1.0]]), "image_moves_px: 1 value"),
    ],
)
def test_refuses_bad_inputs(stage: np.ndarray, image: np.ndarray, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        identify_characteristic_matrix(stage, image)


def test_limits_validate_themselves() -> None:
    with pytest.raises(CalibrationError, match="max_condition_number"):
        IdentificationLimits(max_condition_number=0.5)
    with pytest.raises(CalibrationError, match="expected_handedness"):
        IdentificationLimits(expected_handedness=2)
    with pytest.raises(CalibrationError, match="expected_diagonal_signs"):
        IdentificationLimits(expected_diagonal_signs=(1, 0))


def test_default_move_pattern_shape_and_symmetry() -> None:
    moves = default_move_pattern(sizes_um=(1.0, 2.0))
    assert moves.shape == (16, 2)
    np.testing.assert_allclose(moves.sum(axis=0), 0.0)
    assert default_move_pattern(sizes_um=(1.0,), diagonals=False).shape == (4, 2)
    with pytest.raises(ValueError, match="sizes_um"):
        default_move_pattern(sizes_um=(0.0,))


def test_transforms_accept_single_and_batched_vectors() -> None:
    cm = CharacteristicMatrix.from_matrix(A_I)
    v = np.array([0.2, -0.3])
    assert cm.image_from_stage(v).shape == (2,)
    batch = np.stack([v, 2 * v, -v])
    np.testing.assert_allclose(cm.image_from_stage(batch)[1], A_I @ (2 * v))
    with pytest.raises(ValueError, match="vector_px"):
        cm.stage_from_image(np.ones(3))


def test_matrix_is_read_only_and_covariance_transform() -> None:
    cm = CharacteristicMatrix.from_matrix(A_I)
    with pytest.raises(ValueError):
        cm.matrix[0, 0] = 1.0
    cov_um2 = cm.stage_covariance_from_image(np.eye(2) * 0.01)
    inv = np.linalg.inv(A_I)
    np.testing.assert_allclose(cov_um2, inv @ (np.eye(2) * 0.01) @ inv.T)


finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(vectors=arrays(float, st.tuples(st.integers(1, 5), st.just(2)), elements=finite))
def test_round_trip_stage_image_stage(vectors: np.ndarray) -> None:
    cm = CharacteristicMatrix.from_matrix(A_I)
    back = cm.stage_from_image(cm.image_from_stage(vectors))
    np.testing.assert_allclose(back, vectors, rtol=1e-12, atol=1e-9)
    single = cm.image_from_stage(cm.stage_from_image(vectors[0]))
    np.testing.assert_allclose(single, vectors[0], rtol=1e-12, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(
    a=arrays(float, (2, 2), elements=st.floats(1.0, 5.0)),
    off=arrays(float, (2,), elements=st.floats(-0.3, 0.3)),
)
def test_identification_recovers_any_well_conditioned_matrix(a: np.ndarray, off: np.ndarray) -> None:
    # A diagonally dominant matrix with positive diagonal: accepted and recovered exactly.
    m = np.diag(np.diag(a)) + np.array([[0.0, off[0]], [off[1], 0.0]])
    moves_um = default_move_pattern()
    result = identify_characteristic_matrix(moves_um, moves_um @ m.T)
    np.testing.assert_allclose(result.matrix, m, atol=1e-10)
