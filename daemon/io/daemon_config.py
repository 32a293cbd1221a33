"""The daemon's configuration (configs/daemon.toml), typed and range-checked at start."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from daemon import paper
from daemon.control.alignment import AlignmentConfig
from daemon.errors import ConfigError
from daemon.io.config import ZenohConfig, read_toml
from daemon.schema import check_rules, load_section, merge, rule
from daemon.io.keys import check_station
from daemon.io.realtime import RealtimeConfig
from daemon.io.recording import RerunConfig
from daemon.vision.config import VisionConfig


@dataclass(frozen=True)
class AlignConfig:
    """How the daemon aligns (see daemon.control.alignment.AlignmentConfig)."""

    controller: str = rule("greedy", choices=("paper", "greedy", "dp", "belief"))
    #: "estimate": stop on the Kalman fusion of encoder and camera; "encoder": as published
    stop_on: str = rule("estimate", choices=("estimate", "encoder"))
    tolerance_um: float = rule(paper.TOLERANCE_UM, gt=0.0, max=10.0)
    margin_um: float = rule(0.002, min=0.0, max=10.0)
    confidence: float = rule(0.995, gt=0.5, max=0.999999)
    max_iterations: int = rule(10, min=1, max=1000)
    max_pulses: int = rule(300, min=1, max=100000)
    positioning_max_pulses: int = rule(60, min=1, max=100000)
    frames_per_measurement: int = rule(2, min=1, max=100)
    max_missed_frames: int = rule(5, min=0, max=1000)
    #: the camera's typical position SD through the matrix (µm): the band better controllers aim at
    vision_sd_um: float = rule(0.002, gt=0.0, max=1.0)
    adapt_gain: bool = True
    #: after a pulse, wait this long for a frame exposed after it before deciding on the encoder
    #: alone (one frame period is enough at 30 Hz; 0 = never wait)
    wait_for_frame_s: float = rule(0.1, min=0.0, max=10.0)
    #: where the mark must end up (x, y) in image px; empty = the frame's centre
    target_px: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        check_rules(self, "align")
        if len(self.target_px) not in (0, 2):
            raise ConfigError(f"align.target_px = {list(self.target_px)!r}: expected [] or [x, y] (px)")
        if self.adapt_gain and self.controller in ("dp", "belief"):
            raise ConfigError(f"align.adapt_gain = true with align.controller = {self.controller!r}: the policy would "
                              "be re-solved (seconds) inside a control tick; use 'greedy' or adapt_gain = false")
        if self.stop_on == "encoder" and self.tolerance_um - self.margin_um < paper.ENCODER_UM_PER_COUNT / 2:
            raise ConfigError(f"align.stop_on = 'encoder' with tolerance - margin = "
                              f"{(self.tolerance_um - self.margin_um) * 1e3:.1f} nm: a 20 nm scale cannot read errors "
                              f"below half a count; use stop_on = 'estimate'")
        if self.margin_um >= self.tolerance_um:
            raise ConfigError(f"align.margin_um = {self.margin_um!r}: expected below tolerance_um = {self.tolerance_um!r}")

    def alignment(self) -> AlignmentConfig:
        """The control core's ``AlignmentConfig``: every field the two share, taken from here."""
        shared = {f.name for f in dataclasses.fields(AlignmentConfig)} & {f.name for f in dataclasses.fields(self)}
        return AlignmentConfig(**{name: getattr(self, name) for name in shared})


@dataclass(frozen=True)
class FaultConfig:
    """When the daemon declares a fault, drives 0 V and says so."""

    #: no stage state for this long (or its liveliness token gone): "stage gone"
    stage_timeout_s: float = rule(0.5, gt=0.0, max=60.0)
    #: no new frame for this long while a procedure needs the camera: "camera frames lost"
    frame_timeout_s: float = rule(0.5, gt=0.0, max=60.0)
    #: a command not confirmed executed within this long: "stage did not execute"
    command_timeout_s: float = rule(0.5, gt=0.0, max=60.0)
    #: a pulse not started by the stage within this long after it arrives is dropped there
    pulse_ttl_s: float = rule(0.1, gt=0.0, max=10.0)
    #: this many consecutive non-zero pulses without a count of motion on any axis: "stall"
    #: (the compensating voltage has had its chance by then)
    stall_pulses: int = rule(25, min=2, max=100000)
    #: encoder motion beyond this many counts while no command of the daemon's is pending: the
    #: stage was moved by someone else (a fault while a procedure runs, a warning when idle)
    foreign_motion_counts: int = rule(2, min=1, max=1000000)

    def __post_init__(self) -> None:
        check_rules(self, "faults")


