"""The ``nanoalign`` command line.

    nanoalign demo                      stage process + daemon: home, identify, align, over Zenoh
    nanoalign daemon --config FILE      run the control daemon until SIGTERM/SIGINT
    nanoalign ctl OP [--target X Y]     send a request to a daemon (status, home, identify, align, ...)
    nanoalign watch                     follow a daemon's events and status
    nanoalign stage --config FILE       serve a station's stage (drivers from the TOML) until SIGTERM/SIGINT
    nanoalign conformance --station S   check a running stage process against docs/protocol.md
    nanoalign characterize --out F     characterise the motors (Section 3.1), save a Table 1-like file
    nanoalign replay RUN.rrd            re-run a recording through the control code, compare every command
    nanoalign router --listen EP        a Zenoh router for a fleet of stations (docs/fleet.md)
    nanoalign fleet [--watch]           list every live station through a router
    nanoalign version
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from daemon import __version__
from daemon.errors import CalibrationError, NanoalignError



def _station_config(args: argparse.Namespace):
    from daemon.stage.config import load_station_config

    over: dict = {}
    if getattr(args, "station", None):
        over["station"] = args.station
    if getattr(args, "seed", None) is not None:
        over["seed"] = args.seed
    z: dict = {}
    if getattr(args, "listen", None):
        z["listen"] = args.listen
    if getattr(args, "connect", None):
        z["connect"] = args.connect
    if z:
        over["zenoh"] = z
    return load_station_config(args.config, over)


def cmd_stage(args: argparse.Namespace) -> int:
    from daemon.io.zenoh_session import open_session
    from daemon.stage.station import make_server

    config = _station_config(args)
    session = open_session(config.zenoh)
    try:
        server = make_server(config, session)
        done = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: done.set())
        signal.signal(signal.SIGINT, lambda *_: done.set())
        server.start()
    except BaseException:
        session.close()
        raise
    print(f"nanoalign stage: station {config.station!r} up (motion {config.motion.driver}, "
          f"camera {config.camera.driver}), zenoh {list(config.zenoh.listen) or 'loopback'}", flush=True)
    done.wait()
    server.stop()
    session.close()
    print("nanoalign stage: stopped at 0 V", flush=True)
    return 0


def cmd_conformance(args: argparse.Namespace) -> int:
    from daemon.stage.conformance import run_conformance_cli

    return run_conformance_cli(args)


def cmd_daemon(args: argparse.Namespace) -> int:
    from daemon.io.daemon_config import load_daemon_config
    from daemon.io.zenoh_session import open_session
    from daemon.loop import open_daemon

    over: dict = {}
    if args.station:
        over["station"] = args.station
    zen = {k: v for k, v in (("connect", args.connect), ("listen", args.listen)) if v}
    if zen:
        over["zenoh"] = zen
    rec: dict = {}
    if args.record:
        rec["path"] = str(args.record)
    if args.serve_rerun:
        rec.update(serve_grpc=True, grpc_port=args.serve_rerun)
    if rec:
        over["recording"] = rec
    config, text = load_daemon_config(args.config, over)
    sys.setswitchinterval(config.switch_interval_s)
    session = open_session(config.zenoh)
    recorder = None
    try:
        recorder = _make_recorder(config)
        d = open_daemon(config, session, recorder=recorder, config_text=text)
    except BaseException:
        # a refused calibration file or config: nothing may keep the process alive
        if recorder is not None:
            recorder.close()
        session.close()
        raise

    def on_signal(signum: int, _frame: object) -> None:
        d.request_stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(f"nanoalign daemon: station {config.station!r}, period {config.period_s * 1e3:.0f} ms, "
          f"controller {config.align.controller}", flush=True)
    try:
        d.run()
    finally:
        d.shutdown()
        session.close()
    print("nanoalign daemon: stopped, stage commanded to 0 V" + (", recording closed" if recorder else ""), flush=True)
    return 0


def _make_recorder(config):
    from daemon.io.recording import Recorder

    rec = Recorder(config.recording, station=config.station)
    return rec if rec.active else None


def cmd_ctl(args: argparse.Namespace) -> int:
    import json

    from daemon.io.config import ZenohConfig
    from daemon.io.ctl import DaemonClient
    from daemon.io.zenoh_session import open_session

    session = open_session(ZenohConfig(mode="client" if args.client else "peer", listen=(),
                                       connect=tuple(args.connect or ["tcp/127.0.0.1:7448"]),
                                       config_file=str(args.zenoh_config or "")))
    client = DaemonClient(session, args.station)
    try:
        body = {"target_px": list(args.target)} if args.target else None
        if args.repetitions is not None:
            body = {"repetitions": args.repetitions}
        reply = client.request(args.op, body, timeout_s=args.timeout)
        print(json.dumps(reply, indent=2))
        if args.wait and args.op in ("home", "identify", "characterize", "align"):
            st = client.wait_result(reply["request"], timeout_s=args.wait)
            print(json.dumps({"mode": st["mode"], "fault": st["fault"], "last_result": st["last_result"]}, indent=2))
            return 0 if st["last_result"].get("success") else 1
    finally:
        client.close()
        session.close()
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    """Print the daemon's events (and a status line per second) until Ctrl-C."""
    import json
    import threading

    from daemon.io.config import ZenohConfig
    from daemon.io.keys import StationKeys
    from daemon.io.zenoh_session import open_session

    session = open_session(ZenohConfig(mode="client" if args.client else "peer", listen=(),
                                       connect=tuple(args.connect or ["tcp/127.0.0.1:7448"]),
                                       config_file=str(args.zenoh_config or "")))
    root = StationKeys(args.station).root
    done = threading.Event()
    last = {"t": 0.0}

    def on_event(sample) -> None:
        try:
            e = json.loads(sample.payload.to_bytes())
            print(f"[{e.get('level', '?'):5}] tick {e.get('tick')}: {e.get('message')}", flush=True)
        except ValueError:
            pass

    def on_status(sample) -> None:
        import time

        now = time.monotonic()
        if now - last["t"] < 1.0:
            return
        last["t"] = now
        try:
            st = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        mark = st.get("mark") or {}
        centre = mark.get("center_px")
        print(f"        mode {st['mode']}{' (' + st['fault'] + ')' if st.get('fault') else ''}, counts {st['counts']}, "
              f"mark {'%.3f, %.3f' % tuple(centre) if centre else mark.get('reason', '-')}", flush=True)

    subs = [session.declare_subscriber(f"{root}/daemon/event", on_event),
            session.declare_subscriber(f"{root}/daemon/status", on_status)]
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait(args.seconds if args.seconds > 0 else None)
    for sub_ in subs:
        sub_.undeclare()
    session.close()
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from daemon.demo import run_demo

    return run_demo(config_path=args.config, workdir=args.workdir, record=not args.no_record)


