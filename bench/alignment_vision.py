"""Alignment benchmark with REAL vision: rendered frames, find_fiducial, an identified matrix.

    .venv/bin/python bench/alignment_vision.py                      # default (~3-4 min, 2 cores)
    .venv/bin/python bench/alignment_vision.py --trials 1000 --trials-wide 500

The end-to-end counterpart of ``bench/alignment.py`` (which simulates the camera as truth plus
2 nm of Gaussian noise). Here every measurement is a rendered 768 x 494 frame of the simulated
camera (``SimulatedStage.frame()``) passed through ``daemon.vision.find_fiducial``; the
characteristic matrix is IDENTIFIED once per seed and camera condition
(``IdentifyProcedure`` + ``run_procedure``, the daemon's settings: Table 2 positioning
to 50 nm, 2 frames per point, the default 24-move pattern), never the true one; the alignment is
``AlignProcedure`` + ``run_procedure`` with positioners from
``daemon.control.factory.make_positioner_factory`` built exactly as the daemon builds them
(tolerance − margin, stop source, confidence, vision SD, online gain).

Success is ground truth: the TRUE final error, A_true⁻¹ · (target_px − true mark centre), within
the tolerance on both axes (A_true: the simulator camera's ``image_from_stage``).

Work is split into blocks (condition, seed). Each block builds one stage, identifies the matrix
once, then runs every arm on an identical copy of that stage with the same targets (common random
numbers: the arms differ only by the controller). Blocks are independent and reduced in order, so
the figures do not depend on the number of workers; the same seed gives the same figures.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon import paper  # noqa: E402
from daemon.control import (  # noqa: E402
    AlignmentConfig,
    AlignmentStepper,
    IdentificationStepper,
    StepModel,
    paper_positioner_factory,
)
from daemon.procedures import AlignProcedure, IdentifyProcedure, Pulse, run_procedure  # noqa: E402
from daemon.control.factory import make_positioner_factory  # noqa: E402
from daemon.sim import SimulatedStage  # noqa: E402
from daemon.vision import find_fiducial  # noqa: E402

#: (name, controller, stop_on)
ARMS = (
    ("paper/encoder", "paper", "encoder"),
    ("paper/fused", "paper", "estimate"),
    ("greedy/fused", "greedy", "estimate"),
    ("dp/fused", "dp", "estimate"),
    ("belief/fused", "belief", "estimate"),  # for the fine tolerances: on request
)
DEFAULT_ARMS = ("paper/encoder", "paper/fused", "greedy/fused", "dp/fused")
TOLERANCES_UM = (0.020, 0.010, 0.005)
CONDITIONS = {
    "default": {},  # read noise 2 + shot noise, blur 1 px
    "noise5-blur2": {"camera": {"read_noise": 5.0, "blur_sigma_px": 2.0}},
}
#: the stage is teleported within ±this of its reference before each trial (random scale phase)
PLACE_UM = 2.0


@dataclass(frozen=True)
class Settings:
    margin_um: float
    confidence: dict  # tolerance_um -> per-axis stop confidence
    vision_sd_um: float
    adapt_gain: bool
    frames_per_measurement: int
    identify_frames: int
    max_iterations: int
    max_pulses: int
    positioning_max_pulses: int
    models: str  # "sim" (perfect characterisation of the simulated stage) or "paper" (Table 1)


# -- set-up, per process ------------------------------------------------------------------------
_FACTORIES: dict = {}


def step_models(stage: SimulatedStage, kind: str) -> tuple[StepModel, StepModel]:
    if kind == "paper":
        return StepModel.paper("x"), StepModel.paper("y")
    cfg = stage.config.stage
    return tuple(  # type: ignore[return-value]
        StepModel.from_table([(v, m, s, stage.step_stats(i, v)[2]) for v, m, s in ax.profile], axis=name)
        for i, (name, ax) in enumerate((("x", cfg.x), ("y", cfg.y)))
    )


def factory_for(controller: str, stop_on: str, tol_um: float, models, settings: Settings):
    """The daemon's positioner factory; cached (the DP policy is solved once per tolerance)."""
    key = (controller, stop_on, tol_um, tuple(m.rows() for m in models), settings.margin_um,
           settings.confidence[tol_um], settings.vision_sd_um, settings.adapt_gain)
    if key not in _FACTORIES:
        _FACTORIES[key] = make_positioner_factory(
            controller, models, tol_um - settings.margin_um, stop_on=stop_on,
            confidence=settings.confidence[tol_um], vision_sd_um=settings.vision_sd_um,
            adapt_gain=settings.adapt_gain,
        )
    return _FACTORIES[key]


