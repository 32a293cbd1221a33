"""The simulated stage as a process on Zenoh: the simulator's drivers behind the stage server.

The protocol (validation, order, TTL, dead-man, ownership, queue, publishing) lives once in
``daemon.stage``; this module only connects the simulator's motion and camera drivers
(``daemon.sim.drivers``) to it. ``nanoalign stage --config configs/sim.toml`` does the same
through the station configuration.
"""

from __future__ import annotations

import threading

import zenoh

from daemon.sim.drivers import SimCamera, SimMotion
from daemon.sim.stage import SimConfig, SimulatedStage
from daemon.stage.server import StageServer


class StageProcess(StageServer):
    """Serve a SimulatedStage on a Zenoh session until ``stop()``."""

    def __init__(self, config: SimConfig, session: zenoh.Session, seed: int | None = None):
        self.stage = SimulatedStage(config, seed=seed)
        lock = threading.Lock()
        super().__init__(session, config.station, SimMotion(self.stage, lock), SimCamera(self.stage, lock),
                         config.process)
