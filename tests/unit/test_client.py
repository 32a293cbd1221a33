"""The client's typed view of the daemon's JSON: results, status, the current error in nm."""

from __future__ import annotations

import io

import pytest

from daemon.client import AlignResult, CharacterizeResult, HomeResult, IdentifyResult, error_nm, parse_result, parse_status
from daemon.io.ctl import ProgressPrinter, format_result, format_status

A = [[3.5, 0.0], [0.0, 3.6]]


def test_align_result_reads_nanometres_and_falls_back_to_micrometres():
    new = parse_result({"op": "align", "success": True, "reason": "within tolerance", "pulses": 17, "iterations": 2,
                        "residual_nm": [-7.7, 4.5], "residual_um": [-1.0, 1.0], "residual_px": [-0.027, 0.016],
                        "request": 4})
    old = parse_result({"op": "align", "success": True, "pulses": 17, "iterations": 2,
                        "residual_um": [-0.0077, 0.0045], "request": 4})
    assert isinstance(new, AlignResult) and new.residual_nm == (-7.7, 4.5)
    assert old.residual_nm == pytest.approx((-7.7, 4.5))
    text = "\n".join(format_result(new))
    assert "(-7.7, +4.5) nm" in text and "17 pulses" in text and "request 4" in text


def test_other_results_are_typed():
    assert isinstance(parse_result({"op": "home", "success": True, "counts": [0, 1], "request": 1}), HomeResult)
    ident = parse_result({"op": "identify", "success": True, "pulses": 457, "matrix": A, "residual_rms_px": 0.01,
                          "condition_number": 1.03, "request": 2})
    assert isinstance(ident, IdentifyResult) and ident.matrix_px_per_um == ((3.5, 0.0), (0.0, 3.6))
    text = "\n".join(format_result(ident))
    assert "image px per µm" in text and "stage x" in text and "image y" in text
    ch = parse_result({"op": "characterize", "success": True, "file": "/s/c.json", "request": 3,
                       "table": {"x": [[0.3, 50, 0.041, 0.02, 0.1]]}})
    assert isinstance(ch, CharacterizeResult) and ch.table["x"][0].mean_um == 0.041
    failed = parse_result({"op": "aligning", "success": False, "reason": "stopped by the operator", "request": 5})
    assert not failed.success and "FAILED, stopped by the operator" in format_result(failed)[0]
    assert parse_result({}) is None


def test_error_from_the_mark_target_and_matrix_in_nm():
    st = {"mark": {"found": True, "center_px": [100.0, 200.0]}, "target_px": [100.35, 199.64], "matrix": A}
    assert error_nm(st) == pytest.approx((100.0, -100.0))
    assert error_nm({**st, "progress": {"error_nm": [1.0, 2.0]}}) == (1.0, 2.0)
    assert error_nm({**st, "mark": {"found": False, "reason": "no edge points"}}) is None
    assert error_nm({**st, "matrix": None}) is None


def test_status_summary_is_short_and_has_units():
    st = {"v": 1, "type": "status", "software": "nanoalign 0.1.0", "station": "sim1", "mode": "idle", "fault": "",
          "tick": 5120, "stage_alive": True, "counts": [287, -157], "homed": True, "target_px": [403.75, 236.0],
          "matrix": [[3.500831234567, 0.00057], [0.10076, 3.60138]], "step_models": "Table 1 (paper)",
          "mark": {"found": True, "reason": "", "center_px": [403.7521234, 235.9986123]},
          "last_result": {"op": "align", "success": True, "reason": "within tolerance", "pulses": 17,
                          "iterations": 2, "residual_um": [-0.0077, -0.0045], "residual_px": [-0.027, -0.017],
                          "request": 4},
          "lateness_ms": {"p50": 0.1123, "p99": 1.9}, "overruns": 0}
    lines = format_status(st)
    text = "\n".join(lines)
    assert len(lines) <= 8
    assert "idle" in text and "(403.752, 235.999) px" in text and "nm" in text and "p99 1.90 ms" in text
    assert "3.500831234567" not in text  # no 17-digit floats
    s = parse_status(st)
    assert s.mode == "idle" and s.mark.center_px == (403.7521234, 235.9986123) and s.error_nm is not None


def test_progress_on_a_terminal_rewrites_one_line():
    from daemon.client import Progress

    out = io.StringIO()
    p = ProgressPrinter(out, tty=True)
    p(Progress("align", "aligning", 1.0, 10, (1, 2), (120.0, -3.0)))
    p(Progress("align", "aligning", 2.0, 40, (5, 2), (12.0, -3.0)))
    p.end()
    text = out.getvalue()
    assert text.count("\r") == 2 and text.endswith("\n") and "(+12.0, -3.0) nm" in text
    out = io.StringIO()
    p = ProgressPrinter(out, tty=False)
    p(Progress("identify", "identifying", 3.0, 90, (7, 8), None, pulses=34, phase="point 3 of 24"))
    assert out.getvalue().count("\n") == 1 and "34 pulses" in out.getvalue() and "point 3 of 24" in out.getvalue()
