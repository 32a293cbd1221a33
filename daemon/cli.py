"""The ``nanoalign`` command line.

    nanoalign demo                      run the simulated stage process and exercise it over Zenoh
    nanoalign stage --config FILE       serve the simulated stage on Zenoh until SIGTERM/SIGINT
    nanoalign version
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from daemon import __version__
from daemon.errors import NanoalignError



def _sim_config(args: argparse.Namespace):
    from daemon.io.config import merge
    from daemon.io.config import read_toml
    from daemon.sim.stage import load_sim_config

    raw = read_toml(args.config) if args.config else {}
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
    return load_sim_config(merge(raw, over))


def cmd_stage(args: argparse.Namespace) -> int:
    from daemon.io.zenoh_session import open_session
    from daemon.sim.process import StageProcess

    config = _sim_config(args)
    session = open_session(config.zenoh)
    proc = StageProcess(config, session)
    done = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        done.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    proc.start()
    print(f"nanoalign stage: station {config.station!r} up, zenoh {list(config.zenoh.listen) or 'loopback'}",
          flush=True)
    done.wait()
    proc.stop()
    session.close()
    print("nanoalign stage: stopped at 0 V", flush=True)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from daemon.demo import run_demo

    return run_demo(config_path=args.config, pulses=args.pulses)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="nanoalign", description="Nanometre alignment with vision and piezo motors")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("stage", help="serve the simulated stage and camera on Zenoh")
    p.add_argument("--config", type=Path, help="simulation TOML (default: built-in defaults, as in configs/sim.toml)")
    p.add_argument("--station", help="station name (overrides the config)")
    p.add_argument("--seed", type=int, help="random seed (overrides the config)")
    p.add_argument("--listen", action="append", help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", action="append", help="Zenoh endpoint to connect to")
    p.set_defaults(func=cmd_stage)

    p = sub.add_parser("demo", help="run the simulated stage process and measure it over Zenoh")
    p.add_argument("--config", type=Path, help="simulation TOML (default: built-in defaults)")
    p.add_argument("--pulses", type=int, default=40, help="pulses per voltage and direction")
    p.set_defaults(func=cmd_demo)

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