class Timed:
    """The stage's ``frame`` and the vision call, timed and counted."""

    def __init__(self, stage: SimulatedStage):
        self.stage = stage
        self.render_s = 0.0
        self.vision_s = 0.0
        self.frames = 0

    # the lock-step runners call only read, pulse and frame
    def read(self):
        return self.stage.read()

    def pulse(self, vx: float, vy: float):
        return self.stage.pulse(vx, vy)

    def frame(self):
        t0 = time.perf_counter()
        out = self.stage.frame()
        self.render_s += time.perf_counter() - t0
        return out

    def locate(self, image):
        t0 = time.perf_counter()
        out = find_fiducial(image)
        self.vision_s += time.perf_counter() - t0
        self.frames += 1
        return out


def align_once(stage: Timed, matrix, a_true: np.ndarray, offset_um: np.ndarray, factory, tol_um: float, settings: Settings) -> dict:
    """One alignment: the target is the mark's true centre moved by A_true · offset."""
    target_px = np.asarray(stage.stage.truth().mark_center_px) + a_true @ offset_um
    cfg = AlignmentConfig(
        tolerance_um=tol_um, margin_um=settings.margin_um, max_iterations=settings.max_iterations,
        max_pulses=settings.max_pulses, positioning_max_pulses=settings.positioning_max_pulses,
        frames_per_measurement=settings.frames_per_measurement,
    )
    stepper = AlignmentStepper(matrix, target_px, factory, cfg, um_per_count=stage.stage.um_per_count)
    counts = {"driven": 0, "holds": 0}

    def on_tick(_reading, _mark, out):
        if isinstance(out, Pulse):
            counts["holds" if (out.vx, out.vy) == (0.0, 0.0) else "driven"] += 1

    f0 = stage.frames
    r = run_procedure(stage, AlignProcedure(stepper), stage.locate, on_tick).artifact
    true_e = np.linalg.solve(a_true, target_px - np.asarray(stage.stage.truth().mark_center_px))
    # what the loop believed at its last measurement, and how far that was from the truth,
    # normalised by the covariance the vision reported (carried through the identified matrix)
    nees = np.nan
    belief = np.asarray(r.residual_um, dtype=float)
    if r.history:
        cov = matrix.stage_covariance_from_image(np.asarray(r.history[-1].measurement.covariance_px2))
        d = belief - true_e
        if np.all(np.isfinite(d)) and np.all(np.isfinite(cov)):
            nees = float(d @ np.linalg.solve(cov, d))
    return {
        "ok": bool(np.all(np.abs(true_e) <= tol_um + 1e-12)),
        "believed": bool(r.success),
        "reason": r.reason,
        "pulses": r.pulses,
        "driven": counts["driven"],
        "holds": counts["holds"],
        "frames": stage.frames - f0,
        "iterations": r.iterations,
        "err": true_e,
        "belief_err": belief - true_e,
        "nees": nees,
    }