def cmd_characterize(args: argparse.Namespace) -> int:

    result = run_characterize(args.config, args.out, repetitions=args.repetitions, seed=args.seed,
                              plots_dir=args.plots)
    from daemon import paper

    print(f"  {'axis':4} {'V':>6} {'n':>4} {'mean µm':>9} {'SD µm':>7} {'95 % range µm':>18} {'stall':>6}"
          f"   {'Table 1 mean':>12} {'SD':>6}")
    for axis in result.axes:
        for r in result.stats[axis]:
            ref = paper.TABLE1[axis].get(round(r.voltage, 6))
            ref_s = f"{ref[0]:+12.3f} {ref[1]:6.3f}" if ref else f"{'':>12} {'':>6}"
            lo, hi = r.mean_um - 1.96 * r.sd_um, r.mean_um + 1.96 * r.sd_um
            print(f"  {axis:4} {r.voltage:+6.2f} {r.n:4d} {r.mean_um:+9.3f} {r.sd_um:7.3f} "
                  f"{lo:+8.3f} … {hi:+7.3f} {r.stall_fraction:6.2f}   {ref_s}")
    print(f"nanoalign characterize: saved {args.out}" + (f", plots in {args.plots}" if args.plots else ""))
    return 0


# -- the `nanoalign characterize` command ----------------------------------------------------------
def run_characterize(
    config_path: str | Path | None,
    out_path: str | Path,
    repetitions: int = 50,
    seed: int | None = None,
    plots_dir: str | Path | None = None,
    *,
    stage: Any = None,
    plan: Any = None,
) -> Any:
    """Characterise a stage (Section 3.1), save the result, optionally draw the plots.

    Args:
        config_path: the simulated stage's TOML config (None: defaults, the paper's profile).
            Ignored when ``stage`` is given.
        out_path: where to save the characterisation (JSON calibration file).
        repetitions: recorded pulses per voltage and axis (the paper used 50 and 200).
        seed: simulator seed (None: the config's).
        plots_dir: if given, write ``characterization_histograms.png`` and
            ``characterization_voltage.png`` there.
        stage: a stage object with ``read()``/``pulse(vx, vy)``/``um_per_count`` to use instead
            of building a simulated one.
        plan: the full plan (overrides ``repetitions``).
    Returns:
        The :class:`CharacterizationResult` that was saved.
    Raises:
        CalibrationError, ConfigError, StageError (all NanoalignError): a bad config, a stage
        fault, or a result that cannot be saved. Nothing is written on failure.
    """
    if stage is None:
        from daemon.sim import SimulatedStage  # only the command needs the simulator

        stage = SimulatedStage.from_config(None if config_path is None else Path(config_path), seed=seed)
    from daemon.control.characterize import CharacterizationPlan
    from daemon.io.calibration import save_characterization

    plan = plan or CharacterizationPlan(repetitions=int(repetitions))
    t0 = time.perf_counter()
    from daemon.control.characterize import CharacterizationPlanner
    from daemon.procedures import CharacterizeProcedure, run_procedure

    result = run_procedure(stage, CharacterizeProcedure(CharacterizationPlanner(plan, stage.um_per_count))).artifact
    elapsed_s = time.perf_counter() - t0
    meta: dict[str, Any] = {
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "repetitions": plan.repetitions,
        "block": plan.block,
        "run_time_s": round(elapsed_s, 6),
        "source": "simulated stage" if type(stage).__name__ == "SimulatedStage" else type(stage).__name__,
    }
    if config_path is not None:
        meta["config"] = str(config_path)
    stage_seed = getattr(stage, "seed", seed)
    if isinstance(stage_seed, int):
        meta["seed"] = stage_seed
    if plots_dir is not None:
        from daemon.io.characterize_plots import plot_characterization  # matplotlib is heavy

        try:
            plot_characterization(result, plots_dir)
        except NanoalignError:
            raise
        except (OSError, ValueError) as exc:
            raise CalibrationError(f"plots_dir = {str(plots_dir)!r}: cannot write plots: {exc}") from exc
    save_characterization(out_path, result, meta)
    return result


