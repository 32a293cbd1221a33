"""A fleet on 127.0.0.1: a router (a real `nanoalign router` process), four stations — two as
real processes (stage + daemon each, in client mode), two in this process on their own client
sessions — and a console listing them through the router."""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from daemon import paper
from daemon.cli import main
from daemon.control import identify_characteristic_matrix
from daemon.io.calibration import save_characteristic_matrix
from daemon.io.config import ZenohConfig
from daemon.io.fleet import Fleet, LocalStation
from daemon.io.processes import OutputDrain, end_process, wait_listening
from daemon.io.zenoh_session import free_port, open_session

pytestmark = pytest.mark.system
A = np.asarray(paper.TABLE4_CASE_I)
TARGET = [401.25, 238.5]


def spawn(args: list[str], cwd: Path | None = None) -> subprocess.Popen:
    env = {**os.environ, "STATE_DIRECTORY": str(cwd)} if cwd is not None else None  # calibration in cwd
    proc = subprocess.Popen([sys.executable, "-m", "daemon.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=cwd, env=env)
    proc.output = OutputDrain(proc.stdout)  # type: ignore[attr-defined]
    return proc


def write_matrix(path: Path, station: str) -> None:
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0], [5.0, 5.0]])
    save_characteristic_matrix(path, identify_characteristic_matrix(moves, moves @ A.T), {"station": station})


def client_session(endpoint: str):
    return open_session(ZenohConfig(mode="client", listen=(), connect=(endpoint,)))


def spawn_station(work: Path, name: str, endpoint: str, seed: int) -> tuple[subprocess.Popen, subprocess.Popen]:
    """A station as two OS processes, each a client of the router."""
    d = work / name
    d.mkdir()
    zen = f'[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n'
    (d / "stage.toml").write_text(f'station = "{name}"\nseed = {seed}\n' + zen)
    (d / "daemon.toml").write_text(f'station = "{name}"\n' + zen + "listen = []\n")
    write_matrix(d / "nanoalign-matrix.json", name)
    stage = spawn(["stage", "--config", str(d / "stage.toml")])
    daemon = spawn(["daemon", "--config", str(d / "daemon.toml")], cwd=d)
    return stage, daemon


def start_router(port: int) -> subprocess.Popen:
    r = spawn(["router", "--listen", f"tcp/127.0.0.1:{port}"])
    wait_listening(r, 30.0)
    return r


def kill(proc: subprocess.Popen) -> None:
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)


@pytest.fixture()
def fleet_net(tmp_path: Path) -> Iterator[dict]:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs: list[subprocess.Popen] = []
    sessions, local = [], []
    net = {"endpoint": ep, "port": port, "procs": procs}
    try:
        net["router"] = start_router(port)
        procs.append(net["router"])
        for i, name in enumerate(("p1", "p2")):
            stage, daemon = spawn_station(tmp_path, name, ep, seed=i)
            procs += [stage, daemon]
            net[name] = (stage, daemon)
        for i, name in enumerate(("l3", "l4")):
            s = client_session(ep)
            sessions.append(s)
            write_matrix(tmp_path / f"{name}-matrix.json", name)
            local.append(LocalStation(s, name, seed=10 + i, workdir=str(tmp_path)))
        console = client_session(ep)
        sessions.append(console)
        net["fleet"] = Fleet(console)
        yield net
    finally:
        if "fleet" in net:
            net["fleet"].close()
        for st in local:
            st.close()
        for s in sessions:
            s.close()
        for p in reversed(procs):
            end_process(p)


def _all_idle(names):
    return lambda views: (sorted(v.name for v in views if v.mode == "idle" and v.daemon_alive and v.stage_alive)
                          == sorted(names))


def test_four_stations_through_a_router(fleet_net) -> None:
    fleet: Fleet = fleet_net["fleet"]
    names = ["l3", "l4", "p1", "p2"]
    fleet.wait(_all_idle(names), 90.0, "four idle stations")

    # the console's table lists every station with mode, result, stage and lateness
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["fleet", "--connect", fleet_net["endpoint"]]) == 0
    table = out.getvalue().splitlines()
    assert table[0].startswith("station") and "late p50/p99 ms" in table[0]
    rows = {line.split()[0]: line.split() for line in table[1:]}
    assert sorted(rows) == names and all(r[1:4] == ["up", "up", "idle"] for r in rows.values())
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["fleet", "--connect", fleet_net["endpoint"], "--watch", "--seconds", "1.5"]) == 0
    tables = out.getvalue().split("\n\n")
    assert len(tables) >= 2 and all(sum(n in t for n in names) == 4 for t in tables if t.strip())

    # commands reach only their station: align p1 (a process) and l3 (in this process)
    before = {v.name: v.status["counts"] for v in fleet.refresh()}
    r1 = fleet.request("p1", "align", {"target_px": TARGET})
    r3 = fleet.request("l3", "align", {"target_px": TARGET})
    fleet.wait(lambda vs: all(v.last_result.get("request") == r["request"] for v, r in
                              ((next(x for x in vs if x.name == n), r) for n, r in (("p1", r1), ("l3", r3)))),
               90.0, "the two alignments")
    views = {v.name: v for v in fleet.refresh()}
    assert views["p1"].last_result["success"] and views["l3"].last_result["success"]
    for other in ("p2", "l4"):
        assert views[other].last_result == {} and views[other].status["counts"] == before[other]

    # a station killed disappears from the list within a second
    stage, daemon = fleet_net["p2"]
    t0 = time.monotonic()
    kill(daemon)
    kill(stage)
    fleet.wait(lambda vs: "p2" not in [v.name for v in vs], 5.0, "p2 gone")  # the deadline; bench/fleet.py times it
    print(f"p2 gone from the list {(time.monotonic() - t0) * 1e3:.0f} ms after SIGKILL")

    # the router restarts: stations and console reconnect; alignments resume on request
    kill(fleet_net["router"])
    fleet.wait(lambda vs: not vs, 5.0, "the list empty while the router is down")
    fleet_net["procs"].append(start_router(fleet_net["port"]))
    names = ["l3", "l4", "p1"]
    fleet.wait(lambda vs: sorted(v.name for v in vs if v.daemon_alive and v.stage_alive and v.mode in ("idle", "fault"))
               == names, 60.0, "the three stations back")
    for n in names:
        if {v.name: v for v in fleet.refresh()}[n].mode == "fault":
            fleet.request(n, "reset")
    fleet.wait(_all_idle(names), 30.0, "three idle stations")
    reqs = {n: fleet.request(n, "align", {"target_px": [377.0, 250.75]}) for n in ("p1", "l4")}
    fleet.wait(lambda vs: all(v.last_result.get("request") == reqs[v.name]["request"] for v in vs if v.name in reqs),
               90.0, "alignments after the restart")
    views = {v.name: v for v in fleet.refresh()}
    assert all(views[n].last_result["success"] for n in reqs), {n: views[n].last_result for n in reqs}
