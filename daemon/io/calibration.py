"""Calibration files: characteristic matrices and characterisations, saved and loaded safely.

A calibration file is UTF-8 JSON with one envelope for every kind::

    {
      "format": "nanoalign-calibration",
      "version": 1,
      "kind": "characteristic_matrix" | "characterization",
      "meta": {"station": "sim1", ...},          # flat: strings, numbers, booleans
      "data": {...},                              # the kind's fields, below
      "sha256": "<hex>"                           # over the canonical JSON of the rest
    }

The checksum is SHA-256 of the canonical serialisation of everything except "sha256"
(keys sorted, no whitespace, UTF-8), so a truncated, hand-edited or bit-rotted file is caught
before any field is used. After the checksum, every field is validated strictly (types, shapes,
finite numbers, no unknown keys), and the object is rebuilt through the same constructors and
acceptance checks as a fresh identification — a stored matrix must pass the same gate.

Loading is all-or-nothing: a function returns a new object or raises
:class:`~daemon.errors.CalibrationError` naming the file and the bad field, and never touches
state the caller holds. Saving validates and serialises first, then writes a temporary file in
the same directory, flushes it to disk and renames it over the target, so a failed save leaves
any existing file exactly as it was.

"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
from collections.abc import Mapping
from pathlib import Path
from concurrent.futures import Future
from typing import Any

import numpy as np

from daemon.control.characteristic import (
    CharacteristicMatrix,
    IdentificationLimits,
    check_characteristic_matrix,
)
from daemon.control.characterize import (
    AXES,
    CharacterizationResult,
)
from daemon.errors import CalibrationError

__all__ = [
    "CalibrationStore",
    "FORMAT",
    "VERSION",
    "KIND_MATRIX",
    "KIND_CHARACTERIZATION",
    "save_characteristic_matrix",
    "load_characteristic_matrix",
    "save_characterization",
    "load_characterization",
    "read_calibration_kind",
]

FORMAT = "nanoalign-calibration"
#: the file version this code writes and reads; bump it when a field changes meaning
VERSION = 1
KIND_MATRIX = "characteristic_matrix"
KIND_CHARACTERIZATION = "characterization"
#: a calibration file larger than this is refused unread (bytes)
MAX_FILE_BYTES = 64 * 1024 * 1024

_NUMBER_ARRAY = re.compile(r"\[\s*((?:-?[0-9][0-9.eE+-]*,?\s*)+)\]")
_ENVELOPE_KEYS = {"format", "version", "kind", "meta", "data", "sha256"}


# -- envelope ------------------------------------------------------------------------------------
def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=False).encode(
        "utf-8"
    )


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a finite number")


def _check_meta(meta: Mapping[str, Any] | None, where: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in (meta or {}).items():
        if not isinstance(k, str):
            raise CalibrationError(f"{where}: meta key {k!r} is not a string")
        if isinstance(v, float) and not math.isfinite(v):
            raise CalibrationError(f"{where}: meta.{k} = {v!r} is not finite")
        if not isinstance(v, (str, int, float, bool)) and v is not None:
            raise CalibrationError(f"{where}: meta.{k} = {v!r}: expected a string, number, boolean or null")
        out[k] = v
    return out


def _write_atomic(path: Path, payload: bytes) -> None:
    """Write ``payload`` to ``path`` so that readers see the old file or the new one, never half."""
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    directory.mkdir(parents=True, exist_ok=True)  # e.g. /var/lib/nanoalign/calibration/
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        # mkstemp creates 0600; a calibration is not a secret, keep the usual 0644.
        os.chmod(tmp_name, 0o644)
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise


def _save(path: str | Path, kind: str, data: dict[str, Any], meta: Mapping[str, Any] | None) -> Path:
    path = Path(path)
    body = {"format": FORMAT, "version": VERSION, "kind": kind, "meta": _check_meta(meta, str(path)), "data": data}
    try:
        digest = hashlib.sha256(_canonical(body)).hexdigest()
    except ValueError as exc:  # NaN or infinity somewhere: refuse before touching the file
        raise CalibrationError(f"{path}: cannot save {kind}: {exc}") from exc
    text = json.dumps({**body, "sha256": digest}, indent=2, sort_keys=True, allow_nan=False, ensure_ascii=False)
    # Arrays of numbers on one line each: readable, and the checksum does not see layout.
    text = _NUMBER_ARRAY.sub(lambda m: "[" + ", ".join(m.group(1).split()).replace(",,", ",") + "]", text)
    _write_atomic(path, (text + "\n").encode("utf-8"))
    return path


def _load(path: str | Path, kind: str | None) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """Read and verify the envelope; return (kind, meta, data)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise CalibrationError(f"{path}: {size} bytes, larger than the {MAX_FILE_BYTES} a calibration file may be")
        raw = path.read_bytes()
    except FileNotFoundError as exc:
        raise CalibrationError(f"{path}: calibration file not found") from exc
    except IsADirectoryError as exc:
        raise CalibrationError(f"{path}: is a directory, expected a calibration file") from exc
    try:
        doc = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError as exc:
        raise CalibrationError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}); corrupt file?") from exc
    except ValueError as exc:  # JSONDecodeError and the NaN/Infinity rejection
        raise CalibrationError(f"{path}: not valid calibration JSON ({exc}); truncated or corrupt file?") from exc
    if not isinstance(doc, dict):
        raise CalibrationError(f"{path}: expected a JSON object at the top level, got {type(doc).__name__}")
    if doc.get("format") != FORMAT:
        raise CalibrationError(f"{path}: format = {doc.get('format')!r}, expected {FORMAT!r}")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise CalibrationError(f"{path}: version = {version!r}, expected an integer")
    if version > VERSION:
        raise CalibrationError(
            f"{path}: version = {version}, written by a newer nanoalign (this one reads version {VERSION})"
        )
    if version != VERSION:
        raise CalibrationError(f"{path}: version = {version}, expected {VERSION}")
    missing = sorted(_ENVELOPE_KEYS - set(doc))
    unknown = sorted(set(doc) - _ENVELOPE_KEYS)
    if missing:
        raise CalibrationError(f"{path}: missing field {missing[0]!r}")
    if unknown:
        raise CalibrationError(f"{path}: unknown field {unknown[0]!r}")
    stored = doc.pop("sha256")
    if not isinstance(stored, str):
        raise CalibrationError(f"{path}: sha256 = {stored!r}, expected a hex string")
    actual = hashlib.sha256(_canonical(doc)).hexdigest()
    if stored.lower() != actual:
        raise CalibrationError(
            f"{path}: checksum mismatch (sha256 stored {stored[:12]}…, content {actual[:12]}…): "
            "the file was modified or corrupted"
        )
    got_kind = doc["kind"]
    if kind is not None and got_kind != kind:
        raise CalibrationError(f"{path}: kind = {got_kind!r}, expected {kind!r}")
    if got_kind not in (KIND_MATRIX, KIND_CHARACTERIZATION):
        raise CalibrationError(f"{path}: kind = {got_kind!r}, expected {KIND_MATRIX!r} or {KIND_CHARACTERIZATION!r}")
    if not isinstance(doc["meta"], dict):
        raise CalibrationError(f"{path}: meta: expected an object")
    if not isinstance(doc["data"], dict):
        raise CalibrationError(f"{path}: data: expected an object")
    return got_kind, _check_meta(doc["meta"], str(path)), doc["data"]


