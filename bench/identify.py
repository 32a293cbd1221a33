"""Characteristic-matrix search (Section 4) on the simulated stage: error per element.

    .venv/bin/python bench/identify.py [--seeds 10] [--frames 1]

For each true matrix (Table 4 Case I and II), each move pattern and each seed, the search runs
in lock-step on a fresh simulated stage: position to every point of the pattern with the paper's
rule table (coarse 50 nm tolerance: the moves are what the encoder says they were), measure the
mark with ``daemon.vision.find_fiducial`` on the rendered frame, identify A by least squares.

Printed per (matrix, pattern): the worst and the RMS over seeds of each element's error, as a
fraction of |A|max (the 0.1 % criterion; relative to the 0.00076 off-diagonal itself the
criterion would ask for 8e-7 px/µm), the condition numbers of A and of the moves, the fit
residual, pulses and run time per search.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon.control.alignment import IdentificationStepper, paper_positioner_factory  # noqa: E402
from daemon.procedures import IdentifyProcedure, run_procedure  # noqa: E402
from daemon.control.characteristic import default_move_pattern  # noqa: E402
from daemon.paper import TABLE4_CASE_I, TABLE4_CASE_II  # noqa: E402
from daemon.sim import SimulatedStage  # noqa: E402
from daemon.vision import find_fiducial  # noqa: E402

PATTERNS = {
    "axes 5 µm (4 moves)": default_move_pattern(sizes_um=(5.0,), diagonals=False),
    "axes+diag 2/5/10 µm (24)": default_move_pattern(sizes_um=(2.0, 5.0, 10.0)),
    "axes+diag 5/10/20 µm (24, default)": default_move_pattern(),
    "axes+diag 10/20/30 µm (24)": default_move_pattern(sizes_um=(10.0, 20.0, 30.0)),
}
MATRICES = {"Case I": np.array(TABLE4_CASE_I), "Case II": np.array(TABLE4_CASE_II)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--frames", type=int, default=1, help="frames averaged per point")
    args = ap.parse_args(argv)
    t_all = time.perf_counter()
    print(f"Characteristic-matrix search on the simulated stage, vision on rendered frames, "
          f"{args.seeds} seeds, {args.frames} frame(s) per point")
    print("element errors as a fraction of |A|max, order [a b; c d]\n")
    hdr = (f"{'matrix':8} {'pattern':36} | {'worst |err| per element':34} | {'RMS err':>8} | {'cond A':>6} "
           f"{'cond C':>6} | {'resid px':>8} | {'pulses':>6} {'s/search':>8} | {'≤0.1 %':>6}")
    print(hdr)
    print("-" * len(hdr))
    for mname, a_true in MATRICES.items():
        for pname, moves in PATTERNS.items():
            errs, conds, mconds, resid, pulses, times = [], [], [], [], [], []
            for seed in range(args.seeds):
                stage = SimulatedStage.from_config(
                    {"camera": {"image_from_stage": a_true.tolist()}}, seed=1000 + seed
                )
                stepper = IdentificationStepper(paper_positioner_factory(0.05), moves, frames_per_point=args.frames)
                t0 = time.perf_counter()
                r = run_procedure(stage, IdentifyProcedure(stepper), find_fiducial)
                if r.artifact is None:
                    raise SystemExit(r.reason)
                times.append(time.perf_counter() - t0)
                errs.append((r.artifact.matrix - a_true) / np.abs(a_true).max())
                conds.append(r.artifact.condition_number)
                mconds.append(r.artifact.moves_condition_number)
                resid.append(r.artifact.residual_rms_px)
                pulses.append(r.result["pulses"])
            e = np.abs(np.asarray(errs))
            worst = e.max(axis=0).ravel()
            rms = np.sqrt(np.mean(np.asarray(errs) ** 2))
            ok = np.mean(e.reshape(len(errs), -1).max(axis=1) <= 1e-3) * 100
            print(
                f"{mname:8} {pname:36} | " + " ".join(f"{w * 100:7.4f}%" for w in worst)
                + f" | {rms * 100:7.4f}% | {np.mean(conds):6.3f} {np.mean(mconds):6.2f} | {np.mean(resid):8.4f} | "
                f"{np.mean(pulses):6.0f} {np.mean(times):8.2f} | {ok:5.0f}%"
            )
    print(f"\ntrue cond A: Case I {np.linalg.cond(MATRICES['Case I']):.4f}, Case II {np.linalg.cond(MATRICES['Case II']):.4f}")
    print(f"total run time {time.perf_counter() - t_all:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
