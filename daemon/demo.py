"""``nanoalign demo``: the whole system on the simulated stage, as separate OS processes.

1. start the simulated stage process (``nanoalign stage``) and the daemon (``nanoalign daemon``)
   on free loopback ports, the daemon recording to a Rerun file;
2. as an operator over Zenoh: home, identify the characteristic matrix, then align the mark to
   a few target points;
3. print what the daemon measured next to the simulator's ground truth (the TRUE final error,
   which only a simulator can know), like the paper's Table 5;
4. end both processes by their PID (SIGTERM): the stage stops at 0 V, the recording is closed.
"""

from __future__ import annotations

import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from daemon import paper
from daemon.errors import NanoalignError
from daemon.io.config import ZenohConfig
from daemon.io.ctl import DaemonClient
from daemon.io.stage_client import StageClient
from daemon.io.processes import end_process, spawn_daemon, spawn_stage
from daemon.io.zenoh_session import free_port, open_session


def _true_error_nm(truth_client: StageClient, target_px: tuple[float, float], a: np.ndarray) -> np.ndarray:
    """TRUE remaining stage error (nm): the true mark centre's offset from the target, through A."""
    t = truth_client.wait_for(lambda c: c.truth.get("frame"), 5.0, "ground truth")
    b = np.asarray(target_px) - np.asarray(t.mark_center_px)
    return np.linalg.solve(a, b) * 1e3


def _wait_up(ctl: DaemonClient, daemon: subprocess.Popen, stage: subprocess.Popen, timeout_s: float) -> dict:
    """Wait for the daemon's first idle status, failing early when a process has died."""
    deadline = time.monotonic() + timeout_s
    while True:
        for name, proc in (("daemon", daemon), ("stage", stage)):
            if proc.poll() is not None:
                raise NanoalignError(f"the {name} process exited early (code {proc.returncode})")
        try:
            return ctl.wait_mode(("idle",), timeout_s=min(1.0, max(0.01, deadline - time.monotonic())))
        except NanoalignError:
            if time.monotonic() > deadline:
                raise


def run_demo(config_path: Path | None = None, targets_px: list[tuple[float, float]] | None = None,
             workdir: Path | None = None, record: bool = True) -> int:
    work = Path(workdir or tempfile.mkdtemp(prefix="nanoalign-demo-"))
    work.mkdir(parents=True, exist_ok=True)
    rrd = work / "demo.rrd" if record else None
    stage_port, daemon_port = free_port(), free_port()
    t_start = time.monotonic()
    stage = spawn_stage(config_path, stage_port)
    daemon = spawn_daemon(None, stage_port, daemon_port, record=rrd, cwd=work)
    print(f"demo: stage PID {stage.pid} (tcp/127.0.0.1:{stage_port}), daemon PID {daemon.pid} "
          f"(tcp/127.0.0.1:{daemon_port}), working in {work}")
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{daemon_port}", f"tcp/127.0.0.1:{stage_port}")))
    ctl = DaemonClient(session, "sim1")
    truth = StageClient(session, "sim1", src="demo-observer", subscribe_frames=False, subscribe_truth=True)
    a_true = np.asarray(paper.TABLE4_CASE_I)
    rc = 1
    try:
        st = _wait_up(ctl, daemon, stage, 60.0)
        print(f"demo: daemon up in {time.monotonic() - t_start:.1f} s, mode {st['mode']}")
        req = ctl.request("home")
        st = ctl.wait_result(req["request"], 30.0)
        print(f"demo: homed, counts {st['counts']}")
        req = ctl.request("identify")
        st = ctl.wait_result(req["request"], 120.0)
        if st["mode"] == "fault":
            raise NanoalignError(f"identification: {st['fault']}")
        m = np.asarray(st["matrix"])
        err = np.abs(m - a_true) / np.abs(a_true).max() * 100
        print(f"demo: characteristic matrix in {st['last_result']['pulses']} pulses: {m.round(5).tolist()} "
              f"(true {a_true.tolist()}; worst element error {err.max():.3f} % of |A|max)")
        centre = np.array([383.5, 246.5])
        targets = targets_px or [tuple(float(v) for v in centre + d)
                                 for d in ((20.25, -10.5), (-35.0, 14.75), (0.4, 0.7))]
        print("demo: alignments (the daemon's vision-measured residual, and the simulator's TRUE error):")
        print(f"  {'target px':>18} {'pulses':>6} {'iters':>5} {'measured nm':>15} {'TRUE nm':>15}  within ±20 nm")
        ok = True
        for tgt in targets:
            label = f"({tgt[0]:.2f}, {tgt[1]:.2f})"
            req = ctl.request("align", {"target_px": [float(tgt[0]), float(tgt[1])]})
            st = ctl.wait_result(req["request"], 120.0)
            r = st["last_result"]
            if st["mode"] == "fault":
                print(f"  {label:>18}  fault: {st['fault']}")
                ok = False
                ctl.request("reset")
                continue
            # a frame exposed after the alignment ended
            truth.truth.pop("frame", None)
            e = _true_error_nm(truth, tgt, a_true)
            inside = bool(np.all(np.abs(e) <= 20.0))
            ok &= inside
            meas = np.asarray(r["residual_nm"])
            print(f"  {label:>18} {r['pulses']:6d} {r['iterations']:5d} "
                  f"{meas[0]:+7.1f} {meas[1]:+7.1f} {e[0]:+7.1f} {e[1]:+7.1f}  {'yes' if inside else 'NO'}")
        lat = st.get("lateness_ms") or {}
        print(f"demo: loop lateness p50 {lat.get('p50', float('nan')):.2f} ms, p99 {lat.get('p99', float('nan')):.2f} ms,"
              f" overruns {st['overruns']}")
        rc = 0 if ok else 1
    finally:
        ctl.close()
        truth.close()
        session.close()
        for name, proc in (("daemon", daemon), ("stage", stage)):
            code = end_process(proc)
            out = proc.output.text()
            last = out.strip().splitlines()[-1] if out.strip() else ""
            print(f"demo: {name} ended (exit {code}): {last}")
            if code != 0:
                rc = 1
                print(out[-3000:])
    if rrd is not None and rrd.exists():
        print(f"demo: Rerun recording {rrd} ({rrd.stat().st_size / 1e6:.1f} MB): rerun {rrd}")
    print(f"demo: done in {time.monotonic() - t_start:.1f} s")
    return rc