@dataclass(frozen=True)
class CalibrationConfig:
    """Where the daemon keeps what it measured. Relative file names are in ``state_dir``."""

    #: the daemon's state directory; "" = ``$STATE_DIRECTORY`` (set by systemd's
    #: ``StateDirectory=``), else ``~/.local/state/nanoalign/<station>/``
    state_dir: str = ""
    #: characteristic matrix file (written by identification, read at start if it exists)
    matrix_file: str = "nanoalign-matrix.json"
    #: characterisation file (written by characterize, read at start when it exists); without
    #: one the step models are the paper's Table 1
    characterization_file: str = "nanoalign-characterization.json"


@dataclass(frozen=True)
class AuditConfig:
    """The audit log of operator requests (JSON lines): empty file = no audit log."""

    file: str = "nanoalign-audit.jsonl"
    #: rotated at this size, keeping ``backups`` older files
    max_bytes: int = rule(10_000_000, min=10_000, max=10_000_000_000)
    backups: int = rule(5, min=0, max=1000)

    def __post_init__(self) -> None:
        check_rules(self, "audit")


@dataclass(frozen=True)
class DaemonConfig:
    station: str = rule("sim1")
    #: the control period: one pulse per tick at most (the paper's 30 ms driving time)
    period_s: float = rule(paper.PULSE_PERIOD_S, gt=0.005, max=10.0)
    #: status publications every n ticks
    status_every: int = rule(1, min=1, max=1000)
    #: Python's thread switch interval (s): how long another thread (Zenoh callbacks, the
    #: recorder) may hold the interpreter when the loop's deadline comes (Python's default 0.005)
    switch_interval_s: float = rule(0.005, gt=0.0, max=0.1)
    #: connects to the stage (7447) and listens for operators (7448), loopback only by default
    zenoh: ZenohConfig = ZenohConfig(connect=("tcp/127.0.0.1:7447",), listen=("tcp/127.0.0.1:7448",))
    align: AlignConfig = AlignConfig()
    faults: FaultConfig = FaultConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    audit: AuditConfig = AuditConfig()
    vision: VisionConfig = VisionConfig()
    recording: RerunConfig = RerunConfig()
    realtime: RealtimeConfig = RealtimeConfig()

    def __post_init__(self) -> None:
        check_rules(self, "")
        check_station(self.station)


def state_directory(config: DaemonConfig, environ: Mapping[str, str] | None = None) -> Path:
    """The daemon's state directory (absolute): ``calibration.state_dir``, else
    ``$STATE_DIRECTORY`` (systemd; the first of a colon-separated list), else
    ``$XDG_STATE_HOME/nanoalign/<station>`` (default ``~/.local/state/nanoalign/<station>``)."""
    env = os.environ if environ is None else environ
    if config.calibration.state_dir:
        return Path(config.calibration.state_dir).expanduser().absolute()
    if env.get("STATE_DIRECTORY"):
        return Path(env["STATE_DIRECTORY"].split(":")[0]).absolute()
    base = Path(env["XDG_STATE_HOME"]) if env.get("XDG_STATE_HOME") else Path.home() / ".local" / "state"
    return (base / "nanoalign" / config.station).absolute()


def resolve_state_paths(config: DaemonConfig, environ: Mapping[str, str] | None = None,
                        create: bool = True) -> DaemonConfig:
    """The config with its calibration files and audit log as absolute paths in the state directory
    (absolute names stay as they are; an empty name stays empty). Creates the directory."""
    d = state_directory(config, environ)
    if create:
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"calibration.state_dir: cannot create {d} ({exc.strerror})") from exc
    cal = config.calibration

    def place(name: str) -> str:
        return str(name and (Path(name).expanduser() if Path(name).expanduser().is_absolute() else d / name))

    return replace(config, calibration=replace(cal, state_dir=str(d), matrix_file=place(cal.matrix_file),
                                               characterization_file=place(cal.characterization_file)),
                   audit=replace(config.audit, file=place(config.audit.file)))


def load_daemon_config(source: Mapping[str, Any] | str | Path | None = None,
                       overrides: Mapping[str, Any] | None = None) -> tuple[DaemonConfig, str]:
    """Load the daemon config from a TOML path or a mapping, with ``overrides`` merged over it
    (command-line options); returns (config, the file's TOML text)."""
    text = ""
    if source is None:
        raw: Mapping[str, Any] = {}
    elif isinstance(source, (str, Path)):
        raw = read_toml(source)
        text = Path(source).read_text(encoding="utf-8")
    elif isinstance(source, Mapping):
        raw = source
    else:
        raise ConfigError(f"config = {source!r}: expected a path, a mapping or None")
    return load_section(DaemonConfig, merge(raw, overrides or {})), text
