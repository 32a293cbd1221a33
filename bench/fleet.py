"""Benchmark of a fleet on one machine: how many stations one router carries before the loops
miss deadlines, and what the router costs a request, as ratios in one run.

1. Stations per router: a `nanoalign router` process and N stations, each a stage process and a
   daemon process in client mode (the production layout), for N = 1, 2, 3, ...; every station
   aligns once during a measurement window of S seconds, then idles. A station's loop *misses
   deadlines* when more than `--miss-fraction` (5 %) of its ticks in the window overran (woke a whole period late) or
   its alignment did not finish in the window; the answer is the largest N where no station does.
   (Not zero overruns: on a shared 2-core machine a lone station overruns a tick now and then;
   the load average is printed with the figures.)
2. Round trip of a request (`api/status`, answered by the daemon's query handler): a console
   straight to the daemon (peer to peer, the default single-station layout) vs through the router
   (client mode), two stations up at the same time, the requests alternating between them so
   both see the same load: p50/p99 and their ratio.

    python bench/fleet.py [--max-stations 8] [--seconds 8] [--queries 300] [--miss-fraction 0.05]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon import paper  # noqa: E402
from daemon.control import identify_characteristic_matrix  # noqa: E402
from daemon.io.calibration import save_characteristic_matrix  # noqa: E402
from daemon.io.config import ZenohConfig  # noqa: E402
from daemon.io.fleet import Fleet  # noqa: E402
from daemon.io.processes import OutputDrain, end_process, spawn_daemon, spawn_stage, wait_listening  # noqa: E402
from daemon.io.zenoh_session import free_port, open_session  # noqa: E402

A = np.asarray(paper.TABLE4_CASE_I)
PERIOD_MS = paper.PULSE_PERIOD_S * 1e3
#: a loop "misses deadlines" when more than this fraction of its ticks in the window overran
#: (woke a whole period late), or its alignment did not finish in the window
MISS_FRACTION = 0.05


def spawn(args: list[str], cwd: Path | None = None) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "daemon.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=cwd)
    proc.output = OutputDrain(proc.stdout)  # type: ignore[attr-defined]
    return proc


def write_matrix(path: Path, station: str) -> None:
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0], [5.0, 5.0]])
    save_characteristic_matrix(path, identify_characteristic_matrix(moves, moves @ A.T), {"station": station})


def station(work: Path, name: str, endpoint: str, seed: int) -> list[subprocess.Popen]:
    d = work / name
    d.mkdir(parents=True, exist_ok=True)
    zen = f'[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n'
    (d / "stage.toml").write_text(f'station = "{name}"\nseed = {seed}\n' + zen)
    (d / "daemon.toml").write_text(f'station = "{name}"\n' + zen + "listen = []\n")
    write_matrix(d / "nanoalign-matrix.json", name)
    return [spawn(["stage", "--config", str(d / "stage.toml")]), spawn(["daemon", "--config", str(d / "daemon.toml")], cwd=d)]


def router(port: int) -> subprocess.Popen:
    r = spawn(["router", "--listen", f"tcp/127.0.0.1:{port}"])
    wait_listening(r, 30.0)
    return r


def rtt_pair(a, b, queries: int) -> tuple[list[float], list[float]]:
    """Round trips (ms) of ``api/status`` requests to clients ``a`` and ``b``, alternating (so
    both see the same machine load), after a few warm-up ones."""
    for _ in range(10):
        a.request("status", timeout_s=5.0)
        b.request("status", timeout_s=5.0)
    out: tuple[list[float], list[float]] = ([], [])
    for _ in range(queries):
        for client, times in ((a, out[0]), (b, out[1])):
            t = time.perf_counter()
            client.request("status", timeout_s=5.0)
            times.append((time.perf_counter() - t) * 1e3)
    return out


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def scale_level(n: int, seconds: float, queries: int, work: Path, miss_fraction: float = MISS_FRACTION) -> dict:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs = [router(port)]
    names = [f"f{i + 1}" for i in range(n)]
    session = None
    try:
        for i, name in enumerate(names):
            procs += station(work / f"n{n}", name, ep, seed=i)
        session = open_session(ZenohConfig(mode="client", listen=(), connect=(ep,)))
        fleet = Fleet(session)
        fleet.wait(lambda vs: sorted(v.name for v in vs if v.mode == "idle" and v.stage_alive) == names,
                   60.0 + 10.0 * n, f"{n} idle stations")
        # settle: the other stations' start-up (imports, first frames) is over
        time.sleep(2.0)
        before = {v.name: v.status for v in fleet.refresh()}
        cpu0 = [cpu_s(p.pid) for p in procs]
        t0 = time.monotonic()
        reqs = {name: fleet.request(name, "align", {"target_px": [401.25, 238.5]}) for name in names}
        time.sleep(max(0.0, seconds - (time.monotonic() - t0)))  # the measurement window
        after = {v.name: v.status for v in fleet.refresh()}
        wall = time.monotonic() - t0
        cores = [(cpu_s(p.pid) - c) / wall for p, c in zip(procs, cpu0)]  # procs: router, then stage, daemon, ...
        rows = []
        for name in names:
            b, a = before[name], after[name]
            lr = a.get("last_result") or {}
            rows.append({"station": name, "overruns": a["overruns"] - b["overruns"], "ticks": a["tick"] - b["tick"],
                         "p99_ms": (a.get("lateness_ms") or {}).get("p99", float("nan")),
                         "p50_ms": (a.get("lateness_ms") or {}).get("p50", float("nan")),
                         "aligned": lr.get("request") == reqs[name]["request"] and bool(lr.get("success"))})
        fleet.close()
        return {"n": n, "rows": rows, "router_cores": cores[0], "station_cores": sum(cores[1:]) / n,
                "misses": any(r["overruns"] > miss_fraction * max(r["ticks"], 1) or not r["aligned"] for r in rows)}
    finally:
        if session is not None:
            session.close()
        for p in reversed(procs):
            end_process(p)


def round_trips(queries: int, work: Path) -> tuple[list[float], list[float]]:
    """(peer to peer, through the router) round trips, both stations up at the same time."""
    from daemon.io.ctl import DaemonClient

    d = work / "p2p"
    d.mkdir(parents=True, exist_ok=True)
    write_matrix(d / "nanoalign-matrix.json", "sim1")
    sp, dp, rp = free_port(), free_port(), free_port()
    ep = f"tcp/127.0.0.1:{rp}"
    procs = [spawn_stage(None, sp), spawn_daemon(None, sp, dp, cwd=d), router(rp)]
    procs += station(work / "rtt", "r1", ep, seed=1)
    peer = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{dp}",)))
    client = open_session(ZenohConfig(mode="client", listen=(), connect=(ep,)))
    direct, routed = DaemonClient(peer, "sim1"), DaemonClient(client, "r1")
    try:
        direct.wait_mode(("idle",), timeout_s=60.0)
        routed.wait_mode(("idle",), timeout_s=60.0)
        return rtt_pair(direct, routed, queries)
    finally:
        direct.close()
        routed.close()
        peer.close()
        client.close()
        for p in reversed(procs):
            end_process(p)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-stations", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=6.0, help="measurement window per level")
    ap.add_argument("--queries", type=int, default=300, help="api/status round trips per layout")
    ap.add_argument("--miss-fraction", type=float, default=MISS_FRACTION,
                    help="overrun fraction of a station's ticks that counts as missing deadlines")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; period {PERIOD_MS:g} ms; "
          f"window {args.seconds:g} s per level")
    work = Path(tempfile.mkdtemp(prefix="nanoalign-bench-fleet-"))
    levels, capacity = [], 0
    t_start = time.monotonic()
    for n in range(1, args.max_stations + 1):
        lv = scale_level(n, args.seconds, args.queries, work, args.miss_fraction)
        levels.append(lv)
        worst = max(lv["rows"], key=lambda r: (r["overruns"], r["p99_ms"]))
        print(f"  {n} station(s): overruns in window max {worst['overruns']} of {worst['ticks']} ticks, lateness p99 max "
              f"{max(r['p99_ms'] for r in lv['rows']):.2f} ms, p50 max {max(r['p50_ms'] for r in lv['rows']):.2f} ms, "
              f"aligned {sum(r['aligned'] for r in lv['rows'])}/{n}; CPU per station {lv['station_cores']:.2f} cores, "
              f"router {lv['router_cores']:.3f} cores" + ("  <- misses deadlines" if lv["misses"] else ""),
              flush=True)
        if lv["misses"]:
            break
        capacity = n
    p2p, via_router = round_trips(args.queries, work)
    per_station = statistics.median(lv["station_cores"] for lv in levels)
    router_per_station = statistics.median(lv["router_cores"] / lv["n"] for lv in levels)
    print(f"CPU: a station (stage + daemon processes) {per_station:.2f} cores, the router {router_per_station:.4f} "
          f"cores per station: {os.cpu_count()} idle cores would carry ~{os.cpu_count() / per_station:.1f} stations; "
          f"one router core ~{1 / router_per_station:.0f} stations")
    print(f"stations per router before the loop misses deadlines: {capacity}"
          + (f" (at {capacity + 1} it does)" if levels[-1]["misses"] else f" (no miss up to {capacity}; try more)"))
    print(f"api/status round trip: peer to peer p50 {pct(p2p, 50):.3f} ms p99 {pct(p2p, 99):.3f} ms; through the "
          f"router p50 {pct(via_router, 50):.3f} ms p99 {pct(via_router, 99):.3f} ms; ratio router/p2p "
          f"p50 {pct(via_router, 50) / pct(p2p, 50):.2f}x, p99 {pct(via_router, 99) / pct(p2p, 99):.2f}x")
    print(f"bench time {time.monotonic() - t_start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({"capacity": capacity, "levels": levels, "p2p_rtt_ms": p2p,
                                                "router_rtt_ms": via_router}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
