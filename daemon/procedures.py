"""What the daemon does, without any socket: the mode machine and the four procedures.

**The mode machine.** ``Mode`` is the daemon's state; ``TRANSITIONS`` is the one table keyed by
(mode, event) that says what each event does in each mode: go to another mode, stay, or be
refused with a reason (the reason an operator reads). Events are the operator requests
(``home``, ``characterize``, ``identify``, ``align``, ``target``, ``stop``, ``reset``) and the
loop's own ``done`` (a procedure finished) and ``fault`` (anything that must put the stage at
0 V). ``ModeMachine`` holds the mode and the fault reason and changes them only through the table.

**Procedures.** Home, characterise, identify and align share one shape::

    procedure.next(observation) -> Pulse | Home | Wait | Done | Failed

``Observation`` is the stage state that confirmed the last command and, when the procedure
wants the camera, the newest vision result exposed after it. ``Pulse`` and ``Home`` are commands
for the stage; ``Wait`` asks for another tick; ``Done`` and ``Failed`` end it with a result whose
``op`` is always the request's verb. The control steppers do the work (``daemon.control``); this
module only gives them one face, so the daemon, the lock-step runner and a replay drive them alike.

``run_procedure`` is the lock-step runner: any procedure on any stage with ``read()``,
``pulse(vx, vy)``, ``home()`` and ``frame()`` (the simulated stage, a benchmark's model).
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from daemon import paper
from daemon.control.alignment import (
    AlignmentResult,
    AlignmentStepper,
    AwaitFrame,
    IdentificationResult,
    IdentificationStepper,
    MarkResult,
)
from daemon.control.characteristic import CharacteristicMatrix
from daemon.control.characterize import CharacterizationPlanner, CharacterizationResult, paper_plan
from daemon.control.positioning import LockstepStage, PulseCommand
from daemon.errors import CalibrationError, NanoalignError


# ============================================================================ the mode machine
class Mode(str, enum.Enum):
    IDLE = "idle"
    HOMING = "homing"
    CHARACTERIZING = "characterizing"
    IDENTIFYING = "identifying"
    ALIGNING = "aligning"
    FAULT = "fault"

    @property
    def busy(self) -> bool:
        """A procedure runs: the stage may move."""
        return self in _BUSY

    def __str__(self) -> str:
        return self.value


_BUSY = frozenset({Mode.HOMING, Mode.CHARACTERIZING, Mode.IDENTIFYING, Mode.ALIGNING})
#: the mode each starting request enters
PROCEDURE_MODE = {"home": Mode.HOMING, "characterize": Mode.CHARACTERIZING,
                  "identify": Mode.IDENTIFYING, "align": Mode.ALIGNING}
EVENTS = (*PROCEDURE_MODE, "target", "stop", "reset", "done", "fault")


@dataclass(frozen=True)
class Refusal:
    """A refused event; ``reason`` may name ``{mode}`` and ``{fault}``."""

    reason: str


def _table() -> dict[tuple[Mode, str], Mode | Refusal]:
    t: dict[tuple[Mode, str], Mode | Refusal] = {}
    for m in Mode:
        for verb, target in PROCEDURE_MODE.items():
            t[(m, verb)] = (target if m is Mode.IDLE
                            else Refusal("in fault ({fault}): send reset first") if m is Mode.FAULT
                            else Refusal("busy {mode}: send stop first"))
        # a new target during an alignment would not be used by it: refused, not silently kept
        t[(m, "target")] = (Refusal("aligning: a target cannot change during an alignment; send stop, "
                                    "or give target_px with the next align") if m is Mode.ALIGNING else m)
        t[(m, "stop")] = Mode.IDLE if m.busy else m  # a latched fault stays latched
        t[(m, "reset")] = Mode.IDLE if m is Mode.FAULT else m
        t[(m, "done")] = Mode.IDLE if m.busy else Refusal("no procedure runs in mode {mode}")
        t[(m, "fault")] = Mode.FAULT
    return t


TRANSITIONS: Mapping[tuple[Mode, str], Mode | Refusal] = _table()


class Refused(NanoalignError):
    """An event the current mode does not allow; the message says why."""


class ModeMachine:
    """The daemon's mode and fault reason, changed only through ``TRANSITIONS``."""

    def __init__(self) -> None:
        self.mode = Mode.IDLE
        self.fault_reason = ""

    def refusal(self, event: str) -> str | None:
        """Why ``event`` is refused now, or None when it is allowed."""
        out = TRANSITIONS[(self.mode, event)]
        if isinstance(out, Refusal):
            return out.reason.format(mode=self.mode.value, fault=self.fault_reason)
        return None

    def fire(self, event: str, reason: str = "") -> tuple[Mode, Mode]:
        """Apply ``event`` (``reason``: the fault's cause); returns (old, new); Refused if not allowed."""
        why = self.refusal(event)
        if why is not None:
            raise Refused(why)
        old, self.mode = self.mode, TRANSITIONS[(self.mode, event)]  # type: ignore[assignment]
        if event == "fault":
            self.fault_reason = reason
        elif self.mode is not Mode.FAULT:
            self.fault_reason = ""
        return old, self.mode