# -- field validation ------------------------------------------------------------------------------
def _keys(obj: dict[str, Any], where: str, required: set[str], optional: set[str] = frozenset()) -> None:  # type: ignore[assignment]
    missing = sorted(required - set(obj))
    unknown = sorted(set(obj) - required - set(optional))
    if missing:
        raise CalibrationError(f"{where}: missing field {missing[0]!r}")
    if unknown:
        raise CalibrationError(f"{where}: unknown field {unknown[0]!r}")


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CalibrationError(f"{where} = {value!r}: expected a finite number")
    return float(value)


def _integer(value: Any, where: str, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise CalibrationError(f"{where} = {value!r}: expected an integer ≥ {minimum}")
    return int(value)


def _array(value: Any, where: str, shape: tuple[int | None, ...]) -> np.ndarray:
    def walk(v: Any, depth: int, loc: str) -> None:
        if depth == len(shape):
            _number(v, loc)
            return
        if not isinstance(v, list):
            raise CalibrationError(f"{loc} = {v!r}: expected an array")
        if shape[depth] is not None and len(v) != shape[depth]:
            raise CalibrationError(f"{loc}: expected {shape[depth]} values, got {len(v)}")
        for i, item in enumerate(v):
            walk(item, depth + 1, f"{loc}[{i}]")

    walk(value, 0, where)
    if len(value) == 0:
        return np.zeros((0, *(d or 0 for d in shape[1:])))
    return np.asarray(value, dtype=float)


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)


