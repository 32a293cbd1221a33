"""CPU per daemon, from /proc, per thread: idle (no procedure) and aligning continuously.

Each run starts a fresh stage process and daemon (separate OS processes on loopback, a unique
station name, free ports), waits until the daemon is idle with a first frame, then reads the
daemon's threads' utime + stime from /proc/<pid>/task/*/stat over ``--idle-seconds`` of idle
and over ``--align-seconds`` of alignments to random targets (±0.5 µm starts) one after another.
The figures are fractions of one core; the loop is the process' main thread ("loop"), Python's
other threads show as "python" (the recorder, Zenoh's callback threads), Zenoh's own threads by
their names. CPU per alignment = CPU over the aligning interval / alignments in it.

Arms (``--arms``), in alternation, ``--runs`` times each; medians reported, load average beside:

- ``defaults``: the code's defaults (= configs/daemon.toml);
- ``plain`` (``bench/daemon-plain.toml``): vision on every frame with the full search, the status
  at every tick, no early wake-up: the work the daemon did before, the baseline of the same run;
- ``nowake`` (``bench/daemon-nowake.toml``): the defaults without the early wake-up on a frame's
  arrival;
- ``before`` (with ``--before REV``): the daemon of an earlier revision (a git worktree of REV made
  for the run, removed after) at its defaults, beside the same stage process: the same work by the
  code before a change, in the same run.

    python bench/cpu.py --runs 3 --idle-seconds 30 --align-seconds 30 [--record] [--before REV --arms defaults,before]
        [--together]

In alternation, an arm that runs while the machine's load rises or falls gets a CPU figure moved
by it (this VM charges the same work up to 1.5× the CPU time at a load of 1 as at 12), so a
difference of a few tenths of a percent between arms is not the code's. ``--together`` runs the
arms at the same time instead: each daemon sees the same load.
"""

from __future__ import annotations

import argparse
import collections
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from daemon import paper  # noqa: E402
from daemon.control import identify_characteristic_matrix  # noqa: E402
from daemon.io.calibration import save_characteristic_matrix  # noqa: E402
from daemon.io.config import ZenohConfig  # noqa: E402
from daemon.io.ctl import DaemonClient  # noqa: E402
from daemon.io.processes import end_process, spawn_daemon, spawn_stage  # noqa: E402
from daemon.io.zenoh_session import free_port, open_session  # noqa: E402
from revision import revision_tree  # noqa: E402

A = np.asarray(paper.TABLE4_CASE_I)
CENTRE = np.array([383.5, 246.5])
TCK = os.sysconf("SC_CLK_TCK")
BENCH = Path(__file__).resolve().parent
ARMS = {"defaults": None, "plain": BENCH / "daemon-plain.toml", "nowake": BENCH / "daemon-nowake.toml"}


def threads(pid: int) -> dict[tuple[str, int], float]:
    """(name, tid) -> utime + stime (s) of every thread of ``pid``."""
    out = {}
    for t in Path(f"/proc/{pid}/task").iterdir():
        try:
            s = (t / "stat").read_text()
        except OSError:
            continue
        comm = s[s.index("(") + 1:s.rindex(")")]
        f = s.rsplit(")", 1)[1].split()
        out[("loop" if int(t.name) == pid else comm, int(t.name))] = (int(f[11]) + int(f[12])) / TCK
    return out


def per_thread(a: dict, b: dict, wall_s: float) -> dict[str, float]:
    agg: collections.Counter[str] = collections.Counter()
    for k, v in b.items():
        agg[k[0]] += v - a.get(k, 0.0)
    return {k: v / wall_s for k, v in agg.items()}


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def run(arm: str, idle_s: float, align_s: float, record: bool, seed: int, station: str,
        before_tree: Path | None = None, barrier: threading.Barrier | None = None) -> dict:
    work = Path(tempfile.mkdtemp(prefix=f"nanoalign-cpu-{arm}-"))
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])
    save_characteristic_matrix(work / "nanoalign-matrix.json", identify_characteristic_matrix(moves, moves @ A.T))
    (work / "daemon.toml").write_text(ARMS[arm].read_text() if ARMS.get(arm) else "")
    sp, dp = free_port(), free_port()
    stage = spawn_stage(None, sp, station=station, seed=seed)
    env = {"PYTHONPATH": str(before_tree)} if arm == "before" else None
    daemon = spawn_daemon(work / "daemon.toml", sp, dp, station=station, cwd=work,
                          record=work / "run.rrd" if record else None, env=env)
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{dp}",)))
    ctl = DaemonClient(session, station)
    out: dict = {"arm": arm, "load_start": load()}
    try:
        ctl.wait_mode(("idle",), 60.0)
        ctl.wait_status(lambda s: s["target_px"] is not None and s["tick"] > 100, 30.0, "a first frame")
        if barrier is not None:
            barrier.wait(120.0)  # the arms' idle intervals begin together
        if idle_s > 0:
            a, t0 = threads(daemon.pid), time.monotonic()
            ctl.wait_status(lambda s, end=t0 + idle_s: time.monotonic() >= end, idle_s + 30, "idle time")
            out["idle"] = per_thread(a, threads(daemon.pid), time.monotonic() - t0)
        if barrier is not None:
            barrier.wait(120.0)  # and their aligning intervals
        if align_s > 0:
            rng = np.random.default_rng(seed)
            n, walls = 0, []
            a, t0 = threads(daemon.pid), time.monotonic()
            while time.monotonic() - t0 < align_s:
                target = CENTRE + A @ rng.uniform(-0.5, 0.5, 2)
                req = ctl.request("align", {"target_px": [float(target[0]), float(target[1])]})
                q = time.perf_counter()
                st = ctl.wait_result(req["request"], 60.0)
                walls.append(time.perf_counter() - q)
                n += 1
                if st["mode"] == "fault":
                    ctl.request("reset")
                    ctl.wait_mode(("idle",), 10.0, after_tick=st["tick"])
            wall = time.monotonic() - t0
            out["aligning"] = per_thread(a, threads(daemon.pid), wall)
            out["alignments"], out["wall_median_s"] = n, statistics.median(walls)
            out["cpu_ms_per_alignment"] = 1e3 * sum(out["aligning"].values()) * wall / n
        out["load_end"] = load()
    finally:
        ctl.close()
        session.close()
        end_process(daemon)
        end_process(stage)
    return out


