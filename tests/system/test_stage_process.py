"""The stage process and a client in two OS processes, over real Zenoh on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest


pytestmark = pytest.mark.system


def test_info_home_pulses_and_truth(client) -> None:
    info = client.query_info()
    assert info["kind"] == "simulated" and info["um_per_count"] == 0.02
    assert info["camera"] == {"width": 768, "height": 494, "pixel_format": "mono8", "frame_rate_hz": 30.0}
    seq = client.send("home")
    client.wait_for(lambda c: c.state.cmd_seq >= seq and c.state.homed, 5.0, "homing")
    start = client.state.counts
    for _ in range(5):
        done = client.wait_done(client.pulse(1.0, -1.0, ttl_s=2.0), timeout_s=5.0)
    assert done.counts[0] > start[0] + 50 and done.counts[1] < start[1] - 50
    assert done.pulses == 5
    # the encoder reading agrees with the simulator's ground truth to within one count
    t = client.wait_for(lambda c: c.truth.get("state") if c.truth.get("state") and
                        c.truth["state"].seq >= done.seq else None, 5.0, "truth")
    truth_counts = np.floor(np.asarray(t.position_um) / 0.02 + 0.5)
    assert np.all(np.abs(truth_counts - np.asarray(client.state.counts)) <= 1)


def test_frames_arrive_decoded_with_truth(client) -> None:
    f0 = client.wait_frame(0, timeout_s=5.0)
    f1 = client.wait_frame(f0.seq, timeout_s=5.0)
    assert f1.image.shape == (494, 768) and f1.image.dtype == np.uint8
    assert f1.seq > f0.seq and f1.stamp_ns >= f0.stamp_ns
    ft = client.wait_for(lambda c: c.truth.get("frame"), 5.0, "frame truth")
    assert ft.mark_center_px == pytest.approx((383.5, 246.5), abs=60)  # near the reference


def test_malformed_stale_and_expired_commands_change_nothing(client) -> None:
    before = client.wait_for(lambda c: c.state, 5.0, "a state")
    pub = client.session.declare_publisher(client.keys.stage_cmd)
    pub.put(b'{"v":3,"type":"cmd","seq":99,"op":"pulse","vx":NaN}')
    ev = client.wait_event("rejected", 5.0)
    assert "vx" in ev.message
    pub.put(json.dumps({"v": 3, "type": "cmd", "seq": 5, "op": "pulse", "vx": 2.0}).encode())
    assert "vx" in client.wait_event("rejected", 5.0, after_seq=ev.seq).message
    # an old seq from the same sender is ignored
    client._seq = 10
    # a long ttl: this pulse must run, however late the stage's output tick wakes on a loaded
    # machine (with the default 0.1 s it could expire, and the counts below would be off by it)
    zero = client.pulse(0.0, 0.0, ttl_s=5.0)
    client._seq = 3
    client.pulse(1.0, 1.0)
    stale = client.wait_event("stale", 5.0)
    assert stale.cmd_seq == 4
    # a pulse that cannot start within its ttl expires unexecuted
    client._seq = 20
    seq = client.pulse(1.0, 1.0, ttl_s=1e-6)
    assert client.wait_for(lambda c: c.dropped(seq), 5.0, "the pulse's expiry").reason == "expired"
    assert client.dropped(zero) is None
    after = client.wait_for(lambda c: c.state if c.state.seq > before.seq + 3 else None, 5.0, "new states")
    # only the valid 0 V pulse ran
    assert after.counts == before.counts and after.pulses == before.pulses + 1
    pub.undeclare()


def test_deadman_stops_an_unrefreshed_jog(client) -> None:
    ttl_s = 0.3  # well above a refresh's delay on a loaded machine
    # refreshed every ~30 ms: it keeps moving and the dead-man stays quiet
    seq = client.send("jog", 0.7, 0.0, ttl_s=ttl_s)
    client.wait_for(lambda c: c.state.output_v == (0.7, 0.0), 5.0, "jog output")
    for _ in range(8):
        n = client.state.pulses
        client.wait_for(lambda c: c.state.pulses >= n + 3, 5.0, "jog progress")
        seq = client.send("jog", 0.7, 0.0, ttl_s=ttl_s)
    assert not [e for e in client.events if e.kind == "deadman"]
    ev = client.wait_event("deadman", 5.0)
    assert ev.cmd_seq == seq
    # measured by the stage's own clock: not before the ttl, and within a few output ticks
    assert ttl_s <= ev.held_s < ttl_s + 0.5
    st = client.wait_for(lambda c: c.state if c.state.output_v == (0.0, 0.0) else None, 5.0, "0 V")
    assert st.output_v == (0.0, 0.0)


def test_a_latest_state_client_reads_the_newest_state_without_a_callback(stage_proc) -> None:
    from daemon.io.config import ZenohConfig
    from daemon.io.stage_client import StageClient
    from daemon.io.zenoh_session import open_session

    _, port = stage_proc
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    c = StageClient(session, "t1", src="latest", subscribe_frames=False, latest_state=True)
    try:
        c.wait_alive(timeout_s=30.0)
        first = c.state
        c.wait_for(lambda k: k.state.seq > first.seq + 5, 5.0, "newer states")
        done = c.wait_done(c.pulse(1.0, 0.0, ttl_s=2.0), timeout_s=5.0)
        assert done.pulses == first.pulses + 1 and done.counts[0] > first.counts[0]
        # the state is the newest one: later reads never go back
        seqs = [c.wait_for(lambda k, n=n: k.state if k.state.seq > n else None, 5.0, "a state").seq
                for n in range(done.seq, done.seq + 3)]
        assert seqs == sorted(seqs) and c.bad_messages == 0
    finally:
        c.close()
        session.close()


def test_stop_wins_and_sigterm_ends_at_zero_volts(client, stage_proc) -> None:
    proc, _ = stage_proc
    client.send("jog", 1.0, 1.0, ttl_s=5.0)
    client.wait_for(lambda c: c.state.output_v == (1.0, 1.0), 5.0, "jog output")
    seq = client.stop()
    ev = client.wait_event("stopped", 5.0)
    assert ev.cmd_seq == seq
    client.wait_for(lambda c: c.state.output_v == (0.0, 0.0), 5.0, "0 V after stop")
    client.send("jog", -1.0, 0.0, ttl_s=5.0)
    client.wait_for(lambda c: c.state.output_v == (-1.0, 0.0), 5.0, "jog output")
    os.kill(proc.pid, signal.SIGTERM)
    assert proc.wait(timeout=15) == 0
    last = client.wait_for(lambda c: c.state if c.state.output_v == (0.0, 0.0) else None, 5.0, "final state")
    assert last.output_v == (0.0, 0.0)
    client.wait_for(lambda c: not c.alive, 5.0, "the liveliness token to go")
    proc.output.join()
    assert "stopped at 0 V" in proc.output.text()
