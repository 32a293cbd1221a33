"""The characteristic matrix of Section 4: how stage motion moves the mark in the image.

The paper relates a stage motion Z = [x, y]ᵀ (µm) to the resulting motion of the mark in the
image B = [X, Y]ᵀ (px) by a 2×2 matrix A = [[a, b], [c, d]] (px per µm):

    A · Z = B                                                         (Eq. 5)

Identification (Eqs. 6-8): make m ≥ 2 known stage moves (xᵢ, yᵢ), measure the image motions
(Xᵢ, Yᵢ) and solve, in the least-squares sense,

    C · [a, b]ᵀ = [X₁ … Xₘ]ᵀ,   C · [c, d]ᵀ = [Y₁ … Yₘ]ᵀ,   C = rows (xᵢ, yᵢ)   (m × 2)

The paper writes the solution with the explicit normal-equation inverse (CᵀC)⁻¹CᵀD; that
squares the condition number of C, so it is solved here with an orthogonal (SVD-based)
least-squares solver on C directly. Both right-hand sides are solved at once: C · Aᵀ = B_moves.

A result is refused with :class:`~daemon.errors.CalibrationError` when it cannot be trusted:
the moves do not span the plane (rank-deficient / ill-conditioned move set), the matrix is
ill-conditioned, mirrored (det A of the wrong sign) or has a diagonal element of the wrong sign.
The last two matter most: the alignment loop applies A⁻¹ to the image error, and a wrong sign
turns negative feedback into positive feedback, driving the mark away from the target.

Everything here is pure: arrays in, frozen dataclasses out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from daemon.errors import CalibrationError

__all__ = [
    "IdentificationLimits",
    "CharacteristicMatrix",
    "check_characteristic_matrix",
    "identify_characteristic_matrix",
    "default_move_pattern",
]


@dataclass(frozen=True)
class IdentificationLimits:
    """What an identified characteristic matrix must satisfy to be accepted.

    Attributes:
        max_condition_number: largest accepted 2-norm condition number of A (dimensionless).
            A camera with square pixels looking straight down gives ~1; 10 leaves room for
            anamorphic optics while refusing near-singular results.
        max_moves_condition_number: largest accepted condition number of the move matrix C
            (m × 2, µm). Moves along one line only (e.g. all along X) give infinity: the
            matrix's second column cannot be determined from them.
        expected_handedness: +1 if det A must be positive, -1 if negative (the camera sees the
            stage mirrored), None to accept either. The default +1 is the paper's setup.
        expected_diagonal_signs: required signs of (a, d) = (A[0, 0], A[1, 1]), or None to not
            check (e.g. a camera rotated by ~90°, where the diagonal is near zero).
        max_residual_rms_px: largest accepted RMS fit residual (px), or None to not check. A
            large residual means the image moves are not a linear function of the stage
            moves: a wrong vision detection, a slipping mask, moves out of the field of view.
    """

    max_condition_number: float = 10.0
    max_moves_condition_number: float = 100.0
    expected_handedness: int | None = 1
    expected_diagonal_signs: tuple[int, int] | None = (1, 1)
    max_residual_rms_px: float | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.max_condition_number) and self.max_condition_number >= 1.0):
            raise CalibrationError(
                f"max_condition_number={self.max_condition_number!r}: expected a finite number ≥ 1"
            )
        if not (
            np.isfinite(self.max_moves_condition_number) and self.max_moves_condition_number >= 1.0
        ):
            raise CalibrationError(
                f"max_moves_condition_number={self.max_moves_condition_number!r}: "
                "expected a finite number ≥ 1"
            )
        if self.expected_handedness not in (None, 1, -1):
            raise CalibrationError(
                f"expected_handedness={self.expected_handedness!r}: expected +1, -1 or None"
            )
        if self.expected_diagonal_signs is not None and (
            len(self.expected_diagonal_signs) != 2
            or any(s not in (1, -1) for s in self.expected_diagonal_signs)
        ):
            raise CalibrationError(
                f"expected_diagonal_signs={self.expected_diagonal_signs!r}: "
                "expected a pair of +1/-1 or None"
            )
        if self.max_residual_rms_px is not None and not (
            np.isfinite(self.max_residual_rms_px) and self.max_residual_rms_px > 0
        ):
            raise CalibrationError(
                f"max_residual_rms_px={self.max_residual_rms_px!r}: "
                "expected a positive finite number or None"
            )


def _as_vectors(vector: object, name: str) -> tuple[np.ndarray, bool]:
    """Return (n, 2) float array and whether the input was a single (2,) vector."""
    v = np.asarray(vector, dtype=float)
    if v.shape == (2,):
        return v.reshape(1, 2), True
    if v.ndim == 2 and v.shape[1] == 2:
        return v, False
    raise ValueError(f"{name}: expected shape (2,) or (n, 2), got {v.shape}")


@dataclass(frozen=True, eq=False)
class CharacteristicMatrix:
    """An identified characteristic matrix A (image px per stage µm) and its quality.

    Attributes:
        matrix: (2, 2) A = image_from_stage, px/µm, with A · [x, y]ᵀ = [X, Y]ᵀ. Read-only.
        residual_rms_px: RMS of the fit residuals over all moves and both image axes (px).
        condition_number: 2-norm condition number of A (dimensionless, ≥ 1).
        moves_condition_number: 2-norm condition number of the move matrix C (m × 2).
        n_moves: number m of moves the matrix was identified from (0 if given directly).
        residuals_px: (m, 2) fit residuals B_moves − C · Aᵀ (px), one row per move. Read-only.
    """

    matrix: np.ndarray
    residual_rms_px: float = 0.0
    condition_number: float = field(default=float("nan"))
    moves_condition_number: float = float("nan")
    n_moves: int = 0
    residuals_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def __post_init__(self) -> None:
        a = np.array(self.matrix, dtype=float)
        if a.shape != (2, 2):
            raise CalibrationError(f"matrix: expected shape (2, 2), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise CalibrationError(f"matrix: expected finite values, got {a.tolist()}")
        a.setflags(write=False)
        object.__setattr__(self, "matrix", a)
        r = np.array(self.residuals_px, dtype=float).reshape(-1, 2)
        r.setflags(write=False)
        object.__setattr__(self, "residuals_px", r)
        if np.isnan(self.condition_number):
            object.__setattr__(self, "condition_number", float(np.linalg.cond(a)))
        if not np.isfinite(self.condition_number):
            raise CalibrationError("matrix: singular (condition number is infinite)")
        inv = np.linalg.inv(a)
        inv.setflags(write=False)
        object.__setattr__(self, "_stage_from_image", inv)

    @classmethod
    def from_matrix(cls, image_from_stage: object) -> CharacteristicMatrix:
        """Wrap a known A (px/µm), e.g. Table 4's, without identification statistics."""
        return cls(matrix=np.asarray(image_from_stage, dtype=float))

    @property
    def image_from_stage_matrix(self) -> np.ndarray:
        """(2, 2) A, px/µm (the same array as :attr:`matrix`)."""
        return self.matrix

    @property
    def stage_from_image_matrix(self) -> np.ndarray:
        """(2, 2) A⁻¹, µm/px. Read-only."""
        return self._stage_from_image  # type: ignore[attr-defined]

    @property
    def determinant(self) -> float:
        """det A, px²/µm²; its sign is the handedness of the camera's view of the stage."""
        return float(np.linalg.det(self.matrix))

    def image_from_stage(self, vector_um: object) -> np.ndarray:
        """Image motion (px) of a stage motion (µm): B = A · Z.

        Args:
            vector_um: shape (2,) or (n, 2), stage motion [x, y] in µm.
        Returns:
            Same shape as the input, image motion [X, Y] in px.
        """
        v, single = _as_vectors(vector_um, "vector_um")
        out = v @ self.matrix.T
        return out[0] if single else out

    def stage_from_image(self, vector_px: object) -> np.ndarray:
        """Stage motion (µm) that produces an image motion (px): Z = A⁻¹ · B.

        The paper writes (AᵀA)⁻¹AᵀB, which for a square invertible A is A⁻¹B.

        Args:
            vector_px: shape (2,) or (n, 2), image motion [X, Y] in px.
        Returns:
            Same shape as the input, stage motion [x, y] in µm.
        """
        v, single = _as_vectors(vector_px, "vector_px")
        out = v @ self.stage_from_image_matrix.T
        return out[0] if single else out

    def stage_covariance_from_image(self, covariance_px2: object) -> np.ndarray:
        """Carry a (2, 2) image-position covariance (px²) into stage µm²: A⁻¹ Σ A⁻ᵀ."""
        s = np.asarray(covariance_px2, dtype=float)
        if s.shape != (2, 2):
            raise ValueError(f"covariance_px2: expected shape (2, 2), got {s.shape}")
        m = self.stage_from_image_matrix
        return m @ s @ m.T

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CharacteristicMatrix):
            return NotImplemented
        return (
            np.array_equal(self.matrix, other.matrix)
            and self.residual_rms_px == other.residual_rms_px
            and self.condition_number == other.condition_number
            and (
                self.moves_condition_number == other.moves_condition_number
                or (np.isnan(self.moves_condition_number) and np.isnan(other.moves_condition_number))
            )
            and self.n_moves == other.n_moves
            and np.array_equal(self.residuals_px, other.residuals_px)
        )

    __hash__ = None  # type: ignore[assignment]  # holds arrays; equal objects need not hash