# ============================================================================== procedures
class Reading(Protocol):
    """What a procedure reads of a stage state (``daemon.io.messages.StageState``, a sim reading)."""

    counts: tuple[int, int]
    at_min: tuple[bool, bool]
    at_max: tuple[bool, bool]
    homed: bool


@dataclass(frozen=True)
class Observation:
    state: Reading  # the state that confirmed the last command
    mark: MarkResult | None = None  # a vision result exposed after it (None: no new frame)
    #: the limit switches were judged already (the daemon's supervisor lets a procedure drive off
    #: a limit it started at); False: any limit ends the procedure (the lock-step runner)
    limits_judged: bool = False

    @property
    def at_limit(self) -> bool:
        return not self.limits_judged and (any(self.state.at_min) or any(self.state.at_max))


@dataclass(frozen=True)
class Pulse:
    """Drive (vx, vy) (±1.0 drive units) for one on-time, then 0 V."""

    vx: float
    vy: float
    on_s: float = paper.PULSE_ON_S


@dataclass(frozen=True)
class Home:
    """Find the scales' reference mark."""


@dataclass(frozen=True)
class Wait:
    why: str


@dataclass(frozen=True)
class Done:
    result: dict[str, Any]  # for last_result: "op" is the request's verb, "success" True
    artifact: Any = None  # what the daemon keeps (a matrix, a characterisation), or None
    message: str = ""  # one line for the event


@dataclass(frozen=True)
class Failed:
    reason: str
    result: dict[str, Any] = field(default_factory=dict)  # for last_result
    artifact: Any = None  # e.g. the failed AlignmentResult


Step = Pulse | Home | Wait | Done | Failed


@dataclass
class Progress:
    """What a status shows of a running procedure: the pulses it asked for, what it does now."""

    pulses: int = 0
    phase: str = ""

    def note(self, step: Step) -> Step:
        if isinstance(step, Pulse):
            self.pulses += 1
        elif isinstance(step, Wait):
            self.phase = step.why
        elif isinstance(step, Home):
            self.phase = "finding the reference mark"
        return step


class Procedure(Protocol):
    verb: str  # the request that started it: home, characterize, identify, align

    @property
    def wants_frame(self) -> bool: ...

    def next(self, obs: Observation) -> Step: ...


def _pulse(cmd: PulseCommand) -> Pulse:
    return Pulse(*cmd.voltages_v)


class HomeProcedure:
    verb = "home"
    wants_frame = False

    def __init__(self) -> None:
        self._sent = False

    def next(self, obs: Observation) -> Step:
        if not self._sent:
            self._sent = True
            return Home()
        if obs.state.homed:
            return Done({"op": "home", "success": True, "counts": list(obs.state.counts)},
                        message=f"homed at counts {tuple(obs.state.counts)}")
        return Wait("finding the reference mark")


