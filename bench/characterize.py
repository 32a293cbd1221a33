"""Characterisation (Section 3.1) on the simulated stage: Table 1 reproduced, side by side.

    .venv/bin/python bench/characterize.py [--repetitions 200] [--seeds 5] [--stall 0.2]
        [--plots DIR] [--out FILE]

For each seed, the paper's procedure (Table 1's voltages, ``repetitions`` pulses each, per axis
and direction) runs in lock-step on a fresh simulated stage with the paper's profile. Printed per
row: the paper's mean and SD, the measured mean and SD (the first seed's run), and over all seeds
the z-scores (measured − paper) / standard error, whose spread should be about 1 if the
estimate is unbiased and its standard errors honest. Also the stall fraction against the
simulator's configured stall chance, and the run time.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon.control.characterize import CharacterizationPlan, CharacterizationPlanner  # noqa: E402
from daemon.procedures import CharacterizeProcedure, run_procedure  # noqa: E402
from daemon.paper import TABLE1  # noqa: E402
from daemon.sim import SimulatedStage  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repetitions", type=int, default=200, help="pulses per voltage (paper: 50 and 200)")
    ap.add_argument("--seeds", type=int, default=5, help="independent runs for the z-scores")
    ap.add_argument("--stall", type=float, default=None, help="override the simulator's stall probability")
    ap.add_argument("--plots", type=Path, default=None, help="write the first run's PNG plots here")
    ap.add_argument("--out", type=Path, default=None, help="save the first run's characterisation here")
    args = ap.parse_args(argv)

    config = None
    if args.stall is not None:
        config = {"stage": {a: {"stall_probability": args.stall} for a in ("x", "y")}}
    plan = CharacterizationPlan(repetitions=args.repetitions)
    results, times, stages = [], [], []
    for seed in range(args.seeds):
        stage = SimulatedStage.from_config(config, seed=seed)
        t0 = time.perf_counter()
        results.append(run_procedure(stage, CharacterizeProcedure(CharacterizationPlanner(plan, stage.um_per_count))).artifact)
        times.append(time.perf_counter() - t0)
        stages.append(stage)

    first = results[0]
    n = args.repetitions
    print(f"Characterisation on the simulated stage: {n} pulses per voltage, {args.seeds} seeds, "
          f"stall probability {stages[0].config.stage.x.stall_probability:g} at the smallest |v|")
    print(f"run time per characterisation: {np.mean(times) * 1e3:.0f} ms "
          f"({plan.recorded_pulses} recorded + {first.return_pulses} return pulses)\n")
    hdr = (f"{'axis':>4} {'V':>6} | {'paper μ':>8} {'meas μ':>8} {'z(μ)':>12} | {'paper σ':>7} {'meas σ':>7} "
           f"{'z(σ)':>12} | {'95 % range (meas)':>18} | {'stall':>5} {'true':>5} | {'raw μ':>8} {'raw σ':>6}")
    print(hdr)
    print("-" * len(hdr))
    all_zm, all_zs = [], []
    for axis in ("x", "y"):
        for row in first.stats[axis]:
            mean_p, sd_p = TABLE1[axis][row.voltage]
            zm = [(r.row(axis, row.voltage).mean_um - mean_p) / (sd_p / math.sqrt(n)) for r in results]
            zs = [(r.row(axis, row.voltage).sd_um - sd_p) / (sd_p / math.sqrt(2 * (n - 1))) for r in results]
            all_zm += zm
            all_zs += zs
            p_true = stages[0].step_stats(0 if axis == "x" else 1, row.voltage)[2]
            print(
                f"{axis:>4} {row.voltage:+6.2f} | {mean_p:+8.3f} {row.mean_um:+8.3f} {np.mean(zm):+5.1f}±{np.std(zm):3.1f}  | "
                f"{sd_p:7.3f} {row.sd_um:7.3f} {np.mean(zs):+5.1f}±{np.std(zs):3.1f}  | "
                f"{row.low_um:+8.3f}…{row.high_um:+8.3f} | {row.stall_fraction:5.2f} {p_true:5.2f} | "
                f"{row.raw_mean_um:+8.3f} {row.raw_sd_um:6.3f}"
            )
    print(f"\nall rows and seeds: z(μ) mean {np.mean(all_zm):+.2f} SD {np.std(all_zm):.2f}; "
          f"z(σ) mean {np.mean(all_zs):+.2f} SD {np.std(all_zs):.2f}; "
          f"|z| > 3 in {np.mean(np.abs(all_zm) > 3) * 100:.1f} % (μ) / {np.mean(np.abs(all_zs) > 3) * 100:.1f} % (σ)")
    print("(z = (measured − Table 1) / normal-theory standard error, shown as mean±SD over seeds; "
          "rows with stalls have wider errors than normal theory)")
    if args.plots is not None:
        from daemon.io.characterize_plots import plot_characterization

        for p in plot_characterization(first, args.plots):
            print(f"plot: {p}")
    if args.out is not None:
        from daemon.io.calibration import save_characterization

        print(f"saved: {save_characterization(args.out, first, {'seed': 0, 'repetitions': n})}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