def cmd_replay(args: argparse.Namespace) -> int:
    from daemon.replay import run_replay_cli

    return run_replay_cli(str(args.recording), str(args.config) if args.config else None, vision=args.vision,
                          as_json=args.json)


def _add_replay_parser(sub) -> None:
    p = sub.add_parser("replay", help="re-run a recording through the same control code and compare every command")
    p.add_argument("recording", type=Path, help="the .rrd file (docs/recording.md)")
    p.add_argument("--vision", action="store_true", help="re-run vision on the recorded decision frames too")
    p.add_argument("--config", type=Path, help="a daemon TOML merged over the recorded config: a what-if")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=cmd_replay)


def cmd_router(args: argparse.Namespace) -> int:
    from daemon.io.router import run_router

    return run_router(args.listen or ["tcp/127.0.0.1:7447"], str(args.config or ""), str(args.users or ""))


def cmd_fleet(args: argparse.Namespace) -> int:
    """List every live station through the router (once, or live with --watch)."""
    from daemon.io.config import ZenohConfig
    from daemon.io.fleet import Fleet, print_fleet
    from daemon.io.zenoh_session import open_session

    session = open_session(ZenohConfig(mode="client", listen=(), connect=tuple(args.connect or ([] if args.zenoh_config else ["tcp/127.0.0.1:7447"])),
                                       config_file=str(args.zenoh_config or "")))
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    fleet = Fleet(session)
    try:
        done.wait(args.settle)  # the liveliness tokens alive now arrive within a few ms
        print_fleet(fleet, args.watch, args.seconds, done, out=lambda line: print(line, flush=True))
    finally:
        fleet.close()
        session.close()
    return 0


def _add_fleet_parsers(sub) -> None:
    p = sub.add_parser("router", help="run the Zenoh router a fleet of stations joins (docs/fleet.md)")
    p.add_argument("--listen", action="append", help="endpoint to listen on (default tcp/127.0.0.1:7447)")
    p.add_argument("--config", type=Path, help="a Zenoh JSON5 file: access control, user/password, TLS "
                                               "(configs/zenoh/router.json5)")
    p.add_argument("--users", type=Path, help="the user:password dictionary file (overrides the config's)")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("fleet", help="list every live station through the router: mode, last result, stage, lateness")
    p.add_argument("--connect", action="append", help="the router's endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", type=Path, help="a Zenoh JSON5 config (credentials, TLS): configs/zenoh/console.json5")
    p.add_argument("--watch", action="store_true", help="keep the list live (every second) until Ctrl-C")
    p.add_argument("--seconds", type=float, default=0.0, help="with --watch: stop after this long (0: until Ctrl-C)")
    p.add_argument("--settle", type=float, default=0.3, help="seconds to gather the stations' tokens first")
    p.set_defaults(func=cmd_fleet)