def check_characteristic_matrix(
    result: CharacteristicMatrix, limits: IdentificationLimits | None = None
) -> None:
    """Raise CalibrationError if ``result`` violates ``limits`` (defaults if None).

    Also used when a matrix is loaded from a file, so a stored matrix passes the same gate.
    """
    limits = limits or IdentificationLimits()
    a = result.matrix
    det = float(np.linalg.det(a))
    if not np.isfinite(result.condition_number) or result.condition_number > limits.max_condition_number:
        raise CalibrationError(
            f"condition_number={result.condition_number:.4g} exceeds "
            f"max_condition_number={limits.max_condition_number:.4g}: the matrix "
            f"{np.round(a, 6).tolist()} is close to singular; check the moves and the vision"
        )
    if limits.expected_handedness is not None and np.sign(det) != limits.expected_handedness:
        raise CalibrationError(
            f"det(matrix)={det:.6g} has the wrong sign (expected_handedness="
            f"{limits.expected_handedness:+d}): the camera sees the stage mirrored, which would "
            "turn the alignment loop into positive feedback; check the axis wiring or set "
            "expected_handedness"
        )
    if limits.expected_diagonal_signs is not None:
        for i, (name, expected) in enumerate(zip(("a = A[0, 0]", "d = A[1, 1]"), limits.expected_diagonal_signs)):
            if np.sign(a[i, i]) != expected:
                raise CalibrationError(
                    f"{name}={a[i, i]:.6g} has the wrong sign (expected {expected:+d}): a "
                    "sign-flipped axis turns the alignment loop into positive feedback; check "
                    "the axis direction or set expected_diagonal_signs"
                )
    if limits.max_residual_rms_px is not None and result.residual_rms_px > limits.max_residual_rms_px:
        raise CalibrationError(
            f"residual_rms_px={result.residual_rms_px:.4g} exceeds max_residual_rms_px="
            f"{limits.max_residual_rms_px:.4g}: image moves are not a linear function of the "
            "stage moves (a wrong detection, a slipping mask, or a move out of view)"
        )