# -- characteristic matrix -------------------------------------------------------------------------
def save_characteristic_matrix(
    path: str | Path, matrix: CharacteristicMatrix, meta: Mapping[str, Any] | None = None
) -> Path:
    """Save an identified characteristic matrix (atomic; an existing file is replaced whole).

    Args:
        path: the file to write (JSON).
        matrix: the :class:`CharacteristicMatrix` to store.
        meta: flat provenance fields (station, seed, date, ...): strings, numbers, booleans.
    Returns:
        The path written.
    """
    if not isinstance(matrix, CharacteristicMatrix):
        raise CalibrationError(f"{path}: expected a CharacteristicMatrix, got {type(matrix).__name__}")
    data = {
        "image_from_stage_px_per_um": matrix.matrix.tolist(),
        "residual_rms_px": float(matrix.residual_rms_px),
        "condition_number": float(matrix.condition_number),
        "moves_condition_number": None if math.isnan(matrix.moves_condition_number) else float(matrix.moves_condition_number),
        "n_moves": int(matrix.n_moves),
        "residuals_px": matrix.residuals_px.tolist(),
    }
    return _save(path, KIND_MATRIX, data, meta)


def _matrix_from_data(data: dict[str, Any], where: str, limits: IdentificationLimits | None) -> CharacteristicMatrix:
    _keys(
        data,
        where,
        {"image_from_stage_px_per_um", "residual_rms_px", "condition_number", "moves_condition_number", "n_moves", "residuals_px"},
    )
    a = _array(data["image_from_stage_px_per_um"], f"{where}.image_from_stage_px_per_um", (2, 2))
    rms = _number(data["residual_rms_px"], f"{where}.residual_rms_px")
    cond = _number(data["condition_number"], f"{where}.condition_number")
    mc = data["moves_condition_number"]
    moves_cond = float("nan") if mc is None else _number(mc, f"{where}.moves_condition_number")
    n_moves = _integer(data["n_moves"], f"{where}.n_moves")
    residuals = _array(data["residuals_px"], f"{where}.residuals_px", (None, 2)).reshape(-1, 2)
    if residuals.shape[0] not in (0, n_moves):
        raise CalibrationError(f"{where}.residuals_px: {residuals.shape[0]} rows, expected n_moves = {n_moves}")
    if rms < 0:
        raise CalibrationError(f"{where}.residual_rms_px = {rms!r}: expected ≥ 0")
    if not _close(cond, float(np.linalg.cond(a))):
        raise CalibrationError(
            f"{where}.condition_number = {cond!r} does not match the stored matrix ({np.linalg.cond(a)!r})"
        )
    try:
        result = CharacteristicMatrix(
            matrix=a,
            residual_rms_px=rms,
            condition_number=cond,
            moves_condition_number=moves_cond,
            n_moves=n_moves,
            residuals_px=residuals,
        )
        check_characteristic_matrix(result, limits)
    except CalibrationError as exc:
        raise CalibrationError(f"{where}: stored matrix refused: {exc}") from exc
    return result


def load_characteristic_matrix(path: str | Path, limits: IdentificationLimits | None = None) -> CharacteristicMatrix:
    """Load a characteristic matrix; verify the checksum, every field and the acceptance limits.

    Raises:
        CalibrationError: missing, truncated, modified or corrupt file; wrong version or kind;
            NaN/inf; a matrix that ``limits`` (default: :class:`IdentificationLimits()`) refuses.
    """
    _, _, data = _load(path, KIND_MATRIX)
    return _matrix_from_data(data, f"{path}: data", limits)


# -- characterisation ------------------------------------------------------------------------------
_ROW_FIELDS = {
    "voltage",
    "n",
    "mean_um",
    "sd_um",
    "low_um",
    "high_um",
    "stall_fraction",
    "raw_mean_um",
    "raw_sd_um",
    "zero_fraction",
    "mean_se_um",
    "limited",
    "counts",
}


