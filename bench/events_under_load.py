"""Do the stage's events reach a client whose link is congested by frames, on a loaded machine?

    .venv/bin/python bench/events_under_load.py --rounds 4 --hog 6 --before 2f1c0aa

Each round starts a simulated stage process (two OS processes over Zenoh on 127.0.0.1) and a
client that subscribes to its events, its states and its camera frames, and handles each frame
slowly (``--slow-ms`` of busy work in the frame callback: a consumer that cannot keep up with
11 MB/s of frames, as a loaded daemon is). The client then sends ``--burst`` malformed commands,
one every 2 ms; the stage must answer each with a ``rejected`` event. Counted: the events that
arrive within ``--wait-s`` of the burst, and the states per second received meanwhile. With
``--before REV`` the stage of that revision (a git worktree, ``bench/revision.py``) runs as a second arm,
the arms alternating round by round under the same hog (``stress-ng --cpu N``, bounded in time,
at normal priority).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from daemon.io.config import ZenohConfig
from daemon.io.keys import StationKeys
from daemon.io.processes import end_process, spawn_stage
from daemon.io.zenoh_session import free_port, open_session
from revision import revision_tree

#: frames the slow client takes before the burst (the link is congested by then)
_FRAMES_FIRST = 10


def one_round(tree: Path | None, station: str, burst: int, slow_s: float, wait_s: float) -> dict:
    port = free_port()
    proc = spawn_stage(None, port, station=station, seed=3, env={"PYTHONPATH": str(tree)} if tree else None)
    session = None
    try:
        session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
        k = StationKeys(station)
        rejected, states, frames = [0], [0], [0]  # counts, each written by one Zenoh callback thread
        all_in, alive, flowing = threading.Event(), threading.Event(), threading.Event()

        def on_event(sample) -> None:
            e = json.loads(sample.payload.to_bytes())
            if e.get("kind") == "rejected" and "malformed" in e.get("message", ""):
                rejected[0] += 1
                if rejected[0] >= burst:
                    all_in.set()

        def on_frame(sample) -> None:
            frames[0] += 1
            if frames[0] >= _FRAMES_FIRST:
                flowing.set()
            t = time.perf_counter()
            while time.perf_counter() - t < slow_s:
                pass

        subs = [session.declare_subscriber(k.stage_event, on_event),
                session.declare_subscriber(k.stage_state, lambda s: states.__setitem__(0, states[0] + 1)),
                session.liveliness().declare_subscriber(k.stage_alive, lambda s: alive.set(), history=True)]
        if not alive.wait(60.0):
            raise RuntimeError("the stage process did not come up")
        subs.append(session.declare_subscriber(k.camera_frame, on_frame))
        if not flowing.wait(30.0):
            raise RuntimeError(f"fewer than {_FRAMES_FIRST} frames in 30 s")
        pub = session.declare_publisher(k.stage_cmd)
        s0, t0 = states[0], time.monotonic()
        for i in range(burst):
            pub.put(b'{"v":3,"type":"cmd","seq":%d,"op":"pulse","vx":NaN}' % (i + 1))
            time.sleep(0.002)
        all_in.wait(wait_s)
        dt = time.monotonic() - t0
        return {"got": rejected[0], "states_hz": (states[0] - s0) / dt}
    finally:
        if session is not None:
            session.close()
        end_process(proc)


def _rounds(args: argparse.Namespace, arms: dict[str, Path | None]) -> dict[str, list[dict]]:
    """The rounds, the arms alternating, beside the hog (if any)."""
    hog = None
    if args.hog:
        if shutil.which("stress-ng") is None:
            raise SystemExit("stress-ng not found (apt-get install stress-ng)")
        budget = int(args.rounds * len(arms) * (args.wait_s + 15) + 30)
        hog = subprocess.Popen(["stress-ng", "--cpu", str(args.hog), "--timeout", f"{budget}s"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    results: dict[str, list[dict]] = {a: [] for a in arms}
    try:
        for r in range(args.rounds):
            order = list(arms) if r % 2 == 0 else list(reversed(arms))
            for arm in order:
                res = one_round(arms[arm], f"ev{os.getpid()}x{r}", args.burst, args.slow_ms / 1e3, args.wait_s)
                res["load"] = os.getloadavg()[0]
                results[arm].append(res)
                print(f"round {r} {arm:10s} rejected events {res['got']}/{args.burst}  states {res['states_hz']:.0f}/s"
                      f"  load {res['load']:.1f}", flush=True)
    finally:
        if hog is not None:
            hog.terminate()
            hog.wait()
    return results


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--burst", type=int, default=500)
    ap.add_argument("--slow-ms", type=float, default=50.0)
    ap.add_argument("--wait-s", type=float, default=10.0)
    ap.add_argument("--hog", type=int, default=0, help="stress-ng --cpu N meanwhile (0: none)")
    ap.add_argument("--before", help="git revision whose stage runs as a second arm")
    args = ap.parse_args()
    with contextlib.ExitStack() as stack:
        arms: dict[str, Path | None] = {"this": None}
        if args.before:
            arms[args.before] = stack.enter_context(revision_tree(args.before, prefix="nanoalign-events-before-"))
        results = _rounds(args, arms)
    print()
    print("| arm | rounds | events lost per round (median, range) | lost in all | states/s received (median) | load |")
    print("| --- | --- | --- | --- | --- | --- |")
    for arm, rs in results.items():
        lost = [args.burst - x["got"] for x in rs]
        loads = [x["load"] for x in rs]
        print(f"| {arm} | {len(rs)} | {statistics.median(lost):g} ({min(lost)}–{max(lost)}) | {sum(lost)} of "
              f"{args.burst * len(rs)} | {statistics.median(x['states_hz'] for x in rs):.0f} | "
              f"{min(loads):.1f}–{max(loads):.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
