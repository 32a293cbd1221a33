"""Deadlines under load: the daemon aligning continuously (vision, Kalman, recording on) beside a
competing CPU hog, with and without real-time scheduling, and its CPU use from /proc.

    .venv/bin/python bench/deadlines.py --seconds 600 --hog 2            # the 10-minute run, both arms
    .venv/bin/python bench/deadlines.py --seconds 120 --hog 2 --arms fifo,other
    .venv/bin/python bench/deadlines.py --idle-seconds 60 --seconds 0    # idle CPU only

Each arm starts a fresh stage process and daemon (separate OS processes on loopback), starts
``stress-ng --cpu N --timeout T`` (normal priority, bounded in time) when ``--hog N``, asks for
alignments to random targets one after another (starts within ±0.5 µm) for ``--seconds``, and
reads from the daemon's status: overruns (exact, since start), lateness max since start (exact),
lateness p99 per minute (the status' window is the last 2000 ticks; the per-minute figures are
sampled every 60 s and the run's worst and median are reported) and the phase budget. CPU: the
daemon's utime + stime from /proc/<pid>/stat over the aligning run, and over ``--idle-seconds``
of idle before it (no procedure; the idle vision rate applies). Arms:

- ``other``: normal scheduling (the daemon's default);
- ``fifo``: ``[realtime] policy = "fifo"``, priority 50 (needs root or CAP_SYS_NICE / LimitRTPRIO).

Both arms use the shipped real-time settings otherwise (gc in the slack, idle vision 5 Hz, ROI
tracking). ``uptime``'s load average is printed next to each arm.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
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
from daemon.errors import NanoalignError  # noqa: E402
from daemon.io.calibration import save_characteristic_matrix  # noqa: E402
from daemon.io.config import ZenohConfig  # noqa: E402
from daemon.io.ctl import DaemonClient  # noqa: E402
from daemon.io.processes import end_process, spawn_daemon, spawn_stage  # noqa: E402
from daemon.io.zenoh_session import free_port, open_session  # noqa: E402

A = np.asarray(paper.TABLE4_CASE_I)
CENTRE = np.array([383.5, 246.5])
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """utime + stime of ``pid`` (all its threads), s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15 of stat(5)


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def _matrix():
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])
    return identify_characteristic_matrix(moves, moves @ A.T)


LESS_WORK = "idle_vision_hz = 5.0\nroi_tracking = true\n"
PLAIN = "idle_vision_hz = 0.0\nroi_tracking = false\n"  # the former defaults: vision on every frame, full search


def daemon_toml(policy: str, extra: str, top: str = "", less_work: bool = True) -> str:
    return (f'{top}\n[realtime]\npolicy = "{policy}"\npriority = 50\ngc_in_slack = true\n'
            f'{LESS_WORK if less_work else PLAIN}{extra}\n')


