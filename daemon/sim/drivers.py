"""The simulator as a motion driver and a camera driver of the stage server.

Both share one ``SimulatedStage`` (the camera renders the mark where the simulated stage really
is) through the ``shared`` mapping the server's factory passes to every driver of a station.
With a real motion driver, the simulated camera renders the mark at the reference position.
This module is the whole of what connecting the simulator takes: the protocol lives in
``daemon.stage``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from typing import Any

from daemon.io.clock import Deadlines
from daemon.sim.stage import SimulatedStage, load_sim_config
from daemon.stage.drivers import CameraDriver, CameraFrame, CameraInfo, MotionDriver, MotionInfo, MotionReading


def _shared_stage(station: Any, shared: dict[str, Any]) -> tuple[SimulatedStage, threading.Lock]:
    if "sim_stage" not in shared:
        shared["sim_stage"] = SimulatedStage(load_sim_config(station.sim))
        shared["sim_lock"] = threading.Lock()  # the output and camera threads both touch the stage
    return shared["sim_stage"], shared["sim_lock"]


class SimMotion(MotionDriver):
    """Two simulated piezo axes and scales: each quantum of drive is one draw of the step model."""

    def __init__(self, stage: SimulatedStage, lock: threading.Lock):
        self.stage, self._lock = stage, lock
        self._quantum_s = stage.config.stage.pulse_on_s

    def open(self) -> MotionInfo:
        st = self.stage.config.stage
        return MotionInfo(kind="simulated", model="SimulatedStage (Kuo et al. 2008, Table 1)",
                          um_per_count=st.um_per_count, quantum_s=st.pulse_on_s, pulse_period_s=st.pulse_period_s,
                          travel_um=(st.x.travel_um, st.y.travel_um))

    def drive(self, vx: float, vy: float, on_s: float) -> None:
        with self._lock:
            self.stage.drive(vx, vy, quanta=max(1, round(on_s / self._quantum_s)), duration_s=on_s)

    def zero(self) -> None:
        pass  # the simulated output is 0 V whenever drive() is not called

    def read(self) -> MotionReading:
        r = self.stage.read()
        return MotionReading(counts=r.counts, at_min=r.at_min, at_max=r.at_max, homed=r.homed)

    def home(self) -> None:
        with self._lock:
            self.stage.home()

    def truth(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """(true position µm, true mark centre px): for nanoalign/<station>/sim/truth only."""
        t = self.stage.truth()
        return t.position_um, t.mark_center_px


class SimCamera(CameraDriver):
    """Renders the mark where the simulated stage is, at ``camera.frame_rate_hz``."""

    def __init__(self, stage: SimulatedStage, lock: threading.Lock, follows_stage: bool = True):
        self.stage, self._lock, self.follows_stage = stage, lock, follows_stage
        self._timer = Deadlines(1.0 / stage.config.camera.frame_rate_hz)
        self._started = False

    def open(self) -> CameraInfo:
        c = self.stage.config.camera
        return CameraInfo(kind="simulated", model="simulated camera (daemon.sim.camera)", width=c.width_px,
                          height=c.height_px, pixel_format="mono8", frame_rate_hz=c.frame_rate_hz)

    def start(self) -> None:
        self._timer.start()
        self._started = True

    def grab(self, timeout_s: float) -> CameraFrame:
        if not self._started:
            self.start()
        self._timer.wait()  # the simulated camera's own frame clock
        stamp_ns = time.time_ns()  # time of validity: the exposure, before rendering
        camera = self.stage.camera  # only the camera thread renders
        with self._lock:
            pos = self.stage.position_um if self.follows_stage else (0.0, 0.0)
            center_px = camera.center_px_for(pos)
        image, truth = camera.render(center_px)
        return CameraFrame(image=image, stamp_ns=stamp_ns, truth=(pos, truth.center_px))


def make_motion(options: Mapping[str, Any], station: Any, shared: dict[str, Any]) -> SimMotion:
    stage, lock = _shared_stage(station, shared)
    shared["sim_motion"] = True
    return SimMotion(stage, lock)


def make_camera(options: Mapping[str, Any], station: Any, shared: dict[str, Any]) -> SimCamera:
    follows = bool(shared.get("sim_motion"))
    stage, lock = _shared_stage(station, shared)
    return SimCamera(stage, lock, follows_stage=follows)