class CharacterizeProcedure:
    """The paper's Section 3.1 on whatever stage this is (no camera): ``Done.artifact`` is the
    ``CharacterizationResult``."""

    verb = "characterize"
    wants_frame = False

    def __init__(self, planner: CharacterizationPlanner):
        self._planner = planner
        self.plan = planner.plan

    @classmethod
    def paper(cls, repetitions: int = 50, um_per_count: float = paper.ENCODER_UM_PER_COUNT) -> "CharacterizeProcedure":
        """Table 1's voltages on both axes, ``repetitions`` recorded pulses each."""
        return cls(CharacterizationPlanner(paper_plan(repetitions), um_per_count))

    def next(self, obs: Observation) -> Step:
        p = self._planner
        try:
            if not p.started:
                p.start(obs.state)
            else:
                p.observe(obs.state)  # the state that confirmed the last pulse
            cmd = p.next_command()
            if cmd is not None:
                return Pulse(cmd.vx, cmd.vy)
            result: CharacterizationResult = p.result()
        except CalibrationError as exc:
            return Failed(f"characterisation failed: {exc}", {"op": self.verb, "success": False})
        table = {a: [[r.voltage, r.n, r.mean_um, r.sd_um, r.stall_fraction] for r in result.stats[a]]
                 for a in result.axes}
        return Done({"op": self.verb, "success": True,
                     "pulses": self.plan.recorded_pulses + p.return_pulses_total, "table": table},
                    artifact=result, message=f"characterised in {self.plan.recorded_pulses} recorded pulses")


class IdentifyProcedure:
    """The characteristic-matrix search: ``Done.artifact`` is the ``CharacteristicMatrix``."""

    verb = "identify"

    def __init__(self, stepper: IdentificationStepper):
        self._stepper = stepper

    @property
    def wants_frame(self) -> bool:
        return self._stepper.wants_frame

    def next(self, obs: Observation) -> Step:
        if obs.at_limit:
            return Failed("identification failed: the stage hit a travel limit; start nearer the middle",
                          {"op": self.verb, "success": False})
        try:
            out = self._stepper.next(obs.state.counts, obs.mark)
        except CalibrationError as exc:
            return Failed(f"identification failed: {exc}", {"op": self.verb, "success": False})
        if isinstance(out, PulseCommand):
            return _pulse(out)
        if isinstance(out, AwaitFrame):
            return Wait(out.reason)
        assert isinstance(out, IdentificationResult)
        m = np.asarray(out.matrix.matrix)
        return Done({"op": self.verb, "success": True, "pulses": out.pulses, "matrix": m.tolist(),
                     "residual_rms_px": out.matrix.residual_rms_px,
                     "condition_number": out.matrix.condition_number},
                    artifact=out.matrix,
                    message=f"characteristic matrix identified in {out.pulses} pulses: {m.round(5).tolist()}")


class CalibrationCheck:
    """Does the characteristic matrix describe this stage? Each measurement at rest is compared
    with the first of the alignment: the matrix predicts the mark's image motion from the
    encoder's motion (Δc = A·Δs); a disagreement beyond the uncertainty of both sides (the two
    centres' covariances, two readings of the scale's quantisation, and ``rel_error`` of the
    prediction for the matrix's own error and lens distortion) at ``sigmas`` is a wrong matrix —
    one from another station, or a scale off — which would otherwise report a false success."""

    def __init__(self, matrix: CharacteristicMatrix, um_per_count: float, sigmas: float = 6.0,
                 rel_error: float = 0.02):
        self.a = np.asarray(matrix.matrix, dtype=float)
        self.var_s_um2 = 2 * um_per_count**2 / 12.0  # two readings, each uniform in one count
        self.um_per_count, self.sigmas, self.rel_error = um_per_count, sigmas, rel_error
        self._first: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def check(self, counts: Any, mark: MarkResult | None) -> str | None:
        """None while they agree, else why not (for the fault)."""
        if mark is None or not mark.found:
            return None
        s = np.asarray(counts, dtype=float) * self.um_per_count
        c = np.asarray(mark.center_px, dtype=float)
        cov = np.asarray(mark.covariance_px2, dtype=float) if mark.covariance_px2 is not None else np.zeros((2, 2))
        if not np.all(np.isfinite(cov)):
            cov = np.zeros((2, 2))
        if self._first is None:
            self._first = (s, c, cov)
            return None
        s0, c0, cov0 = self._first
        predicted = self.a @ (s - s0)
        r = (c - c0) - predicted
        var = cov + cov0 + self.var_s_um2 * (self.a @ self.a.T) + (self.rel_error**2 * float(predicted @ predicted)
                                                                   + 1e-6) * np.eye(2)
        if float(r @ np.linalg.solve(var, r)) <= self.sigmas**2:
            return None
        return (f"calibration does not match this stage: the encoder moved ({(s - s0)[0]:+.3f}, {(s - s0)[1]:+.3f}) µm "
                f"and the mark ({(c - c0)[0]:+.3f}, {(c - c0)[1]:+.3f}) px, where the characteristic matrix predicts "
                f"({predicted[0]:+.3f}, {predicted[1]:+.3f}) px; identify the matrix on this stage")


