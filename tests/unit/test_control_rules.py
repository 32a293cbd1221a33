"""The paper's rule table (Table 2), its derivation from step statistics, and the compensator."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon import paper
from daemon.control import Compensator, RuleTable, StepModel
from daemon.errors import ConfigError


def _boundary_cases():
    """(axis, E, expected V) at every threshold and just below it, both axes."""
    cases = []
    for axis in ("x", "y"):
        p = paper.TABLE2_THRESHOLDS_UM[axis]
        v = paper.TABLE2_VOLTAGES[axis]
        # at Pi exactly: Vi (i = 1..7), +1.0 V at P8
        for i in range(8):
            at = v[i] if i < 7 else paper.TABLE2_ABOVE_P8_V
            below = v[i - 1] if i > 0 else paper.TABLE2_BELOW_P1_V
            cases.append(pytest.param(axis, p[i], at, id=f"{axis}-P{i + 1}-at"))
            cases.append(pytest.param(axis, math.nextafter(p[i], -math.inf), below, id=f"{axis}-P{i + 1}-below"))
    return cases


@pytest.mark.parametrize(("axis", "error_um", "expected_v"), _boundary_cases())
def test_every_boundary_both_sides(axis, error_um, expected_v):
    assert RuleTable.paper(axis).voltage(error_um) == expected_v


@pytest.mark.parametrize(
    ("axis", "error_um", "expected_v"),
    [
        ("x", -5.0, -1.0),
        ("x", -0.5, -0.7),
        ("x", -0.2, -0.4),
        ("x", -0.05, -0.3),
        ("x", 0.0, 0.0),
        ("x", 0.05, 0.3),
        ("x", 0.2, 0.4),
        ("x", 0.5, 0.7),
        ("x", 5.0, 1.0),
        ("y", -0.5, -0.8),
        ("y", -0.2, -0.5),
        ("y", -0.05, -0.35),
        ("y", 0.0, 0.0),
        ("y", 0.05, 0.35),
        ("y", 0.2, 0.5),
        ("y", 0.5, 0.8),
        ("y", 0.9, 1.0),
    ],
)
def test_inside_each_interval(axis, error_um, expected_v):
    assert RuleTable.paper(axis).voltage(error_um) == expected_v


@settings(deadline=None)
@given(axis=st.sampled_from(["x", "y"]), a=st.floats(-10, 10), b=st.floats(-10, 10))
def test_voltage_is_monotone_in_error(axis, a, b):
    table = RuleTable.paper(axis)
    lo, hi = sorted((a, b))
    assert table.voltage(lo) <= table.voltage(hi)
    assert abs(table.voltage(a)) <= 1.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"thresholds_um": (0.1,) * 8, "voltages": paper.TABLE2_VOLTAGES["x"]}, "thresholds_um"),
        ({"thresholds_um": paper.TABLE2_THRESHOLDS_UM["x"][:7], "voltages": paper.TABLE2_VOLTAGES["x"]}, "thresholds_um"),
        ({"thresholds_um": paper.TABLE2_THRESHOLDS_UM["x"], "voltages": paper.TABLE2_VOLTAGES["x"][:7]}, "voltages"),
        ({"thresholds_um": paper.TABLE2_THRESHOLDS_UM["x"], "voltages": (-0.7, -0.4, -0.3, 0, 0.3, 0.4, 0.7, 1.5)}, "voltages"),
        ({"thresholds_um": paper.TABLE2_THRESHOLDS_UM["x"], "voltages": (-0.7, -0.4, 0.3, 0, 0.3, 0.4, 0.7, 1.0)}, "voltages"),
    ],
)
def test_invalid_tables_name_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        RuleTable(**kwargs)


def test_unknown_axis():
    with pytest.raises(ConfigError, match="axis"):
        RuleTable.paper("z")


@pytest.mark.parametrize("axis", ["x", "y"])
def test_derived_table_from_step_model(axis):
    model = StepModel.paper(axis)
    derived = RuleTable.from_step_model(model, tolerance_um=0.02)
    printed = RuleTable.paper(axis)
    assert derived.voltages == printed.voltages
    assert (derived.below_v, derived.above_v) == (-1.0, 1.0)
    p = derived.thresholds_um
    assert p[3:5] == (-0.02, 0.02)
    # Innermost thresholds: the far end of the smallest voltage's 95 % range, as the paper has.
    assert p[5] == pytest.approx(model.range95_um(printed.voltages[4])[1])
    assert p[2] == pytest.approx(model.range95_um(printed.voltages[2])[0])
    assert p[5] == pytest.approx(printed.thresholds_um[5], abs=0.01)
    assert p[2] == pytest.approx(printed.thresholds_um[2], abs=0.015)


def test_derived_table_needs_four_voltages_per_side():
    model = StepModel.from_table([(-1.0, -1.0, 0.1), (-0.5, -0.1, 0.02), (0.5, 0.1, 0.02), (1.0, 1.0, 0.1)])
    with pytest.raises(ConfigError, match="voltages_v"):
        RuleTable.from_step_model(model)


def test_with_band():
    t = RuleTable.paper("x").with_band(0.01)
    assert t.voltage(0.015) == 0.3 and t.voltage(0.005) == 0.0 and t.voltage(-0.0101) == -0.3


# -- compensating voltage -----------------------------------------------------------------
def _stuck_axis(v: float, breakaway_v: float = 0.45) -> bool:
    """A tiny axis model: friction holds it unless |v| reaches the breakaway voltage."""
    return abs(v) >= breakaway_v


def test_compensator_frees_a_stalled_axis_and_resets():
    comp = Compensator(step_v=0.05, limit_v=0.3)
    applied = []
    for _ in range(10):
        v = comp.apply(0.3)
        applied.append(v)
        moved = _stuck_axis(v)
        comp = comp.next(v, moved)
        if moved:
            break
    assert applied == pytest.approx([0.3, 0.35, 0.4, 0.45])
    assert comp.extra_v == 0.0 and comp.stalls == 0


def test_compensator_keeps_sign_limit_and_unit_range():
    comp = Compensator(step_v=0.1, limit_v=0.2)
    for _ in range(5):
        comp = comp.next(-0.3, moved=False)
    assert comp.extra_v == pytest.approx(0.2)
    assert comp.apply(-0.3) == pytest.approx(-0.5)
    assert comp.apply(0.95) == 1.0
    assert comp.apply(0.0) == 0.0


def test_compensator_hold_changes_nothing_and_after_stalls_delays():
    comp = Compensator(step_v=0.05, after_stalls=2)
    assert comp.next(0.0, moved=False) == comp
    comp = comp.next(0.3, moved=False)
    assert comp.extra_v == 0.0 and comp.stalls == 1
    comp = comp.next(0.3, moved=False)
    assert comp.extra_v == pytest.approx(0.05)
    assert comp.reset().extra_v == 0.0


@pytest.mark.parametrize(("field", "kwargs"), [("step_v", {"step_v": -0.1}), ("limit_v", {"limit_v": 3.0}), ("after_stalls", {"after_stalls": 0})])
def test_compensator_validation(field, kwargs):
    with pytest.raises(ConfigError, match=field):
        Compensator(**kwargs)
