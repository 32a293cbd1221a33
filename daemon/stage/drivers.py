"""The two interfaces a station's hardware implements, and the registry that finds them by name.

A driver knows its device and nothing else: no Zenoh, no threads, no validation, no protocol.
The stage server (``daemon.stage.server``) calls it from its own threads and implements every
rule of docs/protocol.md once, for every driver.

``MotionDriver`` (called from the server's output thread only, one call at a time):

- ``open() -> MotionInfo``       connect; the output is 0 V afterwards
- ``drive(vx, vy, on_s)``        apply (vx, vy) in [-1, 1] drive units now, for ``on_s`` seconds,
                                 then 0 V *by itself* (hardware-timed where possible: a hung
                                 server must not leave the motors driven); returns within on_s
- ``zero()``                     0 V now (stop, faults, shutdown)
- ``read() -> MotionReading``    scale counts from the reference mark, limit switches, homed
- ``home()``                     find the scales' reference mark (may block; bounded)
- ``close()``                    0 V and release the device

``CameraDriver`` (called from the server's camera thread only):

- ``open() -> CameraInfo``       connect and apply the configured settings
- ``start()`` / ``stop()``       acquisition on / off
- ``grab(timeout_s) -> CameraFrame | None``
                                 the newest frame (2-D uint8 or uint16) with its exposure time
                                 (CLOCK_REALTIME ns); None when none came within the timeout
                                 (the driver reconnects by itself when its device is lost)
- ``close()``

Errors a driver raises on purpose are ``DriverError``: the server turns them into a ``fault``
event and 0 V (motion) or a ``camera`` event (camera) and keeps serving.
"""

from __future__ import annotations

import abc
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from daemon.errors import ConfigError, StageError


class DriverError(StageError):
    """A driver cannot do what it was asked (device gone, refused to start, hardware fault)."""


@dataclass(frozen=True)
class MotionInfo:
    """What a motion driver is. ``quantum_s``: the output resolution in time (the server ticks at it)."""

    kind: str  # "simulated" or "hardware"
    model: str  # e.g. "SimulatedStage", "NI USB-6211 + 2x PI E-660"
    um_per_count: float  # scale resolution
    quantum_s: float  # on-time quantum: the server's output tick (10 ms on the paper's stage)
    pulse_period_s: float = 0.030  # the driving period the motors were characterised at
    travel_um: tuple[tuple[float, float], tuple[float, float]] = ((-1e9, 1e9), (-1e9, 1e9))
    axes: tuple[str, str] = ("x", "y")


@dataclass(frozen=True)
class MotionReading:
    counts: tuple[int, int]  # scale counts from the reference mark, per axis
    at_min: tuple[bool, bool]  # limit switches
    at_max: tuple[bool, bool]
    homed: bool
    fault: str = ""  # non-empty: the hardware says it cannot move (the server holds 0 V)


@dataclass(frozen=True)
class CameraInfo:
    kind: str  # "simulated" or "hardware"
    model: str
    width: int
    height: int
    pixel_format: str  # "mono8" or "mono16"
    frame_rate_hz: float
    extra: Mapping[str, Any] = field(default_factory=dict)  # exposure, gain, serial, source ...


@dataclass(frozen=True)
class CameraFrame:
    image: np.ndarray  # (height, width) uint8 or uint16
    stamp_ns: int  # exposure time, CLOCK_REALTIME ns
    truth: Any = None  # simulator only: (position_um, mark_center_px) for nanoalign/<station>/sim/truth


class MotionDriver(abc.ABC):
    """Drive two piezo axes and read their scales. See the module docstring."""

    @abc.abstractmethod
    def open(self) -> MotionInfo: ...

    @abc.abstractmethod
    def drive(self, vx: float, vy: float, on_s: float) -> None: ...

    @abc.abstractmethod
    def zero(self) -> None: ...

    @abc.abstractmethod
    def read(self) -> MotionReading: ...

    @abc.abstractmethod
    def home(self) -> None: ...

    def close(self) -> None:
        self.zero()


class CameraDriver(abc.ABC):
    """Deliver the newest frame with its exposure time. See the module docstring."""

    @abc.abstractmethod
    def open(self) -> CameraInfo: ...

    def start(self) -> None:
        pass

    @abc.abstractmethod
    def grab(self, timeout_s: float) -> CameraFrame | None: ...

    def stop(self) -> None:
        pass

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------------------- registry
#: name -> "module:factory". A factory takes (options: dict from the TOML section, station: the
#: whole station config mapping, shared: dict for drivers that share one device) and returns a driver.
MOTION_DRIVERS: dict[str, str] = {
    "sim": "daemon.sim.drivers:make_motion",
    "analog": "daemon.stage.analog_motion:make_motion",
}
CAMERA_DRIVERS: dict[str, str] = {
    "sim": "daemon.sim.drivers:make_camera",
    "opencv": "daemon.stage.opencv_camera:make_camera",
    "basler": "daemon.stage.basler_camera:make_camera",
}

Factory = Callable[[Mapping[str, Any], Mapping[str, Any], dict[str, Any]], Any]


def _factory(table: dict[str, str], what: str, name: str) -> Factory:
    target = table.get(name)
    if target is None and ":" in name:
        target = name  # "package.module:factory" for a driver outside nanoalign
    if target is None:
        raise ConfigError(f"{what}.driver = {name!r}: expected one of {', '.join(map(repr, table))} "
                          f"or 'package.module:factory'")
    module, _, attr = target.partition(":")
    try:
        return getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"{what}.driver = {name!r}: cannot load {target}: {exc}") from exc


def motion_factory(name: str) -> Factory:
    return _factory(MOTION_DRIVERS, "motion", name)


def camera_factory(name: str) -> Factory:
    return _factory(CAMERA_DRIVERS, "camera", name)
