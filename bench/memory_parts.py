"""Which part of the daemon's process holds on to memory: the recorder alone, the Zenoh stage link
alone, or the allocator under them. Each part runs in this process at the daemon's rates for
minutes; the RSS (and where it lives: the main heap, glibc's thread arenas, Rerun's allocator,
other anonymous maps) is sampled every ``--sample-s``.

    python bench/memory_parts.py rerun --minutes 12     # a lock-step daemon (no Zenoh) recording, 33 Hz, aligning
    python bench/memory_parts.py zenoh --minutes 12     # a stage process and the daemon's StageClient (no Rerun)
    MALLOC_ARENA_MAX=2 python bench/memory_parts.py rerun ...      # fewer glibc arenas
    python bench/memory_parts.py rerun --trim-s 60      # malloc_trim(0) once a minute

``rerun``: the real ``Daemon`` on a ``LockstepLink`` (the simulated stage in this process),
stepped in real time at its period, an alignment requested every ~10 s, recording with the
default ``[recording]`` settings (5-minute rotation) unless ``--set recording.KEY=VALUE``.
``zenoh``: a stage process on a free loopback port and a ``StageClient`` in this process with
the daemon's subscriptions (state, events, liveliness, camera frames at 30 Hz) and a small
pulse back and forth every 30 ms (the lease claimed once), no vision, no recorder.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from daemon.io.memory import malloc_trim, regions_mb


def run_rerun(args, work: Path, tick_hook) -> None:
    from daemon import paper
    from daemon.control import identify_characteristic_matrix
    from daemon.io.calibration import save_characteristic_matrix
    from daemon.io.daemon_config import load_daemon_config
    from daemon.io.recording import Recorder
    from daemon.loop import open_daemon, static_record
    from daemon.sim.link import LockstepLink
    from daemon.sim.stage import load_sim_config

    a = np.asarray(paper.TABLE4_CASE_I)
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
    save_characteristic_matrix(work / "m.json", identify_characteristic_matrix(moves, moves @ a.T),
                               {"station": args.station})
    rec_cfg = {"path": str(work / "rec" / "run.rrd")}
    for kv in args.set:
        key, _, value = kv.partition("=")
        rec_cfg[key.removeprefix("recording.")] = json.loads(value) if value[:1] in "0123456789tf-[" else value
    cfg, text = load_daemon_config(None, {"station": args.station,
                                          "calibration": {"matrix_file": str(work / "m.json"),
                                                          "characterization_file": str(work / "c.json")},
                                          "recording": rec_cfg})
    link = LockstepLink(load_sim_config({}), seed=1)
    rec = Recorder(cfg.recording, station=args.station) if not args.no_record else None
    d = open_daemon(cfg, None, stage=link, recorder=rec, config_text=text, clock=link.clock.now,
                    wall_ns=link.clock.wall_ns)
    if rec is not None:
        rec.log_static(static_record(d))
    centre = np.array([383.5, 246.5])
    rng = np.random.default_rng(5)
    period = cfg.period_s
    next_s = time.monotonic()
    next_align = next_s + 2.0
    try:
        while tick_hook():
            now = time.monotonic()
            if now >= next_align and d.mode == "idle":
                t = centre + a @ rng.uniform(-0.5, 0.5, 2)
                d.submit("align", json.dumps({"target_px": [float(t[0]), float(t[1])]}).encode())
                next_align = now + args.align_every_s
            if d.mode == "fault":
                d.submit("reset")
            link.advance(period)
            d.tick(0.0)
            next_s += period
            if not args.fast:
                time.sleep(max(0.0, next_s - time.monotonic()))
    finally:
        d.shutdown()
        if rec is not None:
            rec.close()


def run_zenoh(args, work: Path, tick_hook) -> None:
    from daemon.io.config import ZenohConfig
    from daemon.io.processes import end_process, spawn_stage
    from daemon.io.stage_client import StageClient
    from daemon.io.zenoh_session import free_port, open_session

    sp = free_port()
    stage = spawn_stage(None, sp, station=args.station, seed=1)
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{sp}",)))
    client = StageClient(session, args.station, src="memory-bench")
    try:
        client.wait_alive(60.0)
        client.claim()
        next_s, sign, seen = time.monotonic(), 1.0, 0
        while tick_hook():
            st, fr = client.state, client.frame
            if fr is not None and fr.seq != seen:
                seen = fr.seq
                _ = np.asarray(fr.image).mean()  # touch the frame as vision would
            if st is not None and st.output_v == (0.0, 0.0):
                client.pulse(0.3 * sign, -0.3 * sign)
                sign = -sign
            next_s += 0.030
            time.sleep(max(0.0, next_s - time.monotonic()))
    finally:
        client.close()
        session.close()
        end_process(stage)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("part", choices=("rerun", "zenoh"))
    ap.add_argument("--minutes", type=float, default=12.0)
    ap.add_argument("--warmup-min", type=float, default=2.0)
    ap.add_argument("--sample-s", type=float, default=10.0)
    ap.add_argument("--trim-s", type=float, default=0.0, help="malloc_trim(0) this often (0 = never)")
    ap.add_argument("--no-record", action="store_true", help="rerun part: the same lock-step daemon, no recorder")
    ap.add_argument("--set", action="append", default=[], metavar="recording.KEY=VALUE")
    ap.add_argument("--station", default="ops-mem")
    ap.add_argument("--align-every-s", type=float, default=10.0, help="rerun part: an alignment this often")
    ap.add_argument("--fast", action="store_true", help="rerun part: as fast as the loop runs, not at its period")
    ap.add_argument("--csv", type=Path)
    ap.add_argument("--watch", type=Path, help="daemon.io.memory.watch to this file (object counts, tracemalloc)")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="nanoalign-mem-"))
    if args.watch:
        from daemon.io.memory import watch

        watch(args.watch, 60.0)
    t0 = time.monotonic()
    samples: list[tuple[float, dict[str, float]]] = []
    state = {"next_sample": t0, "next_trim": t0 + args.trim_s}

    def hook() -> bool:
        now = time.monotonic()
        if args.trim_s and now >= state["next_trim"]:
            malloc_trim()
            state["next_trim"] = now + args.trim_s
        if now >= state["next_sample"]:
            r = regions_mb()
            samples.append((now - t0, r))
            print(f"  t {now - t0:6.0f} s  " + "  ".join(f"{k} {v:.1f}" for k, v in r.items()), flush=True)
            state["next_sample"] = now + args.sample_s
        return now - t0 < args.minutes * 60.0

    (run_rerun if args.part == "rerun" else run_zenoh)(args, work, hook)
    warm = [s for s in samples if s[0] >= args.warmup_min * 60.0]
    first, last = warm[0], warm[-1]
    mins = (last[0] - first[0]) / 60.0
    print(f"\n{args.part}{' (no recorder)' if args.no_record else ''}, trim every {args.trim_s:g} s, "
          f"{mins:.1f} min after a {args.warmup_min:g} min warm-up:")
    for k in last[1]:
        print(f"  {k:13s} {first[1].get(k, 0.0):7.1f} -> {last[1][k]:7.1f} MB  "
              f"({(last[1][k] - first[1].get(k, 0.0)) / max(mins, 1e-9):+.2f} MB/min)")
    if args.csv:
        keys = sorted({k for _, r in samples for k in r})
        args.csv.write_text("t_s," + ",".join(keys) + "\n" + "".join(
            f"{t:.1f}," + ",".join(f"{r.get(k, 0.0):.1f}" for k in keys) + "\n" for t, r in samples))


if __name__ == "__main__":
    main()
