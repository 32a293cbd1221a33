"""The ``nanoalign`` command line.

    nanoalign demo                      run the simulated stage process and exercise it over Zenoh
    nanoalign stage --config FILE       serve the simulated stage on Zenoh until SIGTERM/SIGINT
    nanoalign characterize --out F     characterise the motors (Section 3.1), save a Table 1-like file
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


def cmd_characterize(args: argparse.Namespace) -> int:
    from daemon.io.calibration import run_characterize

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