def identify_characteristic_matrix(
    stage_moves_um: object,
    image_moves_px: object,
    limits: IdentificationLimits | None = None,
) -> CharacteristicMatrix:
    """Identify A (px/µm) from m ≥ 2 stage moves and the image motions they caused.

    Solves C · Aᵀ = B_moves in the least-squares sense with an SVD-based solver (not the
    normal-equation inverse). The moves are used as given: the encoder's stage moves are
    taken as exact, which is sound when the moves are large against the 20 nm quantisation.

    Args:
        stage_moves_um: (m, 2) stage moves [x, y] (µm), e.g. encoder displacements.
        image_moves_px: (m, 2) image motions [X, Y] (px) of the mark for the same moves.
        limits: acceptance limits; defaults to :class:`IdentificationLimits()`.
    Returns:
        The accepted :class:`CharacteristicMatrix`.
    Raises:
        CalibrationError: mismatched shapes, fewer than 2 moves, NaN/inf values, a move set
            that does not span the plane, or a result refused by ``limits``.
    """
    limits = limits or IdentificationLimits()
    c = np.asarray(stage_moves_um, dtype=float)
    b = np.asarray(image_moves_px, dtype=float)
    for name, arr in (("stage_moves_um", c), ("image_moves_px", b)):
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise CalibrationError(f"{name}: expected shape (m, 2), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            bad = int(np.count_nonzero(~np.isfinite(arr)))
            raise CalibrationError(f"{name}: {bad} value(s) are NaN or infinite")
    if c.shape != b.shape:
        raise CalibrationError(
            f"stage_moves_um has shape {c.shape} but image_moves_px has shape {b.shape}: "
            "expected one image motion per stage move"
        )
    m = c.shape[0]
    if m < 2:
        raise CalibrationError(f"stage_moves_um: need at least 2 moves, got {m}")

    # Judge the move set before solving: singular values of C say whether the moves span
    # both stage axes. Relative to the largest, so the test does not depend on move size.
    sv = np.linalg.svd(c, compute_uv=False)
    moves_cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    if sv[0] == 0 or not moves_cond <= limits.max_moves_condition_number:
        raise CalibrationError(
            f"stage_moves_um: the {m} moves do not span both stage axes (condition number "
            f"{moves_cond:.4g} > max_moves_condition_number={limits.max_moves_condition_number:.4g}); "
            "include moves along X and along Y"
        )

    # C · Aᵀ = B: lstsq solves both columns (rows of A) in one orthogonal factorisation.
    a_t, _, rank, _ = np.linalg.lstsq(c, b, rcond=None)
    if rank < 2:
        raise CalibrationError(f"stage_moves_um: rank {rank} < 2, the moves are collinear")
    a = a_t.T
    residuals = b - c @ a_t
    residual_rms = float(np.sqrt(np.mean(residuals**2)))
    cond = float(np.linalg.cond(a))
    if not np.isfinite(cond):
        raise CalibrationError(
            f"matrix {np.round(a, 6).tolist()} is singular: the image did not move along one "
            "direction (the mark was not tracked, or one axis did not move)"
        )
    result = CharacteristicMatrix(
        matrix=a,
        residual_rms_px=residual_rms,
        condition_number=cond,
        moves_condition_number=moves_cond,
        n_moves=m,
        residuals_px=residuals,
    )
    check_characteristic_matrix(result, limits)
    return result


def default_move_pattern(
    sizes_um: tuple[float, ...] = (5.0, 10.0, 20.0),
    diagonals: bool = True,
) -> np.ndarray:
    """A default identification move pattern: ±X, ±Y and the four diagonals at several sizes.

    Symmetric moves cancel a constant bias of the image measurement, several sizes expose a
    non-linearity in the residuals, diagonals make the move set well conditioned even when one
    axis misbehaves.

    Args:
        sizes_um: move lengths along each axis (µm), all positive. Keep the largest one inside
            the camera's field of view: size · |A| px must fit around the mark.
        diagonals: include (±s, ±s) moves.
    Returns:
        (m, 2) array of stage moves [x, y] (µm) relative to the starting point;
        m = len(sizes_um) · (8 if diagonals else 4).
    """
    sizes = np.asarray(sizes_um, dtype=float).reshape(-1)
    if sizes.size == 0 or not np.all(np.isfinite(sizes)) or np.any(sizes <= 0):
        raise ValueError(f"sizes_um: expected positive finite sizes, got {sizes_um!r}")
    unit = [(1, 0), (-1, 0), (0, 1), (0, -1)]
    if diagonals:
        unit += [(1, 1), (-1, -1), (1, -1), (-1, 1)]
    directions = np.asarray(unit, dtype=float)
    return np.concatenate([s * directions for s in sizes], axis=0)