def _top(d: dict[str, float]) -> str:
    return ", ".join(f"{k} {100 * v:.2f}" for k, v in sorted(d.items(), key=lambda kv: -kv[1])[:5])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--idle-seconds", type=float, default=30.0)
    ap.add_argument("--align-seconds", type=float, default=30.0)
    ap.add_argument("--record", action="store_true", help="the daemon records (Rerun) meanwhile")
    ap.add_argument("--arms", default="defaults,plain")
    ap.add_argument("--station", default="cpu-bench", help="station name prefix (unique per run)")
    ap.add_argument("--before", help="git revision whose daemon is the arm 'before'")
    ap.add_argument("--together", action="store_true",
                    help="run the arms at the same time (each its own stage and daemon), their idle and "
                         "aligning intervals together: the same load for every arm, at the price of their "
                         "sharing the CPUs")
    args = ap.parse_args()
    if "before" not in args.arms.split(","):
        return _runs(args, None)
    if not args.before:
        ap.error("the arm 'before' needs --before REV")
    with revision_tree(args.before, prefix="nanoalign-cpu-before-") as before_tree:
        return _runs(args, before_tree)


def _runs(args: argparse.Namespace, before_tree: Path | None) -> int:
    print(f"# CPU per daemon: {args.runs} runs per arm, idle {args.idle_seconds:.0f} s, aligning "
          f"{args.align_seconds:.0f} s, recording {'on' if args.record else 'off'}; {os.cpu_count()} CPUs")
    results: dict[str, list[dict]] = collections.defaultdict(list)
    arms = args.arms.split(",")
    for i in range(args.runs):
        if args.together:
            outs: dict[str, dict] = {}
            barrier = threading.Barrier(len(arms))

            def one(arm: str, i: int = i) -> None:
                outs[arm] = run(arm, args.idle_seconds, args.align_seconds, args.record, i + 1,
                                f"{args.station}-{arm}-{i}", before_tree, barrier)

            threads_ = [threading.Thread(target=one, args=(arm,)) for arm in arms]
            for t in threads_:
                t.start()
            for t in threads_:
                t.join()
            done = [(arm, outs[arm]) for arm in arms]
        else:
            done = [(arm, run(arm, args.idle_seconds, args.align_seconds, args.record, i + 1,
                              f"{args.station}-{arm}-{i}", before_tree)) for arm in arms]
        for arm, o in done:
            results[arm].append(o)
            line = f"run {i + 1} {arm:9} load {o['load_start']} -> {o['load_end']}"
            if "idle" in o:
                line += f" | idle {100 * sum(o['idle'].values()):.2f} % ({_top(o['idle'])})"
            if "aligning" in o:
                line += (f" | aligning {100 * sum(o['aligning'].values()):.2f} % ({_top(o['aligning'])}), "
                         f"{o['alignments']} alignments, {o['cpu_ms_per_alignment']:.0f} ms CPU each, "
                         f"wall median {o['wall_median_s']:.3f} s")
            print(line, flush=True)
    print("\n| arm | idle CPU (median) | aligning CPU (median) | CPU per alignment | wall per alignment | runs |")
    print("| --- | --- | --- | --- | --- | --- |")
    for arm, rs in results.items():
        med = statistics.median
        idle = f"{100 * med(sum(r['idle'].values()) for r in rs):.2f} %" if "idle" in rs[0] else "-"
        al = f"{100 * med(sum(r['aligning'].values()) for r in rs):.2f} %" if "aligning" in rs[0] else "-"
        per = f"{med(r['cpu_ms_per_alignment'] for r in rs):.0f} ms" if "aligning" in rs[0] else "-"
        wall = f"{med(r['wall_median_s'] for r in rs):.3f} s" if "aligning" in rs[0] else "-"
        print(f"| {arm} | {idle} | {al} | {per} | {wall} | {len(rs)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
