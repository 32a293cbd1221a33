"""Benchmark of the stage server's safety timing on the simulated stage process (two OS processes
over Zenoh on 127.0.0.1): how fast the output reaches 0 V when it must.

- the conformance suite's timed rules, repeated: pulse confirmation, stop, the jog dead-man
  (held_s by the stage's clock, and as the client sees it), lease loss when the owner's session
  closes;
- the daemon-crash dead-man: an owner process jogging with a 10 s ttl is killed with SIGKILL; time
  from the kill to a state at 0 V with no owner (Zenoh sees the process go; the lease ends).

Each figure is the median of ``--reps`` runs with the min and max (the machine's noise).

    python bench/stage.py [--reps 10]
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon.io.config import ZenohConfig  # noqa: E402
from daemon.io.processes import end_process, spawn_stage  # noqa: E402
from daemon.io.stage_client import StageClient  # noqa: E402
from daemon.io.zenoh_session import free_port, open_session  # noqa: E402
from daemon.stage.conformance import Conformance, table  # noqa: E402

OWNER = """
import sys, threading
from daemon.io.config import ZenohConfig
from daemon.io.stage_client import StageClient
from daemon.io.zenoh_session import open_session
c = StageClient(open_session(ZenohConfig(connect=(sys.argv[1],))), "bench", src="crasher")
c.wait_alive(30.0)
c.send("jog", 0.3 * float(sys.argv[2]), 0.0, ttl_s=10.0)
print("jogging", flush=True)
threading.Event().wait()
"""


def _fmt(xs: list[float]) -> str:
    return f"{statistics.median(xs) * 1e3:7.1f} ms  (min {min(xs) * 1e3:.1f}, max {max(xs) * 1e3:.1f}, n {len(xs)})"


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--reps", type=int, default=10)
    a = p.parse_args()
    port = free_port()
    proc = spawn_stage(None, port, station="bench")
    zcfg = ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",))
    session = open_session(zcfg)
    try:
        suite = Conformance(session, "bench", zcfg, repeat=a.reps, log=lambda s: None)
        results = suite.run()
        print(table(results))
        figures = {k: v for r in results for k, v in r.figures.items()}
        obs = suite.c
        kills = []
        for i in range(a.reps):
            obs.release()
            obs.wait_for(lambda c: c.state.owner == "", 5.0, "no owner")
            child = subprocess.Popen([sys.executable, "-c", OWNER, f"tcp/127.0.0.1:{port}", str((-1) ** i)],
                                     stdout=subprocess.PIPE, text=True)
            try:
                assert child.stdout.readline().startswith("jogging")
                obs.wait_for(lambda c: c.state.output_v != (0.0, 0.0), 5.0, "the child's jog")
                t = time.monotonic()
                os.kill(child.pid, signal.SIGKILL)
                obs.wait_for(lambda c: c.state.output_v == (0.0, 0.0) and c.state.owner == "", 5.0, "0 V")
                kills.append(time.monotonic() - t)
            finally:
                if child.poll() is None:
                    os.kill(child.pid, signal.SIGKILL)
                child.wait(10)
                child.stdout.close()
        suite.close()
        print()
        print(f"pulse confirmed after sending    {figures['confirm_median_s'] * 1e3:7.1f} ms (median, max {figures['confirm_max_s'] * 1e3:.1f})")
        print(f"stop -> 0 V                      {figures['stop_median_s'] * 1e3:7.1f} ms (median, max {figures['stop_max_s'] * 1e3:.1f})")
        print(f"jog dead-man held_s (ttl 100 ms) {figures['held_median_s'] * 1e3:7.1f} ms (median, max {figures['held_max_s'] * 1e3:.1f})")
        print(f"jog dead-man 0 V seen by client  {figures['seen_median_s'] * 1e3:7.1f} ms (median, max {figures['seen_max_s'] * 1e3:.1f})")
        print(f"owner session closed -> 0 V     {figures['lease_zero_median_s'] * 1e3:7.1f} ms (median, max {figures['lease_zero_max_s'] * 1e3:.1f})")
        print(f"owner SIGKILLed -> 0 V, no owner {_fmt(kills)}")
    finally:
        session.close()
        end_process(proc)
    return 0 if all(r.passed for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
