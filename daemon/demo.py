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

import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from daemon import paper
from daemon.client import Station
from daemon.errors import NanoalignError
from daemon.io.config import ZenohConfig
from daemon.io.ctl import ProgressPrinter, format_matrix
from daemon.io.stage_client import StageClient
from daemon.io.processes import end_process, spawn_daemon, spawn_stage
from daemon.io.zenoh_session import free_port, open_session


def _true_error_nm(truth_client: StageClient, target_px: tuple[float, float], a: np.ndarray) -> np.ndarray:
    """TRUE remaining stage error (nm): the true mark centre's offset from the target, through A."""
    # a frame exposed after the alignment ended (the first truth to arrive may be older than it)
    t = truth_client.truth_after("frame", time.time_ns(), 5.0)
    b = np.asarray(target_px) - np.asarray(t.mark_center_px)
    return np.linalg.solve(a, b) * 1e3


def _wait_up(station: Station, daemon: subprocess.Popen, stage: subprocess.Popen, timeout_s: float):
    """Wait for the daemon's first idle status, failing early when a process has died."""
    deadline = time.monotonic() + timeout_s
    while True:
        for name, proc in (("daemon", daemon), ("stage", stage)):
            if proc.poll() is not None:
                out = proc.output.text().strip().splitlines()
                raise NanoalignError(f"the {name} process exited early (code {proc.returncode})"
                                     + (f": {out[-1]}" if out else ""))
        try:
            return station.wait_status(lambda s: s.mode == "idle",
                                       timeout_s=min(1.0, max(0.01, deadline - time.monotonic())))
        except NanoalignError:
            if time.monotonic() > deadline:
                raise


def _check_config(config_path: Path | None) -> None:
    """Refuse a missing or invalid simulation config before starting anything."""
    if config_path is None:
        return
    from daemon.io.config import read_toml
    from daemon.sim.stage import load_sim_config

    load_sim_config(read_toml(config_path))


def _warm_vision() -> None:
    """The compiled vision kernels into their on-disk cache before the daemon starts, saying so:
    the first run on a machine compiles them (~40 s on 2 cores), later ones load them in about
    a second, and the daemon then starts at once."""
    from daemon.vision import _kernels
    from daemon.vision.warmup import warm

    if not _kernels.ENABLED:
        print(f"demo: vision on numpy ({_kernels.WHY_NOT})", flush=True)
        return
    print("demo: loading the compiled vision kernels (the first run on a machine compiles them: "
          "~40 s on 2 cores, once)", flush=True)
    took = warm()
    print(f"demo: vision kernels ready in {took:.1f} s"
          + ("" if _kernels.ENABLED else f", numpy instead ({_kernels.WHY_NOT})"), flush=True)


