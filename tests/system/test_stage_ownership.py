"""One owner per stage, over real processes: a daemon killed with SIGKILL releases the stage at once
(0 V, no wait for a time-to-live), a restarted daemon is not locked out, and while a daemon owns the
stage nobody else can move it, not even in its name."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from daemon.io import messages as msg
from daemon.io.config import ZenohConfig
from daemon.io.ctl import DaemonClient
from daemon.io.keys import StationKeys
from daemon.io.processes import end_process, spawn_daemon, wait_listening
from daemon.io.stage_client import StageClient, StageOwnedError
from daemon.io.zenoh_session import free_port, open_session

pytestmark = pytest.mark.system

OWNER_SCRIPT = textwrap.dedent("""
    import sys, threading
    from daemon.io.config import ZenohConfig
    from daemon.io.stage_client import StageClient
    from daemon.io.zenoh_session import open_session
    s = open_session(ZenohConfig(connect=(sys.argv[1],)))
    c = StageClient(s, "t1", src="crasher")
    c.wait_alive(30.0)
    c.send("jog", 0.3, 0.0, ttl_s=10.0)  # a long ttl: only the lease can stop it
    print("jogging", c.src, flush=True)
    threading.Event().wait()
""")


def test_sigkilled_owner_releases_the_stage_at_once(client, stage_proc) -> None:
    _, port = stage_proc
    child = subprocess.Popen([sys.executable, "-c", OWNER_SCRIPT, f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE,
                             text=True)
    try:
        line = child.stdout.readline()
        assert line.startswith("jogging crasher-")
        src = line.split()[1]
        client.wait_for(lambda c: c.state.output_v == (0.3, 0.0) and c.state.owner == src, 10.0, "the child's jog")
        with pytest.raises(StageOwnedError, match=f"stage t1 is owned by {src} since "):
            client.claim()
        os.kill(child.pid, signal.SIGKILL)
        child.wait(10)
        client.wait_for(lambda c: c.state.output_v == (0.0, 0.0) and c.state.owner == "", 5.0, "0 V on lease loss")
        released = client.wait_for(lambda c: next((e for e in c.events if e.kind == "owner" and e.reason == "released"),
                                                  None), 5.0, "the release event")
        assert src in released.message and "token gone" in released.message
    finally:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)
            child.wait(10)
        child.stdout.close()
    # the next sender is not locked out
    assert client.claim().owner == client.src
    done = client.wait_done(client.pulse(0.0, 0.0), 5.0)
    assert done.owner == client.src, [(e.kind, e.message) for e in client.events][-6:]


def test_a_restarted_daemon_takes_the_stage_back_and_others_are_refused(stage_proc, tmp_path) -> None:
    _, sp = stage_proc
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{sp}",)))
    other = StageClient(session, "t1", src="other-operator", subscribe_frames=False)
    try:
        other.wait_alive(30.0)
        for run in range(2):
            dp = free_port()
            daemon = spawn_daemon(None, sp, dp, station="t1", cwd=tmp_path)
            dsession = ctl = None
            try:
                wait_listening(daemon, 60.0)  # its session listens by then
                dsession = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{dp}",)))
                ctl = DaemonClient(dsession, "t1")
                ctl.wait_mode(("idle",), timeout_s=60.0)
                st = ctl.wait_result(ctl.request("home")["request"], 30.0)
                assert st["last_result"]["success"], st
                owner = other.wait_for(lambda c: c.state.owner, 5.0, "an owner")
                assert owner.startswith("nanoalign-daemon-t1-")
                with pytest.raises(StageOwnedError, match=f"owned by {owner}"):
                    other.pulse(0.5, 0.5)
                if run == 1:  # a forger in the owner's exact name (every state shows it), seq 10^15
                    counts = other.state.counts
                    for op in ("jog", "stop", "jog"):
                        forged = msg.StageCommand(seq=10**15, op=op, vx=0.9 * (op == "jog"), ttl_s=5.0, src=owner)
                        session.put(StationKeys("t1").stage_cmd, msg.encode_command(forged))
                    other.wait_for(lambda c: sum(e.reason == "not the owner" and "not signed" in e.message
                                                 for e in c.events) >= 2, 5.0, "the forgeries refused")
                    assert other.state.counts == counts and other.state.output_v == (0.0, 0.0)
                    st = ctl.wait_result(ctl.request("home")["request"], 30.0)  # not locked out
                    assert st["last_result"]["success"] and st["mode"] == "idle", st
                if run == 0:  # a crash: the next daemon must not be locked out
                    os.kill(daemon.pid, signal.SIGKILL)
                    daemon.wait(10)
                    other.wait_for(lambda c: c.state.owner == "", 5.0, "the crashed daemon's lease to go")
            finally:
                if ctl is not None:
                    ctl.close()
                if dsession is not None:
                    dsession.close()
                end_process(daemon)
    finally:
        other.close()
        session.close()
