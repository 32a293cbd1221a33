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