def run_arm(policy: str, seconds: float, idle_s: float, hog: int, record: bool, seed: int, extra: str,
            top: str = "", less_work: bool = True, stage_priority: int = 0, keep: bool = False) -> dict:
    work = Path(tempfile.mkdtemp(prefix=f"nanoalign-deadlines-{policy}-"))
    save_characteristic_matrix(work / "nanoalign-matrix.json", _matrix())
    (work / "daemon.toml").write_text(daemon_toml(policy, extra, top, less_work))
    sp, dp = free_port(), free_port()
    stage = spawn_stage(None, sp, seed=seed)
    if stage_priority:
        # the stage process stands in for hardware, which a CPU hog does not slow down
        subprocess.run(["chrt", "-a", "-f", "-p", str(stage_priority), str(stage.pid)], check=False,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    daemon = spawn_daemon(work / "daemon.toml", sp, dp, cwd=work, record=work / "run.rrd" if record else None)
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{dp}",)))
    ctl = DaemonClient(session, "sim1")
    hog_proc = None
    out: dict = {"policy": policy, "alignments": 0, "ok": 0, "faults": 0, "s": [], "p99_per_min": [], "max_per_min": [],
                 "load_start": load()}
    rng = np.random.default_rng(seed)
    try:
        st = ctl.wait_mode(("idle",), 60.0)
        st = ctl.wait_status(lambda s: s["target_px"] is not None and s["tick"] > 100, 30.0, "a first frame")
        if idle_s > 0:
            c0, t0 = cpu_s(daemon.pid), time.monotonic()
            ctl.wait_status(lambda s, end=t0 + idle_s: time.monotonic() >= end, idle_s + 30, "idle time")
            out["cpu_idle"] = (cpu_s(daemon.pid) - c0) / (time.monotonic() - t0)
        if seconds <= 0:
            return out
        probe = subprocess.Popen([sys.executable, str(Path(__file__).with_name("wakeup.py")), "--seconds",
                                  str(seconds), "--fifo", "49" if policy != "other" else "0"],
                                 stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        if hog:
            hog_proc = subprocess.Popen(["stress-ng", "--cpu", str(hog), "--timeout", f"{int(seconds) + 5}s", "--quiet"],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        st = ctl.status
        ov0, tick0 = st["overruns"], st["tick"]
        c0, t0 = cpu_s(daemon.pid), time.monotonic()
        next_sample = t0 + 60.0
        while time.monotonic() - t0 < seconds:
            target = CENTRE + A @ rng.uniform(-0.5, 0.5, 2)
            try:
                req = ctl.request("align", {"target_px": [float(target[0]), float(target[1])]})
            except NanoalignError:
                continue
            a = time.perf_counter()
            st = ctl.wait_result(req["request"], 60.0)
            out["s"].append(time.perf_counter() - a)
            out["alignments"] += 1
            out["ok"] += bool(st["last_result"].get("success"))
            if st["mode"] == "fault":
                out["faults"] += 1
                why = st.get("fault", "")
                out.setdefault("fault_reasons", {})
                key = why.split(":")[0][:60]
                out["fault_reasons"][key] = out["fault_reasons"].get(key, 0) + 1
                ctl.request("reset")
                st = ctl.wait_mode(("idle",), 10.0, after_tick=st["tick"])
            if time.monotonic() >= next_sample:
                out["p99_per_min"].append(st["phases_ms"]["lateness"]["p99"])
                out["max_per_min"].append(st["phases_ms"]["lateness"]["max"])
                next_sample += 60.0
        st = ctl.status
        wall = time.monotonic() - t0
        out["cpu_aligning"] = (cpu_s(daemon.pid) - c0) / wall
        out["wall_s"] = wall
        out["ticks"] = st["tick"] - tick0
        out["overruns"] = st["overruns"] - ov0
        out["phases"] = st["phases_ms"]
        if not out["p99_per_min"] or wall % 60 > 20:
            out["p99_per_min"].append(st["phases_ms"]["lateness"]["p99"])
            out["max_per_min"].append(st["phases_ms"]["lateness"]["max"])
        out["load_end"] = load()
        out["probe"] = json.loads(probe.communicate(timeout=seconds + 60)[0])
    finally:
        if hog_proc is not None:
            hog_proc.terminate()
            hog_proc.wait(10)
        ctl.close()
        session.close()
        end_process(daemon)
        end_process(stage)
        said = daemon.output.text().splitlines() if getattr(daemon, "output", None) else []
        out["daemon_says"] = [ln for ln in said if any(w in ln for w in ("SCHED", "garbage", "not permitted", "nice", "OpenCV",
                                                                         "CPU", "mlockall", "memory"))]
        if keep:
            out["kept"] = str(work)  # the recording (run.rrd) and the configs, for a look afterwards
        else:
            shutil.rmtree(work, ignore_errors=True)
    return out


def _print(o: dict) -> None:
    print(f"\n## arm {o['policy']}{' (vision every frame, full search)' if o.get('plain') else ''}  (load average at start {o['load_start']}, at end {o.get('load_end', '-')})")
    if "cpu_idle" in o:
        print(f"  idle CPU: {100 * o['cpu_idle']:.1f} % of a core")
    if "wall_s" not in o:
        return
    ph = o["phases"]
    lat = ph["lateness"]
    print(f"  {o['wall_s']:.0f} s aligning, {o['ticks']} ticks, {o['alignments']} alignments "
          f"({o['ok']} succeeded, {o['faults']} faults), wall per alignment median {statistics.median(o['s']):.2f} s")
    print(f"  overruns {o['overruns']}; lateness max since start {lat['max_ever']:.3f} ms (over "
          f"{lat['budget']} ms: {lat['over']} ticks); p99 per minute: median "
          f"{statistics.median(o['p99_per_min']):.3f}, worst {max(o['p99_per_min']):.3f} ms "
          f"({', '.join(f'{x:.2f}' for x in o['p99_per_min'])}); max per minute "
          f"({', '.join(f'{x:.2f}' for x in o['max_per_min'])})")
    if o.get("fault_reasons"):
        print(f"  faults: {o['fault_reasons']}")
    print(f"  CPU aligning (recording {'on' if o.get('record') else 'off'}): {100 * o['cpu_aligning']:.1f} % of a core")
    print("  | phase | p50 ms | p99 ms | max (last min) | max since start | budget | over budget |")
    print("  | --- | --- | --- | --- | --- | --- | --- |")
    for k in ("read", "sense", "decide", "act", "record", "lateness"):
        p = ph[k]
        print(f"  | {k} | {p['p50']:.3f} | {p['p99']:.3f} | {p['max']:.3f} | {p['max_ever']:.3f} | {p['budget']} | {p['over']} |")
    g = ph.get("gc", {})
    if g:
        print(f"  gc in the slack: {g}")
    if "probe" in o:
        p = o["probe"]
        print(f"  baseline, same time: a bare sleeper (bench/wakeup.py, {'SCHED_FIFO 49' if p['fifo'] else 'normal'}): "
              f"lateness p50 {p['p50_ms']:.3f}, p99 {p['p99_ms']:.3f}, max {p['max_ms']:.3f} ms, "
              f"over 0.5 ms {p['over_0_5_ms']} of {p['ticks']}, overruns {p['overruns']}")
    for line in o.get("daemon_says", []):
        print(f"  daemon: {line}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=120.0, help="aligning time per arm (600 = the 10-minute run)")
    ap.add_argument("--idle-seconds", type=float, default=30.0, help="idle time per arm for the idle CPU figure")
    ap.add_argument("--hog", type=int, default=2, help="stress-ng --cpu N meanwhile (0 = none)")
    ap.add_argument("--arms", default="other,fifo")
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--stage-priority", type=int, default=0,
                    help="run the simulated stage process at SCHED_FIFO this priority (it stands in for hardware)")
    ap.add_argument("--vision-every-frame", action="store_true",
                    help="the former defaults: idle vision on every frame, no ROI tracking (the baseline)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--extra-toml", default="", help="more [realtime] lines, e.g. 'others_priority = 10'")
    ap.add_argument("--top-toml", default="", help="top-level daemon TOML, e.g. 'switch_interval_s = 0.001'")
    ap.add_argument("--keep", action="store_true", help="leave each arm's working directory (its recording run.rrd)")
    args = ap.parse_args()
    if args.hog and shutil.which("stress-ng") is None:
        print("stress-ng not found (Debian package stress-ng)", file=sys.stderr)
        return 2
    print(f"# deadlines: {args.seconds:.0f} s aligning per arm, hog stress-ng --cpu {args.hog}, recording "
          f"{'off' if args.no_record else 'on'}; {os.cpu_count()} CPUs; Python {sys.version.split()[0]}")
    for policy in args.arms.split(","):
        o = run_arm(policy, args.seconds, args.idle_seconds, args.hog, not args.no_record, args.seed, args.extra_toml,
                   args.top_toml, not args.vision_every_frame, args.stage_priority, args.keep)
        o["record"] = not args.no_record
        o["plain"] = args.vision_every_frame
        _print(o)
        if "kept" in o:
            print(f"  kept: {o['kept']}")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
