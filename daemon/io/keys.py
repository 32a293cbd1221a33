"""Every Zenoh key expression of nanoalign, in one place (see docs/protocol.md).

All keys live under ``nanoalign/<station>/``, so many stations share one Zenoh network and a
fleet can be listed with a wildcard (``nanoalign/*/stage/alive``).
"""

from __future__ import annotations

from dataclasses import dataclass

from daemon.errors import ConfigError

PREFIX = "nanoalign"
PROTOCOL_VERSION = 3

_FORBIDDEN = set("/*$?#@ ")


def check_station(station: str) -> str:
    """Return ``station`` if it is a valid single key chunk, else raise ConfigError."""
    if not isinstance(station, str) or not station or _FORBIDDEN & set(station):
        raise ConfigError(f"station = {station!r}: expected a non-empty name without / * $ ? # @ or spaces")
    return station


@dataclass(frozen=True)
class StationKeys:
    """The key expressions of one station."""

    station: str

    def __post_init__(self) -> None:
        check_station(self.station)

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.station}"

    # stage process
    @property
    def stage_cmd(self) -> str:  # daemon -> stage: pulse/jog/stop/home commands (JSON)
        return f"{self.root}/stage/cmd"

    @property
    def stage_state(self) -> str:  # stage -> all: encoder readings and output state (JSON)
        return f"{self.root}/stage/state"

    @property
    def stage_event(self) -> str:  # stage -> all: rejections, dead-man stops, faults (JSON)
        return f"{self.root}/stage/event"

    @property
    def stage_info(self) -> str:  # queryable: what the stage is (JSON)
        return f"{self.root}/stage/info"

    @property
    def stage_alive(self) -> str:  # liveliness token of the stage process
        return f"{self.root}/stage/alive"

    @property
    def stage_claim(self) -> str:  # queryable: claim the stage's lease (JSON claim -> lease)
        return f"{self.root}/stage/claim"

    def stage_owner(self, src: str = "*") -> str:  # liveliness token of the lease's (would-be) owner
        return f"{self.root}/stage/owner/{src}"

    # camera
    @property
    def camera_frame(self) -> str:  # camera -> all: raw frames with a binary header
        return f"{self.root}/camera/frame"

    # daemon (operators' side)
    @property
    def daemon_status(self) -> str:  # daemon -> all: the status (JSON), every tick or every n
        return f"{self.root}/daemon/status"

    @property
    def daemon_event(self) -> str:  # daemon -> all: mode changes, faults, warnings (JSON)
        return f"{self.root}/daemon/event"

    @property
    def daemon_alive(self) -> str:  # liveliness token of the daemon
        return f"{self.root}/daemon/alive"

    def api(self, op: str = "*") -> str:  # queryable on the daemon: requests (``*`` = every op)
        return f"{self.root}/api/{op}"

    # simulator ground truth: benchmarks and tests only, never read by anything that controls
    @property
    def sim_truth(self) -> str:
        return f"{self.root}/sim/truth"


def all_stations_alive() -> str:
    """Wildcard over every station's stage liveliness token."""
    return f"{PREFIX}/*/stage/alive"
