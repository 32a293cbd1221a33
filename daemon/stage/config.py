"""A station's configuration: which drivers, the server's settings and the Zenoh session.

One TOML file describes a station. ``configs/sim.toml`` is a complete one (everything
simulated); a real station adds the driver choices and their options:

    station = "bench2"
    [motion]
    driver = "sim"                 # "sim", "analog" (skeleton), or "package.module:factory"
    [camera]
    driver = "opencv"              # "sim", "opencv", "basler", or "package.module:factory"
    [camera.opencv]                # options of the chosen camera driver
    source = "0"
    [process]                      # the stage server (rates, limits, lease)
    [zenoh]

The simulator's own sections (``[stage]``, ``[stage.x]``, the sim camera's keys in ``[camera]``)
are read by the sim drivers; a driver's options table is given to its factory as a mapping.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from daemon.errors import ConfigError
from daemon.io.config import ZenohConfig, read_toml
from daemon.io.keys import check_station
from daemon.schema import check_rules, load_section, merge, rule


@dataclass(frozen=True)
class ServerConfig:
    """The stage server (``[process]``): rates, command limits and the ownership lease."""

    state_rate_hz: float = rule(100.0, gt=0.0, max=2000.0)
    #: default time-to-live of a command when it carries none (s)
    default_ttl_s: float = rule(0.1, gt=0.0, max=10.0)
    #: the longest on-time a single command may ask for (s)
    max_on_s: float = rule(1.0, gt=0.0, max=10.0)
    #: simulator ground truth on nanoalign/<station>/sim/truth (only drivers that know it publish)
    publish_truth: bool = True
    #: queued pulses at most; more are rejected (reason "queue full")
    max_pending: int = rule(16, min=1, max=1024)
    #: a claim whose owner token has not appeared this long after it is released (s)
    claim_grace_s: float = rule(2.0, gt=0.0, max=60.0)

    def __post_init__(self) -> None:
        check_rules(self, "process")


@dataclass(frozen=True)
class DriverChoice:
    driver: str
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class StationConfig:
    station: str
    process: ServerConfig
    zenoh: ZenohConfig
    motion: DriverChoice
    camera: DriverChoice
    #: the file without the driver choices: what the simulator's sections are read from
    sim: Mapping[str, Any] = field(default_factory=dict)


def sim_view(raw: Mapping[str, Any]) -> dict[str, Any]:
    """A station file without what only the stage server reads (driver choices and their option
    tables): the simulator's own configuration."""
    out = {k: v for k, v in raw.items() if k != "motion"}
    if isinstance(out.get("camera"), Mapping):
        out["camera"] = {k: v for k, v in out["camera"].items() if k != "driver" and not isinstance(v, Mapping)}
    return out


def load_station_config(source: str | Path | Mapping[str, Any] | None = None,
                        overrides: Mapping[str, Any] | None = None) -> StationConfig:
    """Load a station from a TOML path or a mapping, with command-line ``overrides`` merged in."""
    if source is None:
        raw: dict[str, Any] = {}
    elif isinstance(source, (str, Path)):
        raw = read_toml(source)
    else:
        raw = dict(source)
    raw = merge(raw, overrides or {})
    station = check_station(raw.get("station", "sim1"))
    motion_t = dict(raw.pop("motion", {}) or {})
    if not isinstance(motion_t, dict):
        raise ConfigError(f"motion = {motion_t!r}: expected a table")
    motion = DriverChoice(str(motion_t.pop("driver", "sim")), motion_t)
    camera_t = dict(raw.get("camera", {}) or {})
    cam_driver = str(camera_t.pop("driver", "sim"))
    cam_opts: dict[str, Any] = {}
    for name in list(camera_t):
        if isinstance(camera_t[name], Mapping):  # [camera.<driver>] option tables
            opts = camera_t.pop(name)
            if name == cam_driver:
                cam_opts = dict(opts)
    raw["camera"] = camera_t
    process_t = dict(raw.get("process", {}) or {})
    process = load_section(ServerConfig, process_t, "process")
    zenoh = load_section(ZenohConfig, raw.get("zenoh", {}), "zenoh")
    # the simulator reads its own sections; the server-only [process] keys are not its business
    sim = sim_view(raw)
    return StationConfig(station=station, process=process, zenoh=zenoh, motion=motion,
                         camera=DriverChoice(cam_driver, cam_opts), sim=sim)
