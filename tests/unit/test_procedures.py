"""The mode machine, exhaustively, and the procedures' one shape — no socket anywhere."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from daemon import paper
from daemon.control import AlignmentConfig, AlignmentStepper, CharacteristicMatrix, IdentificationStepper
from daemon.control import paper_positioner_factory
from daemon.control.characterize import CharacterizationPlan, CharacterizationPlanner
from daemon.io.messages import REQUEST_OPS
from daemon.procedures import (
    EVENTS,
    TRANSITIONS,
    AlignProcedure,
    CharacterizeProcedure,
    Done,
    Failed,
    Home,
    HomeProcedure,
    IdentifyProcedure,
    Mode,
    ModeMachine,
    Observation,
    Pulse,
    Refused,
    Wait,
    run_procedure,
)
from daemon.sim import SimulatedStage
from daemon.vision import find_fiducial

BUSY = [Mode.HOMING, Mode.CHARACTERIZING, Mode.IDENTIFYING, Mode.ALIGNING]
STARTS = {"home": Mode.HOMING, "characterize": Mode.CHARACTERIZING, "identify": Mode.IDENTIFYING,
          "align": Mode.ALIGNING}


def _expected(mode: Mode, event: str) -> Mode | str:
    """docs/api.md, "accepted when", as a function: the new mode, or a word of the refusal."""
    if event in STARTS:
        return STARTS[event] if mode is Mode.IDLE else "reset first" if mode is Mode.FAULT else "stop first"
    if event == "target":
        return "during an alignment" if mode is Mode.ALIGNING else mode
    if event == "stop":
        return Mode.IDLE if mode in BUSY else mode
    if event == "reset":
        return Mode.IDLE if mode is Mode.FAULT else mode
    if event == "done":
        return Mode.IDLE if mode in BUSY else "no procedure"
    assert event == "fault"
    return Mode.FAULT


def _machine_in(mode: Mode) -> ModeMachine:
    m = ModeMachine()
    if mode is Mode.FAULT:
        m.fire("fault", "stage gone")
    elif mode is not Mode.IDLE:
        m.fire(next(v for v, mm in STARTS.items() if mm is mode))
    assert m.mode is mode
    return m


def test_the_table_covers_every_mode_and_event() -> None:
    assert set(TRANSITIONS) == set(itertools.product(Mode, EVENTS))
    assert set(REQUEST_OPS) <= set(EVENTS)  # every operator request is an event of the table


@pytest.mark.parametrize(("mode", "event"), list(itertools.product(Mode, EVENTS)))
def test_every_mode_and_event_as_the_api_documents(mode: Mode, event: str) -> None:
    m = _machine_in(mode)
    want = _expected(mode, event)
    if isinstance(want, Mode):
        assert m.refusal(event) is None
        old, new = m.fire(event, "why")
        assert (old, new) == (mode, want)
        assert m.fault_reason == ("why" if new is Mode.FAULT and event == "fault" else
                                  "stage gone" if new is Mode.FAULT else "")
    else:
        why = m.refusal(event)
        assert why is not None and want in why, why
        with pytest.raises(Refused, match=want):
            m.fire(event)
        assert m.mode is mode  # a refused event changes nothing


def test_a_refusal_names_the_mode_and_the_fault() -> None:
    m = _machine_in(Mode.FAULT)
    assert m.refusal("align") == "in fault (stage gone): send reset first"
    assert _machine_in(Mode.IDENTIFYING).refusal("home") == "busy identifying: send stop first"


class _Reading:
    def __init__(self, counts=(0, 0), homed=False, limit=False):
        self.counts, self.homed = counts, homed
        self.at_min, self.at_max = (limit, False), (False, False)


def test_home_sends_home_then_waits_for_the_homed_flag() -> None:
    p = HomeProcedure()
    assert isinstance(p.next(Observation(_Reading())), Home)
    assert isinstance(p.next(Observation(_Reading())), Wait)
    done = p.next(Observation(_Reading((3, -4), homed=True)))
    assert isinstance(done, Done) and done.result == {"op": "home", "success": True, "counts": [3, -4]}


def test_each_procedure_ends_with_its_verb() -> None:
    stage = SimulatedStage.from_config(None, seed=2)
    plan = CharacterizationPlan(repetitions=3)
    char = run_procedure(stage, CharacterizeProcedure(CharacterizationPlanner(plan, stage.um_per_count)))
    assert isinstance(char, Done) and char.result["op"] == "characterize" and char.result["success"]
    ident = run_procedure(stage, IdentifyProcedure(IdentificationStepper(paper_positioner_factory(0.05),
                                                                         um_per_count=stage.um_per_count)),
                          find_fiducial)
    assert isinstance(ident, Done) and ident.result["op"] == "identify"
    assert isinstance(ident.artifact, CharacteristicMatrix)
    target = stage.camera.center_px_for((0.3, -0.2))
    align = run_procedure(stage, AlignProcedure(AlignmentStepper(ident.artifact, target, paper_positioner_factory(),
                                                                 AlignmentConfig(margin_um=0.003))), find_fiducial)
    assert isinstance(align, Done) and align.result["op"] == "align"
    assert np.all(np.abs(align.result["residual_nm"]) <= 20.0)


def test_failures_are_results_not_exceptions() -> None:
    stage = SimulatedStage.from_config(None, seed=3)
    stepper = AlignmentStepper(CharacteristicMatrix.from_matrix(paper.TABLE4_CASE_I), (383.5, 246.5),
                               paper_positioner_factory())
    proc = AlignProcedure(stepper)
    lost = proc.next(Observation(_Reading(), None))
    assert isinstance(lost, Wait)
    out = proc.next(Observation(_Reading(limit=True)))
    assert isinstance(out, Failed) and "travel limit" in out.reason and out.result["op"] == "align"
    ident = IdentifyProcedure(IdentificationStepper(paper_positioner_factory(0.05)))
    out = ident.next(Observation(_Reading(limit=True)))
    assert isinstance(out, Failed) and out.reason.startswith("identification failed")
    assert isinstance(stage, SimulatedStage)


def test_a_pulse_is_one_on_time_of_the_paper() -> None:
    assert Pulse(0.4, -0.3).on_s == paper.PULSE_ON_S
