"""The stage server in this process over real Zenoh on loopback, with a small motion driver written
here: what a driver's failures do (latched fault, 0 V, motion refused) and a stage without a camera."""

from __future__ import annotations

import threading
import time

import pytest

from daemon.io import messages as msg

from daemon.io.config import ZenohConfig
from daemon.io.stage_client import StageClient
from daemon.io.zenoh_session import free_port, open_session
from daemon.stage.config import ServerConfig
from daemon.stage.drivers import DriverError, MotionDriver, MotionInfo, MotionReading
from daemon.stage.server import StageServer

pytestmark = pytest.mark.system


class CountingMotion(MotionDriver):
    """Counts one step per quantum of positive drive; fails on drive number ``fail_at``."""

    def __init__(self, fail_at: int = 0):
        self.fail_at, self.drives, self.x, self.hw_fault = fail_at, 0, 0, ""

    def open(self) -> MotionInfo:
        return MotionInfo(kind="hardware", model="counting test driver", um_per_count=0.02, quantum_s=0.01)

    def drive(self, vx: float, vy: float, on_s: float) -> None:
        self.drives += 1
        if self.drives == self.fail_at:
            raise DriverError("amplifier does not answer")
        self.x += 1 if vx > 0 else -1 if vx < 0 else 0

    def zero(self) -> None:
        pass

    def read(self) -> MotionReading:
        return MotionReading(counts=(self.x, 0), at_min=(False, False), at_max=(False, False), homed=True,
                             fault=self.hw_fault)

    def home(self) -> None:
        self.x = 0


@pytest.fixture()
def served():
    def start(motion: MotionDriver, before_start=None):
        port = free_port()
        s1 = open_session(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)))
        s2 = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
        server = StageServer(s1, "srv1", motion, None, ServerConfig())
        if before_start is not None:
            before_start(server)
        server.start()
        client = StageClient(s2, "srv1", subscribe_frames=False)
        client.wait_alive(10.0)
        opened.append((server, client, s1, s2))
        return server, client

    opened: list = []
    yield start
    for server, client, s1, s2 in opened:
        client.close()
        server.stop()
        s2.close()
        s1.close()


def test_a_driver_that_raises_latches_a_fault_at_zero_volts(served) -> None:
    server, c = served(CountingMotion(fail_at=3))
    assert c.query_info()["camera"] is None and c.query_info()["kind"] == "hardware"
    seq = c.pulse(0.5, 0.0, on_s=0.05)
    ev = c.wait_event("fault", 5.0)
    assert "amplifier does not answer" in ev.message
    st = c.wait_for(lambda k: k.state if k.state.fault else None, 5.0, "a state with the fault")
    assert st.output_v == (0.0, 0.0) and st.counts == (2, 0) and "restart" in st.fault
    later = c.pulse(0.5, 0.0)
    refused = c.wait_for(lambda k: k.dropped(later), 5.0, "the refusal")
    assert refused.reason == "fault" and c.dropped(seq) is None  # the failing pulse had started


def test_a_fault_the_hardware_reports_holds_motion_until_it_clears(served) -> None:
    motion = CountingMotion()
    server, c = served(motion)
    motion.hw_fault = "E-stop pressed"
    c.wait_for(lambda k: k.state.fault == "E-stop pressed", 5.0, "the fault in the state")
    seq = c.pulse(0.5, 0.0)
    assert c.wait_for(lambda k: k.dropped(seq), 5.0, "the refusal").reason == "fault"
    motion.hw_fault = ""
    c.wait_for(lambda k: k.state.fault == "", 5.0, "the fault cleared")
    assert c.wait_done(c.pulse(0.5, 0.0), 5.0).counts == (1, 0)


class GateLock:
    """The server's lock, with a gate the test holds: ``waiting`` is set once the output tick
    asks for the lock while the test holds it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.held_by_test = False
        self.waiting = threading.Event()

    def hold(self) -> None:
        self._lock.acquire()
        self.held_by_test = True

    def let_go(self) -> None:
        self.held_by_test = False
        self._lock.release()

    def __enter__(self):
        if self.held_by_test and threading.current_thread().name == "stage-output":
            self.waiting.set()
        self._lock.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self._lock.release()


def test_a_pulse_arriving_while_the_tick_waits_for_the_lock_still_expires(served) -> None:
    """A command that arrives while the output tick waits for the lock (a claim or an owner
    token being handled holds it) is judged by a tick time taken after it arrived: its ttl
    cannot be met, so it expires unexecuted; it never runs with a negative age."""
    motion, gate = CountingMotion(), GateLock()
    server, c = served(motion, before_start=lambda s: setattr(s, "_lock", gate))
    c.claim()
    gate.hold()
    try:
        assert gate.waiting.wait(5.0), "the output tick never asked for the lock"
        seq = c._seq = c._seq + 1
        cmd = c.sign(msg.StageCommand(seq=seq, op="pulse", vx=1.0, ttl_s=1e-6, stamp_ns=time.time_ns(), src=c.src))
        server._inbox.append((msg.encode_command(cmd), time.monotonic()))  # as the subscriber callback does
    finally:
        gate.let_go()
    assert c.wait_for(lambda k: k.dropped(seq), 5.0, "the pulse's expiry").reason == "expired"
    assert motion.drives == 0 and motion.x == 0


def test_frames_ride_below_states_and_events_and_commands_are_never_dropped_by_their_sender(served) -> None:
    # Zenoh keeps one transmit queue per priority on a link: the stage's frames (11 MB/s) must not
    # share theirs with the states and events, and a command (a stop) is not dropped by the
    # client's own queue (daemon/io/qos.py)
    import zenoh

    from daemon.io import qos

    server, c = served(CountingMotion())
    assert qos.FRAME["priority"] == qos.TRUTH["priority"] == zenoh.Priority.DATA_LOW
    assert server._pub_state.priority == server._pub_event.priority == zenoh.Priority.DATA_HIGH
    assert c._pub.priority == zenoh.Priority.REAL_TIME
    assert c._pub.congestion_control == zenoh.CongestionControl.BLOCK
    # lower numbers are higher priorities in Zenoh
    assert int(zenoh.Priority.REAL_TIME) < int(zenoh.Priority.DATA_HIGH) < int(zenoh.Priority.DATA_LOW)
    done = c.wait_done(c.pulse(0.5, 0.0, ttl_s=2.0), timeout_s=5.0)
    assert done.counts[0] == 1
