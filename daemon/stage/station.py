"""Build a station's stage server from its configuration: drivers found by name."""

from __future__ import annotations

from typing import Any

import zenoh

from daemon.stage.config import StationConfig
from daemon.stage.drivers import CameraDriver, MotionDriver, camera_factory, motion_factory
from daemon.stage.server import StageServer


def make_drivers(cfg: StationConfig) -> tuple[MotionDriver, CameraDriver | None]:
    """The motion and camera drivers named by ``[motion] driver`` and ``[camera] driver``."""
    shared: dict[str, Any] = {}
    motion = motion_factory(cfg.motion.driver)(cfg.motion.options, cfg, shared)
    camera = None
    if cfg.camera.driver != "none":
        camera = camera_factory(cfg.camera.driver)(cfg.camera.options, cfg, shared)
    return motion, camera


def make_server(cfg: StationConfig, session: zenoh.Session) -> StageServer:
    motion, camera = make_drivers(cfg)
    return StageServer(session, cfg.station, motion, camera, cfg.process)