def _add_conformance_parser(sub) -> None:
    p = sub.add_parser("conformance", help="check a running stage process against docs/protocol.md (small moves)")
    p.add_argument("--station", default="sim1")
    p.add_argument("--connect", action="append", help="Zenoh endpoint of the stage (default tcp/127.0.0.1:7447)")
    p.add_argument("--zenoh-config", type=Path, help="a Zenoh JSON5 config (credentials, TLS) applied first")
    p.add_argument("--repeat", type=int, default=5, help="timed rules are measured this many times (medians)")
    p.add_argument("--json", type=Path, help="also write the results to this JSON file")
    p.add_argument("--yes", action="store_true", help="do not ask before moving (the moves are small)")
    p.set_defaults(func=cmd_conformance)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="nanoalign", description="Nanometre alignment with vision and piezo motors")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("stage", help="serve a station's stage and camera on Zenoh (drivers from the TOML)")
    p.add_argument("--config", type=Path, help="station TOML (default: the simulator, as in configs/sim.toml)")
    p.add_argument("--station", help="station name (overrides the config)")
    p.add_argument("--seed", type=int, help="random seed (overrides the config)")
    p.add_argument("--listen", action="append", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", action="append", help="Zenoh endpoint to connect to")
    p.set_defaults(func=cmd_stage)

    _add_conformance_parser(sub)
    _add_replay_parser(sub)
    _add_fleet_parsers(sub)

    p = sub.add_parser("demo", help="stage process + daemon: home, identify the matrix, align, over Zenoh")
    p.add_argument("--config", type=Path, help="simulation TOML (default: built-in defaults)")
    p.add_argument("--no-record", action="store_true", help="do not write a Rerun recording")
    p.add_argument("--workdir", type=Path, help="where the recording and calibration go (default: a new temp dir)")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("daemon", help="run the control daemon")
    p.add_argument("--config", type=Path, help="daemon TOML (default: built-in defaults, as in configs/daemon.toml)")
    p.add_argument("--station", help="station name (overrides the config)")
    p.add_argument("--listen", action="append", help="Zenoh endpoint to listen on")
    p.add_argument("--connect", action="append", help="Zenoh endpoint to connect to (the stage's)")
    p.add_argument("--record", type=Path, help="write the Rerun recording to this .rrd file")
    p.add_argument("--serve-rerun", type=int, metavar="PORT",
                   help="serve the recording live on 127.0.0.1:PORT (rerun --connect rerun+http://127.0.0.1:PORT/proxy)")
    p.set_defaults(func=cmd_daemon)

    p = sub.add_parser("ctl", help="send a request to a running daemon")
    p.add_argument("op", choices=("status", "align", "identify", "characterize", "home", "stop", "reset", "target"))
    p.add_argument("--repetitions", type=int, help="characterize: recorded pulses per voltage and axis")
    p.add_argument("--target", type=float, nargs=2, metavar=("X_PX", "Y_PX"), help="target point in image px")
    p.add_argument("--station", default="sim1")
    p.add_argument("--connect", action="append", help="Zenoh endpoint of the daemon (default tcp/127.0.0.1:7448)")
    p.add_argument("--client", action="store_true", help="connect as a Zenoh client (through a router)")
    p.add_argument("--zenoh-config", type=Path, help="a Zenoh JSON5 config (credentials, TLS) applied first")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the reply")
    p.add_argument("--wait", type=float, default=0.0, help="for home/identify/align: wait up to this many s for the end")
    p.set_defaults(func=cmd_ctl)

    p = sub.add_parser("watch", help="follow a daemon's events and status")
    p.add_argument("--station", default="sim1")
    p.add_argument("--connect", action="append", help="Zenoh endpoint of the daemon (default tcp/127.0.0.1:7448)")
    p.add_argument("--client", action="store_true", help="connect as a Zenoh client (through a router)")
    p.add_argument("--zenoh-config", type=Path, help="a Zenoh JSON5 config (credentials, TLS) applied first")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: until Ctrl-C)")
    p.set_defaults(func=cmd_watch)

    p = sub.add_parser("characterize", help="characterise the piezo motors and save the result")
    p.add_argument("--config", type=Path, help="simulation TOML (default: built-in defaults)")
    p.add_argument("--out", type=Path, required=True, help="where to save the characterisation (JSON)")
    p.add_argument("--repetitions", type=int, default=50, help="pulses per voltage and axis (paper: 50, 200)")
    p.add_argument("--seed", type=int, help="simulator seed")
    p.add_argument("--plots", type=Path, help="directory for the histogram and voltage plots (PNG)")
    p.set_defaults(func=cmd_characterize)

    p = sub.add_parser("version", help="print the version")
    p.set_defaults(func=lambda a: print(f"nanoalign {__version__}") or 0)

    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except NanoalignError as exc:
        print(f"nanoalign: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