class AlignProcedure:
    """Measure → move → re-measure until the camera says the mark is within tolerance; every
    measurement is also checked against the matrix (``CalibrationCheck``)."""

    verb = "align"

    def __init__(self, stepper: AlignmentStepper, check: CalibrationCheck | None = None):
        self._stepper = stepper
        self._check = check if check is not None else CalibrationCheck(stepper.matrix, stepper.um_per_count)

    @property
    def wants_frame(self) -> bool:
        return self._stepper.wants_frame

    @property
    def estimate(self):
        """The Kalman estimate ((x, y) µm, (sd x, sd y) µm) of the positioning under way, or None."""
        return self._stepper.estimate

    @property
    def goal_um(self) -> tuple[float, float] | None:
        """The running positioning's goal (µm, the scale's frame): with the camera's error it
        places the mark's position on the scale for the viewer (goal − error)."""
        return self._stepper.goal_um

    @property
    def stepper(self) -> AlignmentStepper:
        return self._stepper

    def next(self, obs: Observation) -> Step:
        wrong = self._check.check(obs.state.counts, obs.mark)
        if wrong is not None:
            return Failed(wrong, {"op": self.verb, "success": False})
        if obs.at_limit:
            out = self._stepper.abort("travel limit")
        else:
            out = self._stepper.next(obs.state.counts, obs.mark)
        if isinstance(out, PulseCommand):
            return _pulse(out)
        if isinstance(out, AwaitFrame):
            return Wait(out.reason)
        assert isinstance(out, AlignmentResult)
        result = {"op": self.verb, "success": out.success, "reason": out.reason, "pulses": out.pulses,
                  "iterations": out.iterations,
                  "residual_nm": [out.residual_um[0] * 1e3, out.residual_um[1] * 1e3],
                  "residual_px": list(out.residual_px)}
        if out.success:
            return Done(result, artifact=out, message=f"aligned: residual {out.residual_um[0] * 1e3:+.1f}, "
                                                       f"{out.residual_um[1] * 1e3:+.1f} nm in {out.pulses} pulses")
        return Failed(f"alignment failed: {out.reason} after {out.pulses} pulses", result, artifact=out)


# ============================================================================ lock-step runner
def run_procedure(stage: LockstepStage, procedure: Procedure, locate: Callable[[np.ndarray], MarkResult] | None = None,
                  on_step: Callable[[Any, Any, Step], None] | None = None, max_steps: int = 1_000_000) -> Done | Failed:
    """Drive ``procedure`` on ``stage`` in lock-step (one command per step) until it ends.

    ``stage``: ``read()``, ``pulse(vx, vy)`` and ``home()`` returning readings, ``frame()`` ->
    (image, ...) when the procedure wants the camera; ``locate``: image -> vision result
    (``daemon.vision.find_fiducial``); ``on_step(reading, mark, step)`` after every step.
    """
    reading = stage.read()
    for _ in range(max_steps):
        mark = locate(stage.frame()[0]) if (procedure.wants_frame and locate is not None) else None
        step = procedure.next(Observation(reading, mark))
        if on_step is not None:
            on_step(reading, mark, step)
        if isinstance(step, (Done, Failed)):
            return step
        if isinstance(step, Pulse):
            reading = stage.pulse(step.vx, step.vy)
        elif isinstance(step, Home):
            reading = stage.home()
    return Failed(f"{procedure.verb}: no end after {max_steps} steps", {"op": procedure.verb, "success": False})


__all__ = [
    "AlignProcedure", "CalibrationCheck", "CharacterizeProcedure", "Done", "EVENTS", "Failed", "Home", "HomeProcedure",
    "IdentifyProcedure", "Mode", "ModeMachine", "Observation", "PROCEDURE_MODE", "Procedure", "Progress", "Pulse",
    "Refusal", "Refused", "Step", "TRANSITIONS", "Wait", "run_procedure",
]
