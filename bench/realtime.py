"""Benchmark of the daemon in real time: alignments over Zenoh between OS processes.

The stage process and the daemon run as separate processes on loopback; an operator asks for
alignments to random targets (starts within +-R um of alignment) and the simulator's ground
truth gives the TRUE final error. Baseline, in the same run: the same alignments in lock-step
in this process (same stepper, controller and vision, no clock, no network), so the cost of
real time (frames arriving at 30 Hz against a 30 ms tick, a pulse confirmed only by a later
stage state) is a ratio, not an absolute.

    python bench/realtime.py [--alignments 20] [--range-um 0.5] [--record] [--daemon-config F]
                             [--station NAME] [--stage-priority 40]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon import paper  # noqa: E402
from daemon.control import AlignmentConfig, AlignmentStepper, StepModel  # noqa: E402
from daemon.procedures import AlignProcedure, run_procedure  # noqa: E402
from daemon.control import identify_characteristic_matrix  # noqa: E402
from daemon.control.factory import make_positioner_factory  # noqa: E402
from daemon.io.processes import end_process, spawn_daemon, spawn_stage  # noqa: E402
from daemon.io.calibration import save_characteristic_matrix  # noqa: E402
from daemon.io.config import ZenohConfig  # noqa: E402
from daemon.io.ctl import DaemonClient  # noqa: E402
from daemon.io.daemon_config import load_daemon_config  # noqa: E402
from daemon.io.stage_client import StageClient  # noqa: E402
from daemon.io.zenoh_session import free_port, open_session  # noqa: E402
from daemon.sim import SimulatedStage  # noqa: E402
from daemon.vision import find_fiducial  # noqa: E402

A = np.asarray(paper.TABLE4_CASE_I)
CENTRE = np.array([383.5, 246.5])


def _matrix():
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0], [5.0, 5.0], [-5.0, 5.0]])
    return identify_characteristic_matrix(moves, moves @ A.T)


def _targets(n: int, range_um: float, seed: int) -> list[tuple[float, float]]:
    rng = np.random.default_rng(seed)
    # the stage starts each alignment where the last one ended: offsets chain
    return [tuple(float(v) for v in CENTRE + A @ rng.uniform(-range_um, range_um, 2)) for _ in range(n)]


def lockstep(targets, config) -> dict[str, list[float]]:
    a = config.align
    factory = make_positioner_factory(a.controller, [StepModel.paper("x"), StepModel.paper("y")],
                                      a.tolerance_um - a.margin_um, stop_on=a.stop_on, confidence=a.confidence,
                                      vision_sd_um=a.vision_sd_um, adapt_gain=a.adapt_gain)
    stage = SimulatedStage.from_config(None, seed=1)
    m = _matrix()
    out: dict[str, list[float]] = {"pulses": [], "ok": [], "err_nm": [], "s": []}
    for t in targets:
        st = AlignmentStepper(m, t, factory, AlignmentConfig(
            tolerance_um=a.tolerance_um, margin_um=a.margin_um, frames_per_measurement=a.frames_per_measurement,
            max_missed_frames=a.max_missed_frames), um_per_count=stage.um_per_count)
        t0 = time.perf_counter()
        r = run_procedure(stage, AlignProcedure(st), find_fiducial).artifact
        out["s"].append(time.perf_counter() - t0)
        e = np.linalg.solve(A, np.asarray(t) - np.asarray(stage.truth().mark_center_px)) * 1e3
        out["pulses"].append(r.pulses)
        out["ok"].append(float(np.all(np.abs(e) <= 20.0)))
        out["err_nm"].append(float(np.max(np.abs(e))))
    return out


def realtime(targets, record: bool, daemon_config: Path | None = None, station: str = "sim1",
             stage_priority: int = 0) -> dict[str, list[float]]:
    work = Path(tempfile.mkdtemp(prefix="nanoalign-bench-"))
    save_characteristic_matrix(work / "nanoalign-matrix.json", _matrix())
    sp, dp = free_port(), free_port()
    stage = spawn_stage(None, sp, station=station, seed=1)
    if stage_priority:
        # the stage process stands in for hardware, which other work on the machine does not slow down
        subprocess.run(["chrt", "-a", "-f", "-p", str(stage_priority), str(stage.pid)], check=False,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    daemon = spawn_daemon(daemon_config, sp, dp, station=station, cwd=work,
                          record=work / "bench.rrd" if record else None)
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{dp}", f"tcp/127.0.0.1:{sp}")))
    ctl = DaemonClient(session, station)
    obs = StageClient(session, station, src="bench-observer", subscribe_frames=False, subscribe_truth=True)
    out: dict[str, list[float]] = {"pulses": [], "ok": [], "err_nm": [], "s": [], "ticks": []}
    try:
        st = ctl.wait_mode(("idle",), 60.0)
        st = ctl.wait_status(lambda s: s["target_px"] is not None, 10.0, "a first frame")
        for t in targets:
            req = ctl.request("align", {"target_px": list(t)})
            t0, tick0 = time.perf_counter(), st["tick"]
            st = ctl.wait_result(req["request"], 120.0)
            done_ns = time.time_ns()
            out["s"].append(time.perf_counter() - t0)
            out["ticks"].append(st["tick"] - tick0)
            if st["mode"] == "fault":
                out.setdefault("faults", []).append(st.get("fault", ""))
                out["pulses"].append(float("nan"))
                out["ok"].append(0.0)
                out["err_nm"].append(float("nan"))
                ctl.request("reset")
                st = ctl.wait_mode(("idle",), 10.0, after_tick=st["tick"])
                continue
            # the first truth to arrive after the result may be older than it (this process's
            # callbacks lag on a loaded machine): judge on a frame exposed after the result
            obs.truth.pop("frame", None)
            first = obs.wait_for(lambda c: c.truth.get("frame"), 5.0, "truth")
            tr = obs.truth_after("frame", done_ns, 5.0)
            e = np.linalg.solve(A, np.asarray(t) - np.asarray(tr.mark_center_px)) * 1e3
            out["truth_before_result"] = out.get("truth_before_result", 0) + (first.stamp_ns <= done_ns)
            e0 = np.linalg.solve(A, np.asarray(t) - np.asarray(first.mark_center_px)) * 1e3
            if np.max(np.abs(e0 - e)) > 0.05:  # the stage was elsewhere when that frame was exposed
                out.setdefault("stale_truth", []).append(
                    f"alignment {len(out['ok']) + 1}: the first truth after the result was exposed "
                    f"{(done_ns - first.stamp_ns) * 1e-6:.0f} ms before it; judged on it the error would read "
                    f"{e0[0]:+.1f}, {e0[1]:+.1f} nm, on a later frame {e[0]:+.1f}, {e[1]:+.1f} nm")
            out["pulses"].append(st["last_result"]["pulses"])
            out["ok"].append(float(np.all(np.abs(e) <= 20.0)))
            out["err_nm"].append(float(np.max(np.abs(e))))
            if not out["ok"][-1]:  # claimed aligned, truly not: say which, with what it reported
                r = st["last_result"]
                out.setdefault("misses", []).append(
                    f"alignment {len(out['ok'])} (request {r.get('request')}): true error {e[0]:+.1f}, {e[1]:+.1f} nm; "
                    f"reported {r.get('residual_nm')} nm after {r.get('pulses')} pulses, tick {st['tick']}")
        out["lateness_p50_ms"] = [st["lateness_ms"]["p50"]]
        out["lateness_p99_ms"] = [st["lateness_ms"]["p99"]]
        out["overruns"] = [st["overruns"]]
    finally:
        ctl.close()
        obs.close()
        session.close()
        end_process(daemon)
        end_process(stage)
    return out


def _summary(name: str, d: dict[str, list[float]]) -> None:
    p = [x for x in d["pulses"] if x == x]
    print(f"  {name:10} success {100 * statistics.fmean(d['ok']):5.1f} %   pulses median {statistics.median(p):5.1f} "
          f"p90 {np.percentile(p, 90):5.1f}   max |true error| median {np.nanmedian(d['err_nm']):5.1f} nm, "
          f"worst {np.nanmax(d['err_nm']):5.1f} nm   time/alignment median {statistics.median(d['s']):.2f} s")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--alignments", type=int, default=20)
    ap.add_argument("--range-um", type=float, default=0.5)
    ap.add_argument("--record", action="store_true", help="the daemon records to Rerun meanwhile")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--daemon-config", type=Path, help="daemon TOML for the real-time run (default: defaults)")
    ap.add_argument("--station", default="sim1", help="station name (unique when others run benchmarks too)")
    ap.add_argument("--stage-priority", type=int, default=0,
                    help="run the simulated stage process at SCHED_FIFO this priority (it stands in for hardware)")
    args = ap.parse_args()
    config, _ = load_daemon_config(None)
    targets = _targets(args.alignments, args.range_um, args.seed)
    t0 = time.perf_counter()
    base = lockstep(targets, config)
    rt = realtime(targets, args.record, args.daemon_config.resolve() if args.daemon_config else None, args.station,
                  args.stage_priority)
    print(f"{args.alignments} alignments, starts within ±{args.range_um} µm, controller {config.align.controller}, "
          f"tolerance {config.align.tolerance_um * 1e3:.0f} nm, recording {'on' if args.record else 'off'}")
    _summary("lock-step", base)
    _summary("real time", rt)
    for why in rt.get("faults", []):
        print(f"  real-time fault: {why}")
    for line in rt.get("misses", []):
        print(f"  real-time miss: {line}")
    stale = rt.get("stale_truth", [])
    print(f"  the first truth to arrive after a result: exposed before the result {rt.get('truth_before_result', 0)} "
          f"times, and showed the stage elsewhere than a frame exposed after it {len(stale)} times")
    for line in stale[:20]:
        print(f"    {line}")
    pr = statistics.median([x for x in rt["pulses"] if x == x]) / statistics.median(base["pulses"])
    print(f"  ratio real-time / lock-step pulses (medians): {pr:.2f}; ticks per alignment median "
          f"{statistics.median(rt['ticks']):.0f}; loop lateness p50 {rt['lateness_p50_ms'][0]:.2f} ms, "
          f"p99 {rt['lateness_p99_ms'][0]:.2f} ms, overruns {rt['overruns'][0]}")
    print(f"total {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
