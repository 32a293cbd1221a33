"""The machine's own wake-up lateness: a Python thread that does nothing but sleep to absolute
30 ms deadlines (``daemon.io.clock.Deadlines``), optionally under SCHED_FIFO. No interpreter
lock is shared, no network, no vision: what it sees late comes from the kernel, the virtual
machine or the CPU, not from the daemon. ``bench/deadlines.py`` runs it beside each arm.

    .venv/bin/python bench/wakeup.py --seconds 60 --fifo 49
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon.io.clock import Deadlines  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--fifo", type=int, default=0, help="SCHED_FIFO priority (0: normal)")
    ap.add_argument("--period-s", type=float, default=0.03)
    args = ap.parse_args()
    if args.fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
        except OSError as exc:
            print(f"SCHED_FIFO refused: {exc}", file=sys.stderr)
    d = Deadlines(args.period_s)
    d.start()
    late = []
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        late.append(d.wait() * 1e3)
    a = np.asarray(late)
    print(json.dumps({"ticks": len(a), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
                      "max_ms": float(a.max()), "over_0_5_ms": int((a > 0.5).sum()), "overruns": d.overruns,
                      "fifo": args.fifo}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
