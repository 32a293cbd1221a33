"""Soak benchmark of the recording: the real stage and daemon processes on loopback, recording
on, for minutes. Reports the daemon's memory (RSS from /proc/PID/status) over time, the
recording's size per minute and its chunk count.

    python bench/recording_soak.py --minutes 12                 # idle station
    python bench/recording_soak.py --minutes 3 --align          # aligning back and forth all the time
    python bench/recording_soak.py --minutes 3 --no-record      # the same daemon without recording
    python bench/recording_soak.py --minutes 12 --set recording.rotate_minutes=4   # any [recording] key

Growth is measured from the end of the warm-up (``--warmup-min``, default 2 min: the first
files, Zenoh's and Rerun's pools) to the end; a figure per sample goes to ``--csv``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from daemon import paper  # noqa: E402
from daemon.client import Station  # noqa: E402
from daemon.control import identify_characteristic_matrix  # noqa: E402
from daemon.io.calibration import save_characteristic_matrix  # noqa: E402
from daemon.io.processes import end_process, spawn_daemon, spawn_stage  # noqa: E402
from daemon.io.zenoh_session import free_port  # noqa: E402


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for PID {pid}")


def _toml_value(v: str) -> str:
    try:
        float(v)
        return v
    except ValueError:
        return v if v in ("true", "false") else json.dumps(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=12.0)
    ap.add_argument("--warmup-min", type=float, default=2.0)
    ap.add_argument("--sample-s", type=float, default=10.0)
    ap.add_argument("--align", action="store_true", help="align to alternating targets all the time")
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--csv", type=Path, help="write t_s, rss_mb, recording_mb per sample here")
    ap.add_argument("--workdir", type=Path)
    ap.add_argument("--station", default="sim1", help="station name (unique on a shared machine)")
    args = ap.parse_args()

    work = Path(args.workdir or tempfile.mkdtemp(prefix="nanoalign-soak-")).absolute()
    work.mkdir(parents=True, exist_ok=True)
    a = np.asarray(paper.TABLE4_CASE_I)
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0], [5.0, 5.0]])
    save_characteristic_matrix(work / "nanoalign-matrix.json", identify_characteristic_matrix(moves, moves @ a.T),
                               {"station": args.station})
    sections: dict[str, list[str]] = {"recording": []}
    for kv in args.set:
        key, _, value = kv.partition("=")
        section, _, name = key.partition(".")
        if not section or not name:
            raise SystemExit(f"--set {kv!r}: expected SECTION.KEY=VALUE")
        sections.setdefault(section, []).append(f"{name} = {_toml_value(value)}")
    cfg = work / "daemon.toml"
    cfg.write_text("".join(f"[{sec}]\n" + "".join(line + "\n" for line in lines) for sec, lines in sections.items()))
    rrd = None if args.no_record else work / "rec" / "soak.rrd"
    sp, dp = free_port(), free_port()
    stage = spawn_stage(None, sp, station=args.station, seed=1)
    daemon = spawn_daemon(cfg, sp, dp, station=args.station, record=rrd, cwd=work)
    print(f"daemon PID {daemon.pid}, stage PID {stage.pid}", flush=True)
    station = Station.connect(args.station, f"tcp/127.0.0.1:{dp}")
    stop = threading.Event()
    aligns = {"n": 0, "ok": 0}
    samples: list[tuple[float, float, float]] = []
    try:
        station.wait_status(lambda s: s.mode == "idle" and s.target_px is not None, 60.0)

        def aligner() -> None:
            from daemon.errors import NanoalignError

            targets = [(393.5, 240.0), (373.5, 252.0)]
            while not stop.is_set():
                try:
                    r = station.align(targets[aligns["n"] % 2], wait=120.0)
                    aligns["n"] += 1
                    aligns["ok"] += bool(r.success)
                except NanoalignError as exc:  # a fault on a loaded machine: say so, reset, go on
                    aligns["faults"] = aligns.get("faults", 0) + 1
                    print(f"  ({exc}; reset)", flush=True)
                    station.reset()
                    station.wait_status(lambda s: s.mode == "idle", 30.0)

        if args.align:
            threading.Thread(target=aligner, daemon=True).start()
        t0 = time.monotonic()
        end = t0 + args.minutes * 60.0
        while time.monotonic() < end:
            t = time.monotonic() - t0
            size = sum(p.stat().st_size for p in (work / "rec").glob("*.rrd")) / 1e6 if rrd else 0.0
            samples.append((t, rss_mb(daemon.pid), size))
            print(f"  t {t:6.0f} s  RSS {samples[-1][1]:7.1f} MB  recording {size:7.2f} MB", flush=True)
            stop.wait(args.sample_s)
    finally:
        stop.set()
        station.close()
        for p in (daemon, stage):
            end_process(p, timeout_s=30.0)

    dur_min = samples[-1][0] / 60.0
    warm = [s for s in samples if s[0] >= args.warmup_min * 60.0]
    first, last = warm[0], warm[-1]
    growth = (last[1] - first[1]) / first[1] * 100.0
    print(f"\nworkdir {work}; {'aligning' if args.align else 'idle'}, recording "
          f"{'off' if args.no_record else 'on'}, {dur_min:.1f} min"
          + (f", {aligns['n']} alignments ({aligns['ok']} within tolerance, {aligns.get('faults', 0)} faults)"
             if args.align else ""))
    print(f"daemon RSS: {samples[0][1]:.1f} MB at start, {first[1]:.1f} MB after the {args.warmup_min:g} min "
          f"warm-up, {last[1]:.1f} MB at the end, max {max(s[1] for s in samples):.1f} MB: "
          f"{growth:+.1f} % over {(last[0] - first[0]) / 60:.1f} min "
          f"({(last[1] - first[1]) / max(1e-9, (last[0] - first[0]) / 60):+.2f} MB/min)")
    if rrd is not None:
        files = sorted((work / "rec").glob("*.rrd"))
        total = sum(p.stat().st_size for p in files) / 1e6
        chunks = 0
        try:
            from rerun.chunk import RrdReader

            chunks = sum(1 for p in files for _ in RrdReader(p).stream())
        except Exception as exc:  # noqa: BLE001 - a report, not a test
            print(f"(chunk count unavailable: {exc})")
        rate = [(b[2] - a_[2]) / ((b[0] - a_[0]) / 60.0) for a_, b in zip(warm, warm[1:]) if b[2] >= a_[2]]
        print(f"recording: {len(files)} file(s), {total:.2f} MB = {total / dur_min:.2f} MB/min "
              f"(median per-sample rate {statistics.median(rate) if rate else float('nan'):.2f} MB/min), "
              f"{chunks} chunks = {chunks / dur_min:.0f} per minute")
    if args.csv:
        args.csv.write_text("t_s,rss_mb,recording_mb\n" + "".join(f"{t:.1f},{r:.1f},{m:.3f}\n" for t, r, m in samples))


if __name__ == "__main__":
    main()