def run_block(cond: str, cond_index: int, block: int, n_narrow: int, n_wide: int, t5_repeats: int, seed: int,
              settings: Settings, arms: tuple[str, ...], tolerances: tuple[float, ...]) -> dict:
    """One (condition, seed) block: identify once, then every arm on a copy of the same stage."""
    t_block = time.perf_counter()
    stage_seed = seed + 1000 * cond_index + block
    stage = SimulatedStage.from_config(CONDITIONS[cond], seed=stage_seed)
    a_true = np.asarray(stage.config.camera.image_from_stage, dtype=float)
    models = step_models(stage, settings.models)
    q = stage.um_per_count
    timed = Timed(stage)
    t0 = time.perf_counter()
    ident = run_procedure(
        timed,
        IdentifyProcedure(IdentificationStepper(paper_positioner_factory(0.05), frames_per_point=settings.identify_frames,
                                                um_per_count=q)),
        timed.locate,
    )
    if ident.artifact is None:
        raise SystemExit(ident.reason)
    ident_s = time.perf_counter() - t0
    matrix = ident.artifact
    out: dict = {
        "cond": cond, "block": block, "seed": stage_seed,
        "ident_err": np.asarray(matrix.matrix) - a_true,
        "ident_pulses": ident.result["pulses"], "ident_frames": timed.frames, "ident_s": ident_s,
        "ident_resid_px": matrix.residual_rms_px,
        "arms": {}, "table5": {},
    }
    base = copy.deepcopy(stage)  # the state after identification, shared by every arm
    arm_list = [a for a in ARMS if a[0] in arms]
    for ti, tol in enumerate(TOLERANCES_UM):
        if tol not in tolerances:
            continue
        for si, (start, n) in enumerate(((0.5, n_narrow), (5.0, n_wide))):
            if n == 0:
                continue
            rng = np.random.default_rng([seed, cond_index, block, ti, si])
            places = rng.uniform(-PLACE_UM, PLACE_UM, (n, 2))
            offsets = rng.uniform(-start, start, (n, 2))
            for name, controller, stop_on in arm_list:
                fac = factory_for(controller, stop_on, tol, models, settings)
                arm_stage = Timed(copy.deepcopy(base))
                rows = []
                for k in range(n):
                    arm_stage.stage.set_true_position(*places[k])
                    rows.append(align_once(arm_stage, matrix, a_true, offsets[k], fac, tol, settings))
                out["arms"][(name, tol, start)] = rows
                timed.render_s += arm_stage.render_s
                timed.vision_s += arm_stage.vision_s
                timed.frames += arm_stage.frames
    if t5_repeats:
        rng = np.random.default_rng([seed, cond_index, block, 99])
        places = rng.uniform(-PLACE_UM, PLACE_UM, (t5_repeats, 2))
        for name, controller, stop_on in arm_list:
            fac = factory_for(controller, stop_on, 0.020, models, settings)
            arm_stage = Timed(copy.deepcopy(base))
            for case, row in paper.TABLE5.items():
                rows = []
                for k in range(t5_repeats):
                    arm_stage.stage.set_true_position(*places[k])
                    # start offset = the error to correct (target − start), as in Table 5
                    rows.append(align_once(arm_stage, matrix, a_true, np.asarray(row["start_um"]), fac, 0.020, settings))
                out["table5"][(name, case)] = rows
            timed.render_s += arm_stage.render_s
            timed.vision_s += arm_stage.vision_s
            timed.frames += arm_stage.frames
    out["render_s"], out["vision_s"], out["frames"] = timed.render_s, timed.vision_s, timed.frames
    out["seconds"] = time.perf_counter() - t_block
    return out


# -- report ---------------------------------------------------------------------------------------
def _pct(x, p) -> float:
    return float(np.percentile(x, p)) if len(x) else float("nan")


def summarise(rows: list[dict]) -> dict:
    err = np.abs(np.array([r["err"] for r in rows])) * 1000  # nm, (n, 2)
    worst = err.max(axis=1)
    belief = np.array([r["belief_err"] for r in rows]) * 1000
    nees = np.array([r["nees"] for r in rows], dtype=float)
    reasons: dict[str, int] = {}
    for r in rows:
        if r["reason"] != "within tolerance":
            reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    return {
        "n": len(rows),
        "ok": np.mean([r["ok"] for r in rows]),
        "n_fail": int(sum(not r["ok"] for r in rows)),
        "believed": np.mean([r["believed"] for r in rows]),
        "believed_but_out": int(sum(r["believed"] and not r["ok"] for r in rows)),
        "driven": np.array([r["driven"] for r in rows]),
        "holds": np.array([r["holds"] for r in rows]),
        "frames": np.array([r["frames"] for r in rows]),
        "iterations": np.array([r["iterations"] for r in rows]),
        "err_nm": err.ravel(),
        "worst_nm": worst,
        "belief_sd_nm": belief.std(axis=0) if len(rows) > 1 else np.array([np.nan, np.nan]),
        "nees_mean": float(np.nanmean(nees)) if np.any(np.isfinite(nees)) else float("nan"),
        "reasons": reasons,
    }