def run_demo(config_path: Path | None = None, targets_px: list[tuple[float, float]] | None = None,
             workdir: Path | None = None, record: bool = True, progress=None) -> int:
    _check_config(config_path)
    work = Path(workdir or tempfile.mkdtemp(prefix="nanoalign-demo-")).absolute()
    work.mkdir(parents=True, exist_ok=True)
    rrd = work / "demo.rrd" if record else None
    _warm_vision()
    stage_port, daemon_port = free_port(), free_port()
    t_start = time.monotonic()
    stage = spawn_stage(config_path, stage_port)
    daemon = spawn_daemon(None, stage_port, daemon_port, record=rrd, cwd=work)
    print(f"demo: stage PID {stage.pid} (tcp/127.0.0.1:{stage_port}), daemon PID {daemon.pid} "
          f"(tcp/127.0.0.1:{daemon_port}), working in {work}", flush=True)
    session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{daemon_port}", f"tcp/127.0.0.1:{stage_port}")))
    ctl = Station(session, "sim1", f"tcp/127.0.0.1:{daemon_port}")
    truth = StageClient(session, "sim1", src="demo-observer", subscribe_frames=False, subscribe_truth=True)
    shown = progress if progress is not None else ProgressPrinter(sys.stdout)

    def printer(p) -> None:
        # a process that died mid-procedure would otherwise leave us waiting for a result
        for name, proc in (("daemon", daemon), ("stage", stage)):
            if proc.poll() is not None:
                raise NanoalignError(f"the {name} process ended (exit {proc.returncode}) during {p.mode}")
        shown(p)

    printer.end = getattr(shown, "end", lambda: None)  # type: ignore[attr-defined]
    previous_term = signal.signal(signal.SIGTERM, _interrupt) if _main_thread() else None
    a_true = np.asarray(paper.TABLE4_CASE_I)
    rc = 1
    try:
        st = _wait_up(ctl, daemon, stage, 60.0)
        print(f"demo: daemon up in {time.monotonic() - t_start:.1f} s, mode {st.mode}", flush=True)
        r = ctl.home(wait=30.0, on_progress=printer)
        _end(printer)
        print(f"demo: homed at encoder counts {r.counts}", flush=True)
        print("demo: identifying the characteristic matrix (about 15 s: a search pattern around the start)",
              flush=True)
        r = ctl.identify(wait=120.0, on_progress=printer)
        _end(printer)
        if not r.success:
            raise NanoalignError(f"identification: {r.reason}")
        m = np.asarray(r.matrix_px_per_um)
        err = np.abs(m - a_true) / np.abs(a_true).max() * 100
        print(f"demo: identified in {r.pulses} pulses", flush=True)
        print("\n".join("      " + line for line in format_matrix(m)), flush=True)
        print(f"      the simulator's true matrix: {a_true.tolist()}; worst element error {err.max():.3f} % of "
              f"the largest", flush=True)
        centre = np.array([383.5, 246.5])
        targets = targets_px or [tuple(float(v) for v in centre + d)
                                 for d in ((20.25, -10.5), (-35.0, 14.75), (0.4, 0.7))]
        rows = []
        ok = True
        for tgt in targets:
            label = f"({tgt[0]:.2f}, {tgt[1]:.2f})"
            print(f"demo: aligning the mark to {label} px", flush=True)
            r = ctl.align((float(tgt[0]), float(tgt[1])), wait=120.0, on_progress=printer)
            _end(printer)
            if not r.success:
                rows.append(f"  {label:>18}  FAILED: {r.reason}")
                ok = False
                ctl.reset()
                continue
            e = _true_error_nm(truth, tgt, a_true)
            inside = bool(np.all(np.abs(e) <= 20.0))
            ok &= inside
            meas = r.residual_nm
            rows.append(f"  {label:>18} {r.pulses:6d} {r.iterations:5d} "
                        f"{meas[0]:+7.1f} {meas[1]:+7.1f} {e[0]:+7.1f} {e[1]:+7.1f}  {'yes' if inside else 'NO'}")
        print("demo: alignments (the daemon's camera-measured residual, and the simulator's TRUE error):")
        print(f"  {'target px':>18} {'pulses':>6} {'iters':>5} {'measured nm':>15} {'TRUE nm':>15}  within ±20 nm")
        print("\n".join(rows))
        st = ctl.status()
        print(f"demo: loop lateness p50 {st.lateness_p50_ms or float('nan'):.2f} ms, "
              f"p99 {st.lateness_p99_ms or float('nan'):.2f} ms, overruns {st.overruns}")
        rc = 0 if ok else 1
    except KeyboardInterrupt:
        _end(printer)
        print("\ndemo: interrupted: stopping the daemon (0 V) and the stage", flush=True)
        rc = 130
    finally:
        ctl.close()
        truth.close()
        session.close()
        for name, proc in (("daemon", daemon), ("stage", stage)):
            code = end_process(proc)
            out = proc.output.text()
            last = out.strip().splitlines()[-1] if out.strip() else ""
            # a Ctrl-C in the terminal reaches the children too: they stop cleanly on SIGINT
            print(f"demo: {name} stopped{'' if code == 0 else f' (exit {code})'}: {last}")
            if code != 0 and rc != 130:
                rc = 1
                print(out[-3000:])
        if rrd is not None and rrd.exists():
            exe = Path(sys.executable).with_name("rerun")
            viewer = str(exe) if exe.exists() else "rerun"
            print(f"demo: Rerun recording {rrd} ({rrd.stat().st_size / 1e6:.1f} MB); open it with "
                  f"`{viewer} {rrd}` (the viewer {_viewer_version()} of this installation)")
        print(f"demo: done in {time.monotonic() - t_start:.1f} s")
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
    return rc


def _interrupt(signum: int, _frame: object) -> None:
    # SIGTERM ends the demo like Ctrl-C: both processes stopped, the recording closed and named
    raise KeyboardInterrupt


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _end(printer) -> None:
    end = getattr(printer, "end", None)
    if end is not None:
        end()


def _viewer_version() -> str:
    try:
        import rerun

        return ".".join(rerun.__version__.split(".")[:2]) + ".x"
    except ImportError:  # pragma: no cover - rerun is a dependency
        return "of the installed rerun-sdk"
