"""Calibration files: round trips, and corrupt files refused without changing anything."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from daemon.control.characteristic import (
    CharacteristicMatrix,
    IdentificationLimits,
    default_move_pattern,
    identify_characteristic_matrix,
)
from daemon.control.characterize import CharacterizationResult
from daemon.errors import CalibrationError
from daemon.cli import run_characterize
from daemon.io import calibration as cal
from daemon.paper import TABLE4_CASE_I

A_I = np.array(TABLE4_CASE_I)


@pytest.fixture
def matrix() -> CharacteristicMatrix:
    rng = np.random.default_rng(0)
    moves = default_move_pattern()
    return identify_characteristic_matrix(moves, moves @ A_I.T + rng.normal(0, 0.01, moves.shape))


@pytest.fixture
def characterization() -> CharacterizationResult:
    rng = np.random.default_rng(1)
    counts = {}
    for axis in ("x", "y"):
        for v, mean_counts in ((-0.5, -6.0), (0.5, 5.0), (1.0, 60.0)):
            c = np.rint(rng.normal(mean_counts, abs(mean_counts) / 3, 40)).astype(int)
            c[:3] = 0  # a few stalls
            counts[(axis, v)] = tuple(int(x) for x in c)
    return CharacterizationResult.from_counts(counts, 0.02, limited={("x", 1.0): 2}, return_pulses=7)


def _rewrite(path: Path, mutate, *, fix_checksum: bool) -> None:
    """Load the JSON, mutate it, and write it back (optionally with a matching checksum)."""
    doc = json.loads(path.read_text())
    mutate(doc)
    if fix_checksum:
        body = {k: v for k, v in doc.items() if k != "sha256"}
        canonical = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
        doc["sha256"] = hashlib.sha256(canonical.encode()).hexdigest()
    path.write_text(json.dumps(doc))


def test_matrix_round_trip(tmp_path: Path, matrix: CharacteristicMatrix) -> None:
    path = cal.save_characteristic_matrix(tmp_path / "matrix.json", matrix, meta={"station": "sim1", "seed": 3})
    loaded = cal.load_characteristic_matrix(path)
    assert loaded == matrix
    np.testing.assert_array_equal(loaded.stage_from_image_matrix, matrix.stage_from_image_matrix)
    assert cal.read_calibration_kind(path) == (cal.KIND_MATRIX, {"station": "sim1", "seed": 3})


def test_characterization_round_trip(tmp_path: Path, characterization: CharacterizationResult) -> None:
    path = cal.save_characterization(tmp_path / "char.json", characterization)
    loaded = cal.load_characterization(path)
    assert loaded == characterization
    assert loaded.limited[("x", 1.0)] == 2
    assert loaded.return_pulses == 7


def test_file_is_readable_json_with_envelope(tmp_path: Path, matrix: CharacteristicMatrix) -> None:
    path = cal.save_characteristic_matrix(tmp_path / "m.json", matrix)
    doc = json.loads(path.read_text())
    assert doc["format"] == cal.FORMAT and doc["version"] == cal.VERSION
    assert doc["kind"] == cal.KIND_MATRIX
    assert len(doc["sha256"]) == 64
    assert (path.stat().st_mode & 0o777) == 0o644


CORRUPTIONS = {
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]), "not valid calibration JSON"),
    "empty": (lambda p: p.write_bytes(b""), "not valid calibration JSON"),
    "binary": (lambda p: p.write_bytes(b"\xff\xfe\x00garbage"), "not UTF-8"),
    "bit flip": (lambda p: p.write_text(p.read_text().replace("residual_rms_px\": 0.", "residual_rms_px\": 1.")), "checksum mismatch"),
    "wrong version": (
        lambda p: _rewrite(p, lambda d: d.update(version=2), fix_checksum=True),
        "newer nanoalign",
    ),
    "old version": (lambda p: _rewrite(p, lambda d: d.update(version=0), fix_checksum=True), "expected 1"),
    "wrong format": (lambda p: _rewrite(p, lambda d: d.update(format="other"), fix_checksum=True), "format"),
    "bad checksum": (lambda p: _rewrite(p, lambda d: d.update(sha256="0" * 64), fix_checksum=False), "checksum mismatch"),
    "missing checksum": (lambda p: _rewrite(p, lambda d: d.pop("sha256"), fix_checksum=False), "missing field 'sha256'"),
    "NaN": (
        lambda p: p.write_text(p.read_text().replace('"residual_rms_px": ', '"residual_rms_px": NaN, "x": ')),
        "not a finite number",
    ),
    "NaN with valid checksum": (
        lambda p: _rewrite(
            p, lambda d: d["data"]["image_from_stage_px_per_um"][0].__setitem__(0, float("nan")), fix_checksum=True
        ),
        "not a finite number",
    ),
    "wrong shape": (
        lambda p: _rewrite(p, lambda d: d["data"]["image_from_stage_px_per_um"].append([1.0, 2.0]), fix_checksum=True),
        "expected 2 values, got 3",
    ),
    "string for number": (
        lambda p: _rewrite(p, lambda d: d["data"].update(residual_rms_px="0.1"), fix_checksum=True),
        "residual_rms_px",
    ),
    "unknown field": (lambda p: _rewrite(p, lambda d: d["data"].update(extra=1), fix_checksum=True), "unknown field 'extra'"),
    "inconsistent condition number": (
        lambda p: _rewrite(p, lambda d: d["data"].update(condition_number=5.0), fix_checksum=True),
        "does not match",
    ),
    "sign-flipped matrix": (
        lambda p: _rewrite(
            p,
            lambda d: d["data"].update(
                image_from_stage_px_per_um=(-A_I).tolist(), condition_number=float(np.linalg.cond(A_I))
            ),
            fix_checksum=True,
        ),
        "stored matrix refused",
    ),
}


@pytest.mark.parametrize("name", list(CORRUPTIONS))
def test_corrupt_matrix_file_refused_and_state_unchanged(tmp_path: Path, matrix: CharacteristicMatrix, name: str) -> None:
    good = cal.save_characteristic_matrix(tmp_path / "good.json", matrix)
    current = cal.load_characteristic_matrix(good)  # the state a daemon would hold
    before = current.matrix.copy()
    bad = tmp_path / "bad.json"
    bad.write_bytes(good.read_bytes())
    corrupt, match = CORRUPTIONS[name]
    corrupt(bad)
    with pytest.raises(CalibrationError, match=match) as info:
        current = cal.load_characteristic_matrix(bad)
    assert str(bad) in str(info.value)
    np.testing.assert_array_equal(current.matrix, before)
    assert cal.load_characteristic_matrix(good) == current


def test_corrupt_characterization_refused(tmp_path: Path, characterization: CharacterizationResult) -> None:
    path = cal.save_characterization(tmp_path / "c.json", characterization)

    def edit_mean(d):
        d["data"]["axes"]["x"][0]["mean_um"] += 0.01

    _rewrite(path, edit_mean, fix_checksum=True)
    with pytest.raises(CalibrationError, match="does not match its counts"):
        cal.load_characterization(path)

    path = cal.save_characterization(tmp_path / "c.json", characterization)
    _rewrite(path, lambda d: d["data"]["axes"]["y"][1]["counts"].append(1.5), fix_checksum=True)
    with pytest.raises(CalibrationError, match="array of integers"):
        cal.load_characterization(path)

    path = cal.save_characterization(tmp_path / "c.json", characterization)
    _rewrite(path, lambda d: d["data"]["axes"].update(z=[]), fix_checksum=True)
    with pytest.raises(CalibrationError, match="unknown axis 'z'"):
        cal.load_characterization(path)


def test_wrong_kind_refused(tmp_path: Path, matrix: CharacteristicMatrix) -> None:
    path = cal.save_characteristic_matrix(tmp_path / "m.json", matrix)
    with pytest.raises(CalibrationError, match="kind = 'characteristic_matrix'"):
        cal.load_characterization(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="not found"):
        cal.load_characteristic_matrix(tmp_path / "nope.json")


def test_failed_save_leaves_existing_file_untouched(tmp_path: Path, matrix: CharacteristicMatrix) -> None:
    path = cal.save_characteristic_matrix(tmp_path / "m.json", matrix)
    before = path.read_bytes()
    with pytest.raises(CalibrationError, match="meta.note"):
        cal.save_characteristic_matrix(path, matrix, meta={"note": float("nan")})
    with pytest.raises(CalibrationError, match="expected a CharacteristicMatrix"):
        cal.save_characteristic_matrix(path, "not a matrix")  # type: ignore[arg-type]
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]  # no temporary left behind


def test_load_applies_configured_limits(tmp_path: Path) -> None:
    mirrored = CharacteristicMatrix.from_matrix(A_I @ np.diag([1.0, -1.0]))
    path = cal.save_characteristic_matrix(tmp_path / "m.json", mirrored)
    with pytest.raises(CalibrationError, match="det"):
        cal.load_characteristic_matrix(path)
    limits = IdentificationLimits(expected_handedness=-1, expected_diagonal_signs=(1, -1))
    assert cal.load_characteristic_matrix(path, limits) == mirrored


def test_run_characterize_on_simulator(tmp_path: Path) -> None:
    out = tmp_path / "char.json"
    plots = tmp_path / "plots"
    result = run_characterize(None, out, repetitions=20, seed=4, plots_dir=plots)
    assert cal.load_characterization(out) == result
    kind, meta = cal.read_calibration_kind(out)
    assert kind == cal.KIND_CHARACTERIZATION and meta["seed"] == 4 and meta["repetitions"] == 20
    for name in ("characterization_histograms.png", "characterization_voltage.png"):
        assert (plots / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_store_refuses_a_calibration_from_another_station(tmp_path: Path) -> None:
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
    path = tmp_path / "m.json"
    cal.save_characteristic_matrix(path, identify_characteristic_matrix(moves, moves @ np.asarray(TABLE4_CASE_I).T),
                                   {"station": "line-a"})
    assert cal.CalibrationStore(path, "", "line-a", inline=True).load_matrix() is not None
    with pytest.raises(CalibrationError, match="made on station 'line-a', not on 'line-b'"):
        cal.CalibrationStore(path, "", "line-b", inline=True).load_matrix()


def test_a_singular_matrix_with_a_valid_checksum_is_refused_clearly(tmp_path: Path) -> None:
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
    path = tmp_path / "m.json"
    cal.save_characteristic_matrix(path, identify_characteristic_matrix(moves, moves @ np.asarray(TABLE4_CASE_I).T))
    d = json.loads(path.read_text())
    d["data"]["image_from_stage_px_per_um"] = [[1.0, 2.0], [2.0, 4.0]]
    d["data"]["condition_number"] = 1e300
    d["sha256"] = hashlib.sha256(cal._canonical({k: d[k] for k in ("format", "version", "kind", "meta", "data")})).hexdigest()
    path.write_text(json.dumps(d))
    with pytest.raises(CalibrationError):
        cal.load_characteristic_matrix(path)
