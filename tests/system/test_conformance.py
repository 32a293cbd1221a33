"""``nanoalign conformance`` against the simulated stage process: every rule passes, each measured."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.system


def test_every_rule_passes_on_the_simulated_stage(stage_proc, tmp_path) -> None:
    _, port = stage_proc
    out = tmp_path / "conformance.json"
    run = subprocess.run([sys.executable, "-m", "daemon.cli", "conformance", "--station", "t1", "--connect",
                          f"tcp/127.0.0.1:{port}", "--yes", "--repeat", "3", "--json", str(out)],
                         capture_output=True, text=True, timeout=120)
    print(run.stdout)
    assert "MOVES THE STAGE" in run.stdout.splitlines()[1]  # said before anything moves
    report = json.loads(out.read_text())
    results = {r["rule"]: r for r in report["results"]}
    failed = [f"{r['rule']}: {r['detail']}" for r in report["results"] if not r["passed"]]
    assert not failed and run.returncode == 0, "\n".join(failed) + run.stderr
    assert len(results) == 10
    # the timed rules report what they measured
    # the timed rules report what they measured (the bounds are the rules' own, see docs/protocol.md)
    assert {"held_median_s", "seen_max_s"} <= set(results["dead-man: an unrefreshed jog goes to 0 V"]["figures"])
    assert "lease_zero_median_s" in results["lease: the owner's session gone -> 0 V, a new owner may claim"]["figures"]
    assert "stop_median_s" in results["stop always wins (from the owner and from anyone)"]["figures"]
    # small moves only: the net travel stays within a few µm
    assert abs(report["travel_counts"][0]) < 500 and report["travel_counts"][1] == 0


def test_a_refresh_that_reaches_the_stage_after_the_ttl_is_repeated_not_failed() -> None:
    """Refreshes sent in time but delivered late (a loaded machine) let the jog run out after its
    full ttl on the stage's clock: the stage did what the rule says, so the dead-man rule repeats
    that run instead of failing the stage. Here the stage loses every refresh of the first jog."""
    from daemon.io.config import ZenohConfig
    from daemon.io.zenoh_session import free_port, open_session
    from daemon.stage.conformance import Conformance
    from daemon.stage.config import ServerConfig
    from daemon.stage.server import StageServer
    from test_stage_server import CountingMotion

    port = free_port()
    s1 = open_session(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    cfg = ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",))
    s2 = open_session(cfg)
    server = StageServer(s1, "cf1", CountingMotion(), None, ServerConfig())
    lost = []  # the refreshes of the first jog, lost until it has run out
    first = {"seen": False, "ran_out": False}

    def losing_refreshes(sample) -> None:
        if json.loads(sample.payload.to_bytes()).get("op") == "jog" and not first["ran_out"]:
            if first["seen"]:
                lost.append(1)
                return
            first["seen"] = True
        StageServer._on_command(server, sample)

    server._on_command = losing_refreshes
    server.start()
    event = server.rules.event

    def noting_the_deadman(kind: str, *args, **kwargs) -> None:
        first["ran_out"] = first["ran_out"] or kind == "deadman"  # from here on every command arrives
        event(kind, *args, **kwargs)

    server.rules.event = noting_the_deadman
    conf = Conformance(s2, "cf1", cfg, repeat=2, log=lambda line: None)
    try:
        conf.quantum_s = 0.01
        conf.c.wait_alive(10.0)
        conf.c.claim()
        r = conf.rule_deadman_jog()
        assert lost and r.figures["late_refresh_retries"] >= 1, (len(lost), r)
        assert r.passed, r
    finally:
        conf.close()
        server.stop()
        s2.close()
        s1.close()
