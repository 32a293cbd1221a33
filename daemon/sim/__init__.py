"""The simulated stage and camera: a first-class stage that speaks the same protocol as hardware.

In-process and lock-step: ``SimulatedStage.from_config(config, seed=...)``.
As a process over Zenoh: ``nanoalign stage --config configs/sim.toml`` — the simulator's motion and
camera drivers (``daemon.sim.drivers``) behind the stage server (``daemon.stage``).
"""

from daemon.sim.camera import Camera, CameraConfig, FrameTruth
from daemon.sim.stage import (
    AxisConfig,
    SimConfig,
    SimulatedStage,
    StageConfig,
    StageReading,
    StageTruth,
    load_sim_config,
)

__all__ = [
    "AxisConfig",
    "Camera",
    "CameraConfig",
    "FrameTruth",
    "SimConfig",
    "SimulatedStage",
    "StageConfig",
    "StageReading",
    "StageTruth",
    "load_sim_config",
]