def print_arm_table(title: str, keyed: dict) -> None:
    print(f"\n### {title}\n")
    print("| controller | tol | start | n | truly in | loop believed | driven p50 | p90 | p99 | holds mean | frames p50 | p90 "
          "| true \\|e\\| p50 nm | p99 | max | belief − truth SD x, y nm | e·Σ⁻¹·e |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for (name, tol, start), s in keyed.items():
        d, f, e = s["driven"], s["frames"], s["err_nm"]
        print(
            f"| {name} | {tol * 1000:.0f} nm | ±{start:g} µm | {s['n']} | {100 * s['ok']:.2f} % | {100 * s['believed']:.2f} % | "
            f"{np.median(d):.0f} | {_pct(d, 90):.0f} | {_pct(d, 99):.0f} | {s['holds'].mean():.2f} | "
            f"{np.median(f):.0f} | {_pct(f, 90):.0f} | {np.median(e):.1f} | {_pct(e, 99):.1f} | {e.max():.1f} | "
            f"{s['belief_sd_nm'][0]:.2f}, {s['belief_sd_nm'][1]:.2f} | {s['nees_mean']:.2f} |"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=100, help="alignments per arm, tolerance and condition from ±0.5 µm")
    ap.add_argument("--trials-wide", type=int, default=50, help="the same from ±5 µm")
    ap.add_argument("--table5-repeats", type=int, default=20, help="repeats of each worked case per arm and condition")
    ap.add_argument("--blocks", type=int, default=5, help="seeds (identifications) per condition; trials are split over them")
    ap.add_argument("--conditions", default=",".join(CONDITIONS), help="comma-separated, from: " + ", ".join(CONDITIONS))
    ap.add_argument("--arms", default=",".join(DEFAULT_ARMS), help="comma-separated, from: " + ", ".join(a[0] for a in ARMS))
    ap.add_argument("--tolerances-nm", default="20,10", help="comma-separated subset of 20,10,5")
    ap.add_argument("--margin-um", type=float, default=0.002, help="stop inside ±(tolerance − margin) (daemon default)")
    ap.add_argument("--confidence-20", type=float, default=0.995)
    ap.add_argument("--confidence-10", type=float, default=0.99)
    ap.add_argument("--confidence-5", type=float, default=0.99)
    ap.add_argument("--vision-sd-um", type=float, default=0.002, help="the factory's expected camera SD (daemon default)")
    ap.add_argument("--adapt-gain", action=argparse.BooleanOptionalAction, default=False,
                    help="online step-gain re-estimation (the daemon's default is on; off here, the stage does not drift)")
    ap.add_argument("--frames-per-measurement", type=int, default=2, help="(daemon default)")
    ap.add_argument("--identify-frames", type=int, default=2, help="frames per identification point (daemon: 2)")
    ap.add_argument("--max-iterations", type=int, default=10)
    ap.add_argument("--max-pulses", type=int, default=300)
    ap.add_argument("--positioning-max-pulses", type=int, default=60)
    ap.add_argument("--models", choices=("sim", "paper"), default="sim",
                    help="step models: the simulated stage's own profile and stall law (as bench/alignment.py), or Table 1")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--seed", type=int, default=2008)
    args = ap.parse_args(argv)
    conds = [c.strip() for c in args.conditions.split(",") if c.strip()]
    for c in conds:
        if c not in CONDITIONS:
            ap.error(f"condition {c!r}: expected one of {', '.join(CONDITIONS)}")

    arms = tuple(a.strip() for a in args.arms.split(",") if a.strip())
    for a in arms:
        if a not in [x[0] for x in ARMS]:
            ap.error(f"arm {a!r}: expected one of {', '.join(x[0] for x in ARMS)}")
    tolerances = tuple(t for t in TOLERANCES_UM if f"{t * 1000:.0f}" in args.tolerances_nm.split(","))
    settings = Settings(
        margin_um=args.margin_um,
        confidence={0.020: args.confidence_20, 0.010: args.confidence_10, 0.005: args.confidence_5},
        vision_sd_um=args.vision_sd_um,
        adapt_gain=args.adapt_gain,
        frames_per_measurement=args.frames_per_measurement,
        identify_frames=args.identify_frames,
        max_iterations=args.max_iterations,
        max_pulses=args.max_pulses,
        positioning_max_pulses=args.positioning_max_pulses,
        models=args.models,
    )

    def split(n: int, b: int) -> int:
        return n // args.blocks + (1 if b < n % args.blocks else 0)

    jobs = []
    for c in conds:
        ci = list(CONDITIONS).index(c)
        for b in range(args.blocks):
            jobs.append((c, ci, b, split(args.trials, b), split(args.trials_wide, b), split(args.table5_repeats, b), args.seed, settings,
                         arms, tolerances))

    t_start = time.perf_counter()
    if args.workers > 1:
        with ProcessPoolExecutor(max_workers=args.workers, mp_context=get_context("spawn")) as ex:
            results = list(ex.map(run_block, *zip(*jobs)))
    else:
        results = [run_block(*j) for j in jobs]
    wall = time.perf_counter() - t_start

    print(f"# Alignment with real vision (seed {args.seed}; {args.blocks} identifications per condition; margin "
          f"{args.margin_um * 1000:g} nm; confidence {args.confidence_20} @20 nm, {args.confidence_10} @10 nm; "
          f"vision_sd_um {args.vision_sd_um}; {args.frames_per_measurement} frame(s) per measurement; "
          f"adapt_gain {args.adapt_gain}; models {args.models})")
    for c in conds:
        blocks = [r for r in results if r["cond"] == c]
        keyed: dict = {}
        for r in blocks:
            for k, rows in r["arms"].items():
                keyed.setdefault(k, []).extend(rows)
        summ = {k: summarise(v) for k, v in keyed.items()}
        print_arm_table(f"Camera: {c}", summ)
        other = [(k, s) for k, s in summ.items() if s["reasons"] or s["n_fail"]]
        if other:
            print("\nNot truly within tolerance / other ends:")
            for (name, tol, start), s in other:
                print(f"  {name} {tol * 1000:.0f} nm ±{start:g} µm: {s['n_fail']} truly out "
                      f"({s['believed_but_out']} of them believed in); ends {s['reasons'] or '-'}; "
                      f"worst-axis |e| of the failures: "
                      + ", ".join(f"{w:.1f}" for w in sorted(s["worst_nm"][s["worst_nm"] > tol * 1000 + 1e-9])[:12]) + " nm")
        # identification
        err = np.array([r["ident_err"] for r in blocks])  # (b, 2, 2) px/µm
        rel = err / np.abs(np.asarray(paper.TABLE4_CASE_I)).max()
        print(f"\nIdentified matrix ({len(blocks)} seeds; error per element [a b; c d], px/µm and % of |A|max; "
              f"true A = {np.asarray(paper.TABLE4_CASE_I).tolist()}):")
        for lab, idx in (("a", (0, 0)), ("b", (0, 1)), ("c", (1, 0)), ("d", (1, 1))):
            e = err[:, idx[0], idx[1]]
            print(f"  {lab}: mean {e.mean():+.2e}, RMS {np.sqrt(np.mean(e ** 2)):.2e}, worst {np.abs(e).max():.2e} px/µm "
                  f"(worst {100 * np.abs(rel[:, idx[0], idx[1]]).max():.4f} %)")
        print(f"  fit residual RMS {np.mean([r['ident_resid_px'] for r in blocks]):.4f} px; "
              f"{np.mean([r['ident_pulses'] for r in blocks]):.0f} pulses, {np.mean([r['ident_frames'] for r in blocks]):.0f} frames, "
              f"{np.mean([r['ident_s'] for r in blocks]):.2f} s per identification")
        # Table 5
        t5: dict = {}
        for r in blocks:
            for k, rows in r["table5"].items():
                t5.setdefault(k, []).extend(rows)
        if t5:
            print(f"\nTable 5, worked cases (camera: {c}; 20 nm; true |final error|):\n")
            print("| case | start offset X, Y (µm) | paper's final X, Y (µm) | controller | n | final X, Y median (µm) | p95 (µm) "
                  "| truly in ±20 nm | believed | driven p50 | frames p50 |")
            print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
            for case in paper.TABLE5:
                for name in arms:
                    rows = t5[(name, case)]
                    e = np.abs(np.array([x["err"] for x in rows]))
                    row = paper.TABLE5[case]
                    med, p95 = np.median(e, axis=0), np.percentile(e, 95, axis=0)
                    print(f"| {case} | {row['start_um'][0]:.3f}, {row['start_um'][1]:.3f} | {row['final_um'][0]:.3f}, "
                          f"{row['final_um'][1]:.3f} | {name} | {len(rows)} | {med[0]:.4f}, {med[1]:.4f} | {p95[0]:.4f}, {p95[1]:.4f} | "
                          f"{100 * np.mean([x['ok'] for x in rows]):.1f} % | {100 * np.mean([x['believed'] for x in rows]):.1f} % | "
                          f"{np.median([x['driven'] for x in rows]):.0f} | {np.median([x['frames'] for x in rows]):.0f} |")
    render = sum(r["render_s"] for r in results)
    vision = sum(r["vision_s"] for r in results)
    frames = sum(r["frames"] for r in results)
    cpu = sum(r["seconds"] for r in results)
    print(f"\nFrames rendered and measured: {frames}; vision time / render time = {vision / render:.2f} "
          f"(both measured in this run, per frame, same processes); rendering + vision = "
          f"{100 * (render + vision) / cpu:.0f} % of the blocks' time.")
    print(f"Wall time {wall:.1f} s on {args.workers} worker(s) (blocks sum {cpu:.1f} s). Python {sys.version.split()[0]}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