def save_characterization(
    path: str | Path, result: CharacterizationResult, meta: Mapping[str, Any] | None = None
) -> Path:
    """Save a characterisation: the Table 1-like rows and every per-pulse count difference.

    The rows are for people reading the file; on load they are recomputed from the counts and
    must agree, so the file cannot say one thing in its table and another in its data.
    """
    if not isinstance(result, CharacterizationResult):
        raise CalibrationError(f"{path}: expected a CharacterizationResult, got {type(result).__name__}")
    axes: dict[str, list[dict[str, Any]]] = {}
    for axis in result.axes:
        rows = []
        for r in result.stats[axis]:
            rows.append(
                {
                    "voltage": r.voltage,
                    "n": r.n,
                    "mean_um": r.mean_um,
                    "sd_um": r.sd_um,
                    "low_um": r.low_um,
                    "high_um": r.high_um,
                    "stall_fraction": r.stall_fraction,
                    "raw_mean_um": r.raw_mean_um,
                    "raw_sd_um": r.raw_sd_um,
                    "zero_fraction": r.zero_fraction,
                    "mean_se_um": r.mean_se_um,
                    "limited": int(result.limited.get((axis, r.voltage), 0)),
                    "counts": list(result.counts[(axis, r.voltage)]),
                }
            )
        axes[axis] = rows
    data = {"um_per_count": result.um_per_count, "return_pulses": result.return_pulses, "axes": axes}
    return _save(path, KIND_CHARACTERIZATION, data, meta)


def _characterization_from_data(data: dict[str, Any], where: str) -> CharacterizationResult:
    _keys(data, where, {"um_per_count", "return_pulses", "axes"})
    q = _number(data["um_per_count"], f"{where}.um_per_count")
    if q <= 0:
        raise CalibrationError(f"{where}.um_per_count = {q!r}: expected > 0")
    return_pulses = _integer(data["return_pulses"], f"{where}.return_pulses")
    axes = data["axes"]
    if not isinstance(axes, dict) or not axes:
        raise CalibrationError(f"{where}.axes: expected an object with at least one axis")
    counts: dict[tuple[str, float], tuple[int, ...]] = {}
    limited: dict[tuple[str, float], int] = {}
    stored: dict[tuple[str, float], dict[str, Any]] = {}
    for axis, rows in axes.items():
        if axis not in AXES:
            raise CalibrationError(f"{where}.axes: unknown axis {axis!r}, expected one of {AXES}")
        if not isinstance(rows, list) or not rows:
            raise CalibrationError(f"{where}.axes.{axis}: expected a non-empty array of rows")
        for i, row in enumerate(rows):
            loc = f"{where}.axes.{axis}[{i}]"
            if not isinstance(row, dict):
                raise CalibrationError(f"{loc}: expected an object")
            _keys(row, loc, _ROW_FIELDS)
            v = _number(row["voltage"], f"{loc}.voltage")
            if v == 0.0 or abs(v) > 1.0:
                raise CalibrationError(f"{loc}.voltage = {v!r}: expected a non-zero voltage in [-1, 1]")
            if (axis, v) in counts:
                raise CalibrationError(f"{loc}.voltage = {v!r}: duplicate row")
            cs = row["counts"]
            if not isinstance(cs, list) or any(isinstance(c, bool) or not isinstance(c, int) for c in cs):
                raise CalibrationError(f"{loc}.counts: expected an array of integers")
            n = _integer(row["n"], f"{loc}.n", minimum=2)
            if n != len(cs):
                raise CalibrationError(f"{loc}.n = {n}, but counts holds {len(cs)} values")
            for name in _ROW_FIELDS - {"voltage", "n", "counts", "limited"}:
                _number(row[name], f"{loc}.{name}")
            counts[(axis, v)] = tuple(cs)
            limited[(axis, v)] = _integer(row["limited"], f"{loc}.limited")
            stored[(axis, v)] = row
    try:
        result = CharacterizationResult.from_counts(counts, q, limited=limited, return_pulses=return_pulses)
    except CalibrationError as exc:
        raise CalibrationError(f"{where}: {exc}") from exc
    for (axis, v), row in stored.items():
        r = result.row(axis, v)
        for name in ("mean_um", "sd_um", "low_um", "high_um", "stall_fraction", "raw_mean_um", "raw_sd_um", "zero_fraction", "mean_se_um"):
            if not _close(float(row[name]), float(getattr(r, name))):
                raise CalibrationError(
                    f"{where}.axes.{axis} at {v:+g} V: {name} = {row[name]!r} does not match its counts "
                    f"({getattr(r, name)!r})"
                )
    return result


