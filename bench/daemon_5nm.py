"""±5 nm through the daemon itself: the daemon's loop in lock-step on the simulated stage.

    .venv/bin/python bench/daemon_5nm.py                  # 40 alignments per arm (~2-4 min, 2 cores)
    .venv/bin/python bench/daemon_5nm.py --alignments 200

``bench/alignment.py`` measures the controllers on a stage model; this runs the whole daemon
(``open_daemon`` with the in-process stage link: rendered frames, vision, the Kalman filter,
the supervisor, the procedures) with the ±5 nm settings of docs/benchmarks.md, one arm per
controller on the same stages and targets (common random numbers), and judges each alignment by
the simulator's ground truth. The belief controller's policy is solved once per arm at start
(seconds): that time is reported too.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon import paper  # noqa: E402
from daemon.control import identify_characteristic_matrix  # noqa: E402
from daemon.io.calibration import save_characteristic_matrix  # noqa: E402
from daemon.io.daemon_config import load_daemon_config  # noqa: E402
from daemon.loop import open_daemon  # noqa: E402
from daemon.sim.link import LockstepLink, run_lockstep  # noqa: E402
from daemon.sim.stage import load_sim_config  # noqa: E402

A = np.asarray(paper.TABLE4_CASE_I)
FIVE_NM = {"tolerance_um": 0.005, "margin_um": 0.0005, "vision_sd_um": 0.0014, "confidence": 0.99,
           "max_pulses": 400, "adapt_gain": False}


class Quiet:
    """A recorder that keeps nothing (the loop's record phase still runs)."""

    def log_static(self, record) -> None:
        pass

    def wants_image(self) -> bool:
        return False

    def log_tick(self, record) -> None:
        pass

    def close(self, timeout_s: float = 5.0) -> None:
        pass


def run_arm(controller: str, n: int, seed: int, work: Path) -> dict:
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
    save_characteristic_matrix(work / "m.json", identify_characteristic_matrix(moves, moves @ A.T))
    rng = np.random.default_rng(seed)
    link = LockstepLink(load_sim_config({}), seed=seed)
    cfg, _ = load_daemon_config(None, {"calibration": {"matrix_file": str(work / "m.json"), "characterization_file": ""},
                                       "align": {"controller": controller, **FIVE_NM}})
    t0 = time.perf_counter()
    d = open_daemon(cfg, None, stage=link, recorder=Quiet(), clock=link.clock.now, wall_ns=link.clock.wall_ns)
    start_s = time.perf_counter() - t0
    run_lockstep(d, link, 5)
    errors, pulses, ticks, ended = [], [], [], []
    for _ in range(n):
        # ±0.5 µm from where the mark is (the last alignment's end): a random walk that stays in view
        target = np.asarray(link.stage.truth().mark_center_px) + A @ rng.uniform(-0.5, 0.5, 2)
        d.submit("align", json.dumps({"target_px": target.tolist()}).encode())
        t_before = d.status().tick
        run_lockstep(d, link, 5000, until=lambda d: d.mode != "aligning" and d.last_result.get("op") == "align")
        r = d.last_result
        ended.append(bool(r.get("success")))
        if d.mode == "fault":
            d.submit("reset")
            run_lockstep(d, link, 3)
        truth = np.asarray(link.stage.truth().mark_center_px)
        errors.append(np.linalg.solve(A, target - truth) * 1e3)
        pulses.append(r.get("pulses") or 0)
        ticks.append(d.status().tick - t_before)
    d.shutdown()
    e = np.abs(np.asarray(errors))
    within = np.all(e <= 5.0, axis=1)
    return {"controller": controller, "n": n, "start_s": start_s, "success": float(np.mean(ended)),
            "true_5nm": float(np.mean(within)), "worst_nm": float(e.max()),
            "pulses_p50": float(np.median(pulses)), "pulses_p99": float(np.percentile(pulses, 99)),
            "ticks_p50": float(np.median(ticks))}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--alignments", type=int, default=40)
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--controllers", default="greedy,belief")
    args = p.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f} (2 cores); {args.alignments} alignments per arm, seed {args.seed}")
    print("| controller | daemon start (policy solve) | ended 'within tolerance' | TRULY within ±5 nm | worst | "
          "pulses p50 / p99 | ticks p50 |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for c in args.controllers.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            r = run_arm(c, args.alignments, args.seed, Path(tmp))
        print(f"| {c} | {r['start_s']:.1f} s | {r['success'] * 100:.1f} % | {r['true_5nm'] * 100:.1f} % | "
              f"{r['worst_nm']:.1f} nm | {r['pulses_p50']:.0f} / {r['pulses_p99']:.0f} | {r['ticks_p50']:.0f} |",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
