"""The ``nanoalign`` command line.

    nanoalign demo                      stage process + daemon: home, identify, align, over Zenoh
    nanoalign daemon --config FILE      run the control daemon until SIGTERM/SIGINT
    nanoalign ctl OP [--target X Y]     send a request to a daemon (status, home, identify, align, ...)
    nanoalign watch                     follow a daemon's events and status
    nanoalign stage --config FILE       serve a station's stage (drivers from the TOML) until SIGTERM/SIGINT
    nanoalign conformance --station S   check a running stage process against docs/protocol.md
    nanoalign characterize --out F     characterise the motors on the simulator, save a Table 1-like file
    nanoalign replay RUN.rrd            re-run a recording through the control code, compare every command
    nanoalign router --listen EP        a Zenoh router for a fleet of stations (docs/fleet.md)
    nanoalign fleet [--watch]           list every live station through a router
    nanoalign version | --version
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

from daemon import __version__
from daemon.errors import CalibrationError, NanoalignError, RequestRefused
from daemon.io.stop_signals import on_stop_signals, wait_stop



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
        done = on_stop_signals()
        server.start()
    except BaseException:
        session.close()
        raise
    print(f"nanoalign stage: station {config.station!r} up (motion {config.motion.driver}, "
          f"camera {config.camera.driver}), zenoh {list(config.zenoh.listen) or 'loopback'}", flush=True)
    wait_stop(done)
    server.stop()
    session.close()
    print("nanoalign stage: stopped at 0 V", flush=True)
    return 0


def cmd_conformance(args: argparse.Namespace) -> int:
    from daemon.stage.conformance import run_conformance_cli

    return run_conformance_cli(args)


def _describe_matrix(path: str) -> str:
    import time as _time

    if not path:
        return "none (calibration.matrix_file is empty: identify keeps it in memory only)"
    p = Path(path)
    if not p.exists():
        return f"{p} (none yet: run `nanoalign ctl identify`)"
    age_s = max(0.0, _time.time() - p.stat().st_mtime)
    age = (f"{age_s / 86400:.1f} days" if age_s >= 2 * 86400 else f"{age_s / 3600:.1f} h" if age_s >= 3600
           else f"{age_s / 60:.0f} min")
    return f"{p} (identified {age} ago)"


class _DroppingStream:
    """stdout for a long-running process whose reader may go away (a parent that died, a closed
    pipe): a failed write is dropped instead of raising in the middle of a shutdown, which
    then never reaches its end (0 V, the recording's footer) and leaves the process hanging."""

    def __init__(self, stream) -> None:
        self._stream = stream
        self.broken = False

    def write(self, text: str) -> int:
        if not self.broken:
            try:
                return self._stream.write(text)
            except (BrokenPipeError, OSError, ValueError):
                self.broken = True
        return len(text)

    def flush(self) -> None:
        if not self.broken:
            try:
                self._stream.flush()
            except (BrokenPipeError, OSError, ValueError):
                self.broken = True

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def cmd_daemon(args: argparse.Namespace) -> int:
    from daemon.io.daemon_config import load_daemon_config, resolve_state_paths
    from daemon.io.systemd import log_line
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
        rec["path"] = str(Path(args.record).absolute())
    if args.serve_rerun:
        rec.update(serve_grpc=True, grpc_port=args.serve_rerun)
    if rec:
        over["recording"] = rec
    if args.state_dir:
        over["calibration"] = {"state_dir": str(args.state_dir)}
    config, text = load_daemon_config(args.config, over)
    config = resolve_state_paths(config)
    sys.stdout = _DroppingStream(sys.stdout)  # type: ignore[assignment]
    sys.setswitchinterval(config.switch_interval_s)
    from daemon.io.memory import set_arena_max

    set_arena_max(config.realtime.malloc_arena_max)  # before Zenoh's and Rerun's threads exist
    if os.environ.get("NANOALIGN_MEMWATCH"):  # diagnostics of the process's memory (docs/reliability.md)
        from daemon.io.memory import watch

        watch(os.environ["NANOALIGN_MEMWATCH"], float(os.environ.get("NANOALIGN_MEMWATCH_S", "60")))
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

    on_stop_signals(d.request_stop)  # the loop's main thread returns to the interpreter every tick
    cal = config.calibration
    z = config.zenoh
    log_line("info", f"nanoalign daemon: station {config.station!r}, period {config.period_s * 1e3:.0f} ms, "
                     f"controller {config.align.controller} (nanoalign {__version__})")
    log_line("info", f"  operators: listening on {', '.join(z.listen) or 'loopback, an ephemeral port'}"
                     f"{' (Zenoh config ' + str(Path(z.config_file).absolute()) + ')' if z.config_file else ''}; "
                     f"stage at {', '.join(z.connect) or '(scouting)'}")
    if recorder is not None:
        where = [f"file {recorder.path}"] if recorder.path else []
        if recorder.grpc_uri:
            where.append(f"live viewer: rerun --connect {recorder.grpc_uri}")
        log_line("info", "  recording: " + "; ".join(where))
    else:
        log_line("info", "  recording: off (--record FILE or [recording] path)")
    log_line("info", f"  state:     {cal.state_dir}")
    log_line("info", f"  matrix:    {_describe_matrix(cal.matrix_file)}")
    ch = cal.characterization_file
    log_line("info", f"  steps:     {ch + ' (characterised)' if ch and Path(ch).exists() else 'Table 1 of the paper (run `nanoalign ctl characterize` to measure this stage)'}")
    try:
        d.run()
    finally:
        d.shutdown()
        session.close()
    log_line("info", "nanoalign daemon: stopped, stage commanded to 0 V"
             + (f", recording closed: {recorder.path}" if recorder and recorder.path else ""))
    return 0


def _make_recorder(config):
    from daemon.io.recording import Recorder

    rec = Recorder(config.recording, station=config.station)
    return rec if rec.active else None


def _station(args: argparse.Namespace):
    from daemon.client import Station

    return Station.connect(args.station, args.connect or ["tcp/127.0.0.1:7448"], zenoh_config=args.zenoh_config,
                           client_mode=args.client)


def cmd_ctl(args: argparse.Namespace) -> int:
    import json

    from daemon.io.ctl import ProgressPrinter, format_result, format_status

    station = _station(args)
    try:
        if args.op == "status":
            st = station.status_raw(timeout_s=args.timeout)
            print(json.dumps(st, indent=2) if args.json else "\n".join(format_status(st)))
            return 0
        body = None
        if args.target:
            body = {"target_px": list(args.target)}
        if args.repetitions is not None:
            body = {"repetitions": args.repetitions}
        if args.reason is not None:
            body = {"reason": args.reason}
        try:
            reply = station.request(args.op, body, timeout_s=args.timeout)
        except RequestRefused as exc:
            if args.json:  # the daemon's JSON on stdout, for scripts; the line on stderr as ever
                print(json.dumps(exc.reply, indent=2), flush=True)
            raise
        procedure = args.op in ("home", "identify", "characterize", "align")
        if not (args.wait and procedure):
            if args.json:
                print(json.dumps(reply, indent=2))
            else:
                what = {"stop": "stopped: 0 V" + (f" ({reply['reason']})" if reply.get("reason") else "")
                        + (f"; ignored: {reply['ignored']}" if reply.get("ignored") else ""),
                        "reset": "fault cleared", "target": f"target set to {body and body.get('target_px')} px"}
                print(f"{args.op}: accepted (request {reply.get('request')})"
                      + (f"; {what[args.op]}" if args.op in what else
                         f"; follow it with `nanoalign watch --station {args.station}` or add --wait SECONDS"))
            return 0
        printer = None if args.json or args.quiet else ProgressPrinter(sys.stderr)
        if printer is not None:
            print(f"{args.op}: accepted (request {reply['request']}), waiting up to {args.wait:g} s", file=sys.stderr)
        try:
            result = station.wait_result(reply["request"], timeout_s=args.wait, op=args.op,
                                         on_progress=printer, progress_every_s=1.0)
        finally:
            if printer is not None:
                printer.end()
        if args.json:
            st = station._status or {}
            print(json.dumps({"mode": st.get("mode"), "fault": st.get("fault"), "last_result": result.raw}, indent=2))
        else:
            print("\n".join(format_result(result)))
            st = station._status or {}
            if st.get("mode") == "fault":
                print(f"daemon in fault: {st.get('fault')} (clear it with `nanoalign ctl reset`)")
        return 0 if result.success else 1
    finally:
        station.close()


def cmd_watch(args: argparse.Namespace) -> int:
    """Print the daemon's events (and a status line per second) until Ctrl-C or --seconds; say
    once per silence when the daemon is lost, and when it is back."""
    import json
    import time

    from daemon.client import parse_event
    from daemon.io.ctl import SilenceWatch, format_event, format_status_line

    station = _station(args)
    last = {"t": 0.0}
    heard = threading.Event()
    silence = SilenceWatch(args.timeout)
    where = f"station {args.station!r} at {', '.join(args.connect or ['tcp/127.0.0.1:7448'])}"

    def on_event(sample) -> None:
        try:
            print(format_event(parse_event(json.loads(sample.payload.to_bytes()))), flush=True)
        except (ValueError, TypeError):
            pass

    def on_status(sample) -> None:
        heard.set()
        back = silence.heard()
        if back is not None:
            print(f"[info ] daemon on {where} is back (silent for {back:.0f} s)", flush=True)
        now = time.monotonic()
        if now - last["t"] < args.every:
            return
        last["t"] = now
        try:
            st = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        print("        " + format_status_line(st), flush=True)

    def answers() -> bool:  # a daemon that publishes its status rarely still answers a query
        try:
            station.status_raw(timeout_s=1.0)
        except NanoalignError:
            return False
        silence.heard()
        return True

    subs = [station.session.declare_subscriber(station.keys.daemon_event, on_event),
            station.session.declare_subscriber(station.keys.daemon_status, on_status)]
    done = on_stop_signals()
    try:
        if not heard.wait(args.timeout) and not answers():
            print(f"nanoalign watch: no daemon on {where} (nothing heard for {args.timeout:g} s): "
                  f"is it running (`systemctl status nanoalign`), with this station name and port?",
                  file=sys.stderr)
            return 2
        end = time.monotonic() + args.seconds if args.seconds > 0 else float("inf")
        while not done.wait(min(max(0.05, min(0.5, args.timeout / 4)), max(0.0, end - time.monotonic()))):
            if time.monotonic() >= end:
                break
            if silence.check() and not answers():
                print(f"[warn ] no daemon on {where}: nothing heard for {args.timeout:g} s (stopped, crashed, "
                      f"or unreachable); still watching", flush=True)
    finally:
        for sub_ in subs:
            sub_.undeclare()
        station.close()
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from daemon.demo import run_demo

    return run_demo(config_path=args.config, workdir=args.workdir, record=not args.no_record)


def cmd_characterize(args: argparse.Namespace) -> int:

    result = run_characterize(args.config, args.out, repetitions=args.repetitions, seed=args.seed,
                              plots_dir=args.plots)
    from daemon import paper

    print("displacement per pulse, measured here and in the paper's Table 1 (µm per 30 ms pulse):")
    print(f"  {'axis':4} {'V':>6} {'n':>4} {'mean µm':>9} {'SD µm':>7} {'95 % range µm':>18} {'stall':>6}"
          f"   {'Table 1 mean':>12} {'SD':>6}")
    for axis in result.axes:
        for r in result.stats[axis]:
            ref = paper.TABLE1[axis].get(round(r.voltage, 6))
            ref_s = f"{ref[0]:+12.3f} {ref[1]:6.3f}" if ref else f"{'':>12} {'':>6}"
            lo, hi = r.mean_um - 1.96 * r.sd_um, r.mean_um + 1.96 * r.sd_um
            print(f"  {axis:4} {r.voltage:+6.2f} {r.n:4d} {r.mean_um:+9.3f} {r.sd_um:7.3f} "
                  f"{lo:+8.3f} … {hi:+7.3f} {r.stall_fraction:6.2f}   {ref_s}")
    for line in rule_table_lines(result):
        print(line)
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
    done = on_stop_signals()
    fleet = Fleet(session)
    try:
        wait_stop(done, args.settle)  # the liveliness tokens alive now arrive within a few ms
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


def rule_table_lines(result) -> list[str]:
    """The rule table derived from a characterisation, next to the paper's Table 2."""
    from daemon import paper
    from daemon.errors import ConfigError

    lines = ["rule table derived from these steps (thresholds P µm, voltages V), next to the paper's Table 2:"]
    for axis in result.axes:
        try:
            t = result.to_rule_table(axis)
        except (ConfigError, KeyError):
            lines.append(f"  {axis}: no rule table: the thresholds these steps give are not increasing "
                         f"(too few repetitions? try --repetitions 50)")
            continue
        ref_p, ref_v = paper.TABLE2_THRESHOLDS_UM.get(axis), paper.TABLE2_VOLTAGES.get(axis)
        lines.append(f"  {axis}  {'':9}" + "".join(f"{f'P{i}':>8}" for i in range(1, 9)))
        lines.append(f"     {'derived':9}" + "".join(f"{p:+8.3f}" for p in t.thresholds_um))
        if ref_p:
            lines.append(f"     {'Table 2':9}" + "".join(f"{p:+8.3f}" for p in ref_p))
        lines.append(f"     {'':9}" + "".join(f"{f'V{i}':>8}" for i in range(1, 9)) + f"   below P1 / above P8")
        lines.append(f"     {'derived':9}" + "".join(f"{v:+8.2f}" for v in t.voltages)
                     + f"   {t.below_v:+.2f} / {t.above_v:+.2f} V")
        if ref_v:
            lines.append(f"     {'Table 2':9}" + "".join(f"{v:+8.2f}" for v in ref_v)
                         + f"   {paper.TABLE2_BELOW_P1_V:+.2f} / {paper.TABLE2_ABOVE_P8_V:+.2f} V")
    return lines


def _friendly(exc: NanoalignError) -> tuple[str, int]:
    """The message and exit code for an error (a busy port: which one and what to do)."""
    import re

    from daemon.errors import ConfigError
    from daemon.io.systemd import EXIT_CONFIG, EXIT_TEMPFAIL

    text = str(exc)
    m = re.search(r"bound to (\S+?):? \[.*?Address already in use", text) or re.search(
        r"(\S+:\d+)\S*: Address already in use", text)
    if "Address already in use" in text:
        where = m.group(1) if m else "its port"
        return (f"cannot listen on {where}: the address is already in use. Another nanoalign process (or another "
                f"program) listens there: stop it (see `ss -ltnp | grep {where.rsplit(':', 1)[-1]}`), or choose "
                f"another port with --listen tcp/127.0.0.1:PORT (operators then use --connect with that port)",
                EXIT_TEMPFAIL)
    # Zenoh's messages carry the Rust source locations of the library: not for people
    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", text)
    text = re.sub(r"with ZenohConfig\(.*?\): ", "", text)
    return text, EXIT_CONFIG if isinstance(exc, ConfigError) else 2


def main(argv: list[str] | None = None) -> int:
    from daemon.io.messages import API_OPS

    parser = argparse.ArgumentParser(prog="nanoalign", description="Nanometre alignment with vision and piezo motors")
    parser.add_argument("--version", action="version", version=f"nanoalign {__version__}")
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
    p.add_argument("--state-dir", type=Path,
                   help="where the calibration files live (default: $STATE_DIRECTORY, else ~/.local/state/nanoalign/STATION)")
    p.set_defaults(func=cmd_daemon)

    p = sub.add_parser("ctl", help="send a request to a running daemon")
    p.add_argument("op", choices=API_OPS)
    p.add_argument("--repetitions", type=int, help="characterize: recorded pulses per voltage and axis")
    p.add_argument("--target", type=float, nargs=2, metavar=("X_PX", "Y_PX"), help="target point in image px")
    p.add_argument("--reason", help="stop: why (kept in the result, the event and the audit log)")
    p.add_argument("--station", default="sim1")
    p.add_argument("--connect", action="append", help="Zenoh endpoint of the daemon (default tcp/127.0.0.1:7448)")
    p.add_argument("--client", action="store_true", help="connect as a Zenoh client (through a router)")
    p.add_argument("--zenoh-config", type=Path, help="a Zenoh JSON5 config (credentials, TLS) applied first")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the reply")
    p.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                   help="home/identify/characterize/align: wait up to this long for the end, showing progress")
    p.add_argument("--json", action="store_true", help="print the daemon's JSON (for scripts) instead of text")
    p.add_argument("--quiet", action="store_true", help="with --wait: no progress lines, only the result")
    p.set_defaults(func=cmd_ctl)

    p = sub.add_parser("watch", help="follow a daemon's events and status")
    p.add_argument("--station", default="sim1")
    p.add_argument("--connect", action="append", help="Zenoh endpoint of the daemon (default tcp/127.0.0.1:7448)")
    p.add_argument("--client", action="store_true", help="connect as a Zenoh client (through a router)")
    p.add_argument("--zenoh-config", type=Path, help="a Zenoh JSON5 config (credentials, TLS) applied first")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: until Ctrl-C)")
    p.add_argument("--timeout", type=float, default=5.0, help="give up when no daemon is heard for this long (s)")
    p.add_argument("--every", type=float, default=1.0, help="seconds between status lines")
    p.set_defaults(func=cmd_watch)

    p = sub.add_parser("characterize", help="characterise the simulated piezo motors in-process and save the result")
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
        text, code = _friendly(exc)
        print(f"nanoalign {args.command}: error: {text}", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        print(f"nanoalign {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