def load_characterization(path: str | Path) -> CharacterizationResult:
    """Load a characterisation; verify the checksum, every field, and the rows against the counts."""
    _, _, data = _load(path, KIND_CHARACTERIZATION)
    return _characterization_from_data(data, f"{path}: data")


def read_calibration_kind(path: str | Path) -> tuple[str, dict[str, Any]]:
    """(kind, meta) of a verified calibration file, without building the object."""
    kind, meta, _ = _load(path, None)
    return kind, meta


# -- the daemon's calibration store ----------------------------------------------------------------
class CalibrationStore:
    """The daemon's calibration files: read at start, written off the control loop's thread.

    ``load_matrix()`` / ``load_characterization()`` refuse a corrupt file loudly (better no
    matrix than a wrong one) and return None when there is no file. ``save_*`` validate, then
    hand the atomic write (and its fsync, which would otherwise sit in a tick) to a worker thread
    and return a ``Future`` of the path written: the loop polls it without blocking and reports
    the result only once the file is on disk.
    """

    def __init__(self, matrix_file: str | Path = "", characterization_file: str | Path = "", station: str = "",
                 inline: bool = False):
        """``inline``: write in the caller's thread (lock-step runs, where a worker's timing would
        make the tick a result is reported on vary from run to run)."""
        from concurrent.futures import ThreadPoolExecutor

        self.matrix_file = Path(matrix_file) if matrix_file else None
        self.characterization_file = Path(characterization_file) if characterization_file else None
        self.station = station
        self._worker = _Inline() if inline else ThreadPoolExecutor(max_workers=1, thread_name_prefix="calibration-save")

    def load_matrix(self) -> CharacteristicMatrix | None:
        if self.matrix_file is None or not self.matrix_file.exists():
            return None
        matrix = load_characteristic_matrix(self.matrix_file)
        self._check_station(self.matrix_file)
        return matrix

    def load_characterization(self) -> CharacterizationResult | None:
        if self.characterization_file is None or not self.characterization_file.exists():
            return None
        result = load_characterization(self.characterization_file)
        self._check_station(self.characterization_file)
        return result

    def _check_station(self, path: Path) -> None:
        """A calibration made on another station describes other motors and another camera: refused."""
        _, meta = read_calibration_kind(path)
        made_on = meta.get("station")
        if self.station and made_on and made_on != self.station:
            raise CalibrationError(f"{path}: made on station {made_on!r}, not on {self.station!r}; calibrate this "
                                   f"station (identify, characterize) or point the config at its own files")

    def save_matrix(self, matrix: CharacteristicMatrix, meta: Mapping[str, Any] | None = None) -> "Future[Path | None]":
        """Save the matrix (a Future of None when no matrix file is configured: nothing is written)."""
        check_characteristic_matrix(matrix)
        if self.matrix_file is None:
            return self._worker.submit(lambda: None)
        return self._worker.submit(save_characteristic_matrix, self.matrix_file, matrix, self._meta(meta))

    def save_characterization(self, result: CharacterizationResult,
                              meta: Mapping[str, Any] | None = None) -> "Future[Path | None]":
        path = self.characterization_file or Path("nanoalign-characterization.json")
        return self._worker.submit(save_characterization, path, result, self._meta(meta))

    def _meta(self, meta: Mapping[str, Any] | None) -> dict[str, Any]:
        return {"station": self.station, **(meta or {})}

    def close(self) -> None:
        """Write what is queued, then end the worker."""
        self._worker.shutdown(wait=True)


class _Inline:
    """An executor that runs each job at once in the caller's thread."""

    def submit(self, fn, *args) -> Future:
        f: Future = Future()
        try:
            f.set_result(fn(*args))
        except Exception as exc:
            f.set_exception(exc)
        return f

    def shutdown(self, wait: bool = True) -> None:
        pass
