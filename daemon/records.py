"""What one loop tick hands to the recorder: everything the tick read, sensed, decided and did.

All messages of one tick are recorded together, so a run can be replayed and debugged from the
recording alone. Frozen dataclasses of plain values (numpy arrays only for images); units in
the names; ``None`` where a tick had nothing of that kind (no new frame, no command, ...).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class VisionRecord:
    """The vision result of a new frame (see daemon.vision.FiducialResult)."""

    frame_seq: int
    found: bool
    reason: str
    center_px: tuple[float, float]  # (x = column, y = row), NaN when not found
    radius_px: float
    covariance_px2: tuple[tuple[float, float], tuple[float, float]]
    rms_residual_px: float
    coverage: float  # the fraction of the edge the fit used (visible, clean spokes)
    n_edge_points: int
    elapsed_ms: float  # time vision took in the tick
    #: the final spoke pass's edge points (N, 2) px (x, y), and which of them the fit used (N,)
    edge_points_px: np.ndarray | None = field(default=None, repr=False)
    edge_inliers: np.ndarray | None = field(default=None, repr=False)
    #: the coarse search's thresholded (and cleaned) image on the shrunk frame, and its factor
    binary: np.ndarray | None = field(default=None, repr=False)
    binary_factor: int = 1


@dataclass(frozen=True)
class CommandRecord:
    """The command the tick published to the stage."""

    seq: int
    op: str
    vx: float
    vy: float
    on_s: float
    ttl_s: float


@dataclass(frozen=True)
class StateRecord:
    """The stage state a tick read, every field (see daemon.io.messages.StageState)."""

    seq: int
    stamp_ns: int
    t_s: float
    counts: tuple[int, int]
    um_per_count: float
    at_min: tuple[bool, bool]
    at_max: tuple[bool, bool]
    homed: bool
    output_v: tuple[float, float]
    cmd_seq: int
    pulses: int
    fault: str = ""
    owner: str = ""
    settled_ns: int = 0


@dataclass(frozen=True)
class RequestRecord:
    """An operator request the tick took from the queue: its verb, id and body."""

    op: str
    id: int
    target_px: tuple[float, float] | None = None
    repetitions: int | None = None
    who: str = ""


@dataclass(frozen=True)
class StageEventRecord:
    """A stage event that arrived since the previous tick (see daemon.io.messages.StageEvent)."""

    seq: int
    stamp_ns: int
    kind: str
    message: str
    cmd_seq: int = -1
    src: str = ""
    reason: str = ""


@dataclass(frozen=True)
class TickRecord:
    """One tick of the control loop.

    ``t_s`` is when the tick started on the daemon's monotonic clock (s) and
    ``stamp_ns`` its wall-clock time; ``lateness_ms`` how late the tick woke; ``busy_ms`` how long
    the tick's work took. ``mode`` is the state machine's mode after the tick.
    """

    tick: int
    t_s: float
    stamp_ns: int
    lateness_ms: float
    busy_ms: float
    overruns: int
    mode: str
    # read
    counts: tuple[int, int] | None  # newest encoder counts
    position_um: tuple[float, float] | None  # counts x um_per_count
    output_v: tuple[float, float] | None  # what the stage reports it applies
    state_age_ms: float | None  # how old the newest stage state is
    frame_seq: int | None  # newest frame's seq (whether or not it was new this tick)
    # sense
    image: np.ndarray | None = field(default=None, repr=False)  # a new frame (uint8), when logged
    vision: VisionRecord | None = None
    target_px: tuple[float, float] | None = None
    error_um: tuple[float, float] | None = None  # target - mark through stage_from_image
    estimate_um: tuple[float, float] | None = None  # Kalman estimate of the stage position
    estimate_sd_um: tuple[float, float] | None = None
    #: where the running positioning drives the stage (µm, scale frame): the position at which
    #: the camera would see the mark on the target; with error_um it places the camera's view
    #: of the stage next to the encoder and the Kalman estimate (goal - error)
    goal_um: tuple[float, float] | None = None
    # decide / act
    command: CommandRecord | None = None
    events: tuple[str, ...] = ()  # human-readable events of this tick (mode changes, faults)
    #: time each phase took (ms): read, sense, decide, act, and the PREVIOUS tick's record (this
    #: tick's record phase is still running when the record is made); None when not measured
    phases_ms: tuple[float, float, float, float, float] | None = None
    # what the tick decided from, for replay (daemon.replay; docs/recording.md)
    state: StateRecord | None = None  # the stage state read, every field
    stage_alive: bool | None = None  # the stage's liveliness as read
    frame_stamp_ns: int | None = None  # the newest frame's exposure stamp
    frame_size_px: tuple[int, int] | None = None  # its (width, height)
    vision_result: Any = None  # the daemon.vision.FiducialResult sensed this tick (no intermediates)
    vision_tracked: bool = False  # that result came from the ROI tracker (around the previous result)
    decision_image: np.ndarray | None = field(default=None, repr=False)  # the frame a decision used
    requests: tuple[RequestRecord, ...] = ()  # taken from the queue this tick
    stage_events: tuple[StageEventRecord, ...] = ()  # arrived since the previous tick
    last_result: dict[str, Any] | None = None  # the daemon's last procedure result after the tick


@dataclass(frozen=True)
class StaticRecord:
    """Constants of a run, logged once as static: configuration and calibration."""

    station: str
    period_s: float
    image_size_px: tuple[int, int]  # (width, height)
    um_per_count: float
    stage_from_image: tuple[tuple[float, float], tuple[float, float]] | None
    target_px: tuple[float, float] | None
    tolerance_um: float
    controller: str
    config_toml: str  # the daemon's effective configuration, as text
    # for replay (docs/recording.md)
    software: str = ""  # "nanoalign <version>"
    config_json: str = ""  # the effective DaemonConfig (every field, overrides included), as JSON
    matrix_json: str = ""  # the characteristic-matrix file in force at start, verbatim ("" = none)
    characterization_json: str = ""  # the characterisation file in force at start, verbatim
    step_models: str = ""  # where the step models come from (a file, or "Table 1 (paper)")
    stage_src: str = ""  # the daemon's sender name on the stage link (stage events name it)
    simulation_json: str = ""  # a simulated stage's SimConfig and seed, as JSON ("" = not known)
