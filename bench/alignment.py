"""Positioning benchmark: Monte-Carlo two-axis positionings on the simulated stage, in lock-step.

    .venv/bin/python bench/alignment.py                 # quick default (a few minutes, 2 cores)
    .venv/bin/python bench/alignment.py --trials 10000 --trials-wide 3000

Success is ground truth: the TRUE final error (the simulator's ``truth()``) within the tolerance
on both axes. Compared in one run, for tolerances 20 nm and 10 nm and starts uniform within
±0.5 µm and ±5 µm of a target placed at a random phase of the 20 nm scale:

- ``paper/encoder``  Table 2 + compensating voltage, stopping on the encoder (as published);
- ``paper/fused``    the same rule table, stopping on the Kalman estimate (encoder + camera);
- ``greedy/fused``   max P(land in the band) per pulse, stopping on the estimate;
- ``dp/fused``       min expected pulses (value iteration), stopping on the estimate;
- ``belief/fused``   (on request, for the fine tolerances) pulse or hold, chosen by value
  iteration over the estimate and its SD (frames since the last pulse).

``--bound`` adds, per tolerance, the best any policy can do on the same step model, camera and
stop rule (``deadline_probability``: the chance of an accepted stop within N ticks, maximised
for each N, both axes from ±0.5 µm starts): the p50/p90/p99 of ticks no controller can beat.

The camera-derived stage position is SIMULATED here as truth + Gaussian noise of
``--vision-sd-um`` per axis and frame (default 2 nm); the real vision pipeline replaces it in the
alignment loop. The controllers' step models are what a perfect characterisation of the
simulated stage gives (its Table 1 profile and stall law). Also: the paper's two worked cases
(Table 5), a drift scenario with and without online gain re-estimation, and the time per
decision of each controller relative to the paper's rule table, measured in the same process.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context

import numpy as np

from daemon import paper
from daemon.control.factory import belief_levels, build_controllers, solve_belief
from daemon.control.factory import posterior_sd_um as fused_sd_um
from daemon.control import (
    Compensator,
    DPPolicy,
    OnlineGainEstimator,
    Positioner,
    RuleTable,
    StepModel,
    StopRule,
    VisionMeasurement,
    deadline_probability,
    make_controller,
    run_positioning,
)
from daemon.sim import SimulatedStage

CONTROLLERS = ("paper/encoder", "paper/fused", "greedy/fused", "dp/fused")
TOLERANCES_UM = (0.020, 0.010)
BASE_TARGET_UM = (1000.0, -500.0)


@dataclass(frozen=True)
class Settings:
    vision_sd_um: float
    confidence: dict  # tolerance_um -> stop confidence per axis
    max_pulses: int
    sim_config: dict | None


# -- set-up (per process; the DP solve is cached per tolerance) --------------------------------
_CACHE: dict = {}


def step_models(stage: SimulatedStage) -> tuple[StepModel, StepModel]:
    cfg = stage.config.stage
    return tuple(  # type: ignore[return-value]
        StepModel.from_table(
            [(v, m, s, stage.step_stats(i, v)[2]) for v, m, s in ax.profile],
            axis=name,
        )
        for i, (name, ax) in enumerate((("x", cfg.x), ("y", cfg.y)))
    )


def posterior_sd_um(settings: Settings, um_per_count: float) -> float:
    """SD of the fused estimate right after a pulse: encoder cell and one camera frame."""
    return fused_sd_um(um_per_count, settings.vision_sd_um)


def controllers(kind: str, models, tol_um: float, settings: Settings, um_per_count: float):
    """(controllers, stop_on, compensators) for one benchmark arm: what the daemon builds."""
    name, source = kind.split("/")
    stop_on = "encoder" if source == "encoder" else "estimate"
    conf = settings.confidence[tol_um]
    policies = None
    if name == "belief":
        key = ("belief", tol_um, conf, settings.vision_sd_um, tuple(m.rows() for m in models))
        if key not in _CACHE:
            _CACHE[key] = solve_belief(models, tol_um, conf, um_per_count, settings.vision_sd_um)
        policies = _CACHE[key]
    if name == "dp" and stop_on == "estimate":
        sd = posterior_sd_um(settings, um_per_count)
        key = ("dp", tol_um, conf, sd, tuple(m.rows() for m in models))
        if key not in _CACHE:
            band = StopRule(tol_um, conf).band_um(sd)
            _CACHE[key] = [DPPolicy.solve(m, band, expected_sd_um=sd) for m in models]
        policies = _CACHE[key]
    ctrls, comps = build_controllers(name, models, tol_um, stop_on=stop_on, confidence=conf,
                                     vision_sd_um=settings.vision_sd_um, um_per_count=um_per_count,
                                     dp_policies=policies)
    return ctrls, stop_on, comps


def vision_for(stage: SimulatedStage, rng: np.random.Generator, sd_um: float):
    cov = ((sd_um**2, 0.0), (0.0, sd_um**2))

    def measure() -> VisionMeasurement:
        p = stage.truth().position_um
        return VisionMeasurement((p[0] + rng.normal(0.0, sd_um), p[1] + rng.normal(0.0, sd_um)), cov)

    return measure


# -- one arm of the Monte-Carlo ---------------------------------------------------------------
def run_arm(kind: str, tol_um: float, start_um: float, trials: int, seed: int, settings: Settings) -> dict:
    t0 = time.perf_counter()
    stage = SimulatedStage.from_config(settings.sim_config, seed=seed)
    rng = np.random.default_rng(seed + 1)
    models = step_models(stage)
    q = stage.um_per_count
    ctrls, stop_on, comps = controllers(kind, models, tol_um, settings, q)
    vision = vision_for(stage, rng, settings.vision_sd_um) if stop_on == "estimate" else None
    pulses = np.empty(trials, dtype=int)
    driven = np.zeros(trials, dtype=int)
    final = np.empty((trials, 2))
    believed = np.empty(trials, dtype=bool)
    reasons: dict[str, int] = {}
    for k in range(trials):
        target = np.array(BASE_TARGET_UM) + rng.uniform(0.0, q, 2)
        stage.set_true_position(*(target + rng.uniform(-start_um, start_um, 2)))
        pos = Positioner(tuple(target), ctrls, models, stop_on=stop_on, compensators=comps, max_pulses=settings.max_pulses, um_per_count=q)
        def count(cmd, _reading, k=k) -> None:
            driven[k] += cmd.voltages_v != (0.0, 0.0)

        r = run_positioning(stage, pos, vision, on_pulse=count)
        pulses[k] = r.pulses
        believed[k] = r.success
        reasons[r.reason] = reasons.get(r.reason, 0) + 1
        final[k] = target - np.array(stage.truth().position_um)
    ok = np.all(np.abs(final) <= tol_um + 1e-12, axis=1)
    return {
        "kind": kind,
        "tol_um": tol_um,
        "start_um": start_um,
        "trials": trials,
        "true_success": float(ok.mean()),
        "believed_success": float(believed.mean()),
        "pulses": pulses,
        "driven": driven,
        "final_abs_um": np.abs(final).ravel(),
        "reasons": reasons,
        "seconds": time.perf_counter() - t0,
    }


def run_bound(tol_um: float, start_um: float, horizon: int, settings: Settings) -> dict:
    """The best chance any policy has of both axes accepted within N ticks (N = 0 … horizon),
    from starts uniform within ±start_um, and the tick percentiles that implies."""
    stage = SimulatedStage.from_config(settings.sim_config, seed=0)
    stop = StopRule(tol_um, settings.confidence[tol_um])
    levels = belief_levels(tol_um, stop.confidence, stage.um_per_count, settings.vision_sd_um)
    joint = np.ones(horizon + 1)
    for model in step_models(stage):
        grid, w = deadline_probability(model, stop, levels, horizon, range_um=start_um + 0.2)
        joint *= w[:, np.abs(grid) <= start_um].mean(axis=1)  # the axes are independent
    pct = {q: int(np.argmax(joint >= q / 100)) if joint[-1] >= q / 100 else None for q in (50, 90, 99)}
    return {"tol_um": tol_um, "start_um": start_um, "joint": joint, "percentiles": pct}


def run_table5(kind: str, repeats: int, seed: int, settings: Settings) -> dict:
    """The paper's two worked cases, ``repeats`` times each (20 nm tolerance)."""
    stage = SimulatedStage.from_config(settings.sim_config, seed=seed)
    rng = np.random.default_rng(seed + 1)
    models = step_models(stage)
    q = stage.um_per_count
    ctrls, stop_on, comps = controllers(kind, models, 0.02, settings, q)
    vision = vision_for(stage, rng, settings.vision_sd_um) if stop_on == "estimate" else None
    out = {}
    for case, row in paper.TABLE5.items():
        finals, pulses = [], []
        for _ in range(repeats):
            target = np.array(BASE_TARGET_UM) + rng.uniform(0.0, q, 2)
            # Start offset = target - start (the error to correct), as in Table 5.
            stage.set_true_position(*(target - np.array(row["start_um"])))
            pos = Positioner(tuple(target), ctrls, models, stop_on=stop_on, compensators=comps, max_pulses=settings.max_pulses, um_per_count=q)
            r = run_positioning(stage, pos, vision)
            finals.append(target - np.array(stage.truth().position_um))
            pulses.append(r.pulses)
        f = np.abs(np.array(finals))
        out[case] = {
            "median_final_um": np.median(f, axis=0),
            "p95_final_um": np.percentile(f, 95, axis=0),
            "ok": float(np.mean(np.all(f <= 0.02, axis=1))),
            "median_pulses": float(np.median(pulses)),
        }
    return {"kind": kind, "cases": out}


def run_drift(adapt: bool, trials: int, seed: int, settings: Settings, drift_rate: float) -> dict:
    """Greedy on a stage whose step gain drifts, one positioning after another (no reset)."""
    cfg = {"stage": {"x": {"drift_rate_per_pulse": drift_rate}, "y": {"drift_rate_per_pulse": drift_rate}}}
    stage = SimulatedStage.from_config(cfg, seed=seed)
    rng = np.random.default_rng(seed + 1)
    models = step_models(stage)
    q = stage.um_per_count
    tol = 0.02
    conf = settings.confidence[tol]
    sd = posterior_sd_um(settings, q)

    def factory(_i: int, model: StepModel):
        return make_controller("greedy", model, tol, confidence=conf, expected_sd_um=sd)

    ctrls = [factory(i, m) for i, m in enumerate(models)]
    vision = vision_for(stage, rng, settings.vision_sd_um)
    gains = [OnlineGainEstimator(weight=0.1), OnlineGainEstimator(weight=0.1)]
    pulses, ok = [], []
    for _ in range(trials):
        target = np.array(BASE_TARGET_UM) + rng.uniform(0.0, q, 2)
        stage.set_true_position(*(target + rng.uniform(-0.5, 0.5, 2)))
        pos = Positioner(
            tuple(target), ctrls, models, stop_on="estimate", max_pulses=settings.max_pulses, um_per_count=q,
            compensators=(Compensator(after_stalls=2), Compensator(after_stalls=2)),
            controller_factory=factory if adapt else None, adapt_gain=adapt, gain_estimators=gains,
        )
        r = run_positioning(stage, pos, vision)
        if adapt:
            # Carry what was learnt (gains and the controllers built for them) to the next one.
            gains, ctrls = list(pos.gains), list(pos.controllers)
        pulses.append(r.pulses)
        ok.append(bool(np.all(np.abs(target - np.array(stage.truth().position_um)) <= tol)))
    # Simulator internals, for the report only: the gain the stage really had at the end.
    true_gain = [ax.gain for ax in stage._axes]
    return {
        "adapt": adapt,
        "trials": trials,
        "true_success": float(np.mean(ok)),
        "pulses": np.array(pulses),
        "final_true_gain": true_gain,
        "final_estimated_gain": [g.gain for g in gains] if adapt else [1.0, 1.0],
        "last_half_median_pulses": float(np.median(pulses[len(pulses) // 2 :])),
    }


# -- decision timing ------------------------------------------------------------------------
def decision_timing(settings: Settings, repeats: int, calls: int = 20000) -> dict:
    """Median time per decision of each controller and its ratio to the paper's rule table."""
    stage = SimulatedStage.from_config(settings.sim_config, seed=0)
    models = step_models(stage)
    sd = posterior_sd_um(settings, stage.um_per_count)
    rng = np.random.default_rng(0)
    errors = [float(e) for e in rng.uniform(-0.6, 0.6, calls)]
    table = RuleTable.paper("x")
    arms = {
        "rule table (Table 2) .voltage": lambda e: table.voltage(e),
        "paper (+ stop rule)": controllers("paper/encoder", models, 0.02, settings, stage.um_per_count)[0][0].choose,
        "greedy": controllers("greedy/fused", models, 0.02, settings, stage.um_per_count)[0][0].choose,
        "dp (table look-up)": controllers("dp/fused", models, 0.02, settings, stage.um_per_count)[0][0].choose,
    }
    out = {}
    for name, fn in arms.items():
        runs = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for e in errors:
                fn(e, sd) if name != "rule table (Table 2) .voltage" else fn(e)
            runs.append((time.perf_counter() - t0) / calls)
        out[name] = float(np.median(runs))
    base = out["rule table (Table 2) .voltage"]
    return {name: (t, t / base) for name, t in out.items()}


# -- report ---------------------------------------------------------------------------------
def _fmt_arm(a: dict) -> str:
    p = a["pulses"]
    f = a["final_abs_um"] * 1000
    return (
        f"| {a['kind']:<14} | {a['tol_um'] * 1000:>3.0f} nm | ±{a['start_um']:<3} µm | {a['trials']:>5} | "
        f"{100 * a['true_success']:7.2f} % | {100 * a['believed_success']:6.2f} % | "
        f"{np.median(p):4.0f} | {np.percentile(p, 90):4.0f} | {np.percentile(p, 99):4.0f} | "
        f"{np.median(f):5.1f} | {np.percentile(f, 95):5.1f} | {np.percentile(f, 99.9):5.1f} | {f.max():6.1f} | "
        f"{np.median(a['driven']):3.0f} / {np.percentile(a['driven'], 99):3.0f} |"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=2000, help="positionings per arm from ±0.5 µm (default 2000)")
    ap.add_argument("--trials-wide", type=int, default=1000, help="positionings per arm from ±5 µm (default 1000)")
    ap.add_argument("--table5-repeats", type=int, default=200)
    ap.add_argument("--drift-trials", type=int, default=300, help="0 to skip the drift scenario")
    ap.add_argument("--drift-final-gain", type=float, default=1.6, help="step gain reached by the end of the drift scenario")
    ap.add_argument("--vision-sd-um", type=float, default=0.002, help="simulated camera position noise SD per axis")
    ap.add_argument("--confidence-20", type=float, default=0.995, help="stop confidence per axis at 20 nm")
    ap.add_argument("--confidence-10", type=float, default=0.99, help="stop confidence per axis at 10 nm")
    ap.add_argument("--confidence-fine", type=float, default=0.99, help="stop confidence per axis below 10 nm")
    ap.add_argument("--tolerances-nm", default="20,10", help="e.g. 5,2 for the fine tolerances")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS), help="arms, e.g. greedy/fused")
    ap.add_argument("--no-table5", action="store_true")
    ap.add_argument("--bound", action="store_true", help="also the best any policy can do (±0.5 µm starts)")
    ap.add_argument("--bound-horizon", type=int, default=300, help="ticks the bound looks ahead")
    ap.add_argument("--max-pulses", type=int, default=150)
    ap.add_argument("--timing-repeats", type=int, default=5)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--seed", type=int, default=2008)
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    tolerances = tuple(float(t) / 1000 for t in args.tolerances_nm.split(","))
    kinds = tuple(args.controllers.split(","))
    settings = Settings(
        vision_sd_um=args.vision_sd_um,
        confidence={**{t: args.confidence_fine for t in tolerances},
                    0.020: args.confidence_20, 0.010: args.confidence_10},
        max_pulses=args.max_pulses,
        sim_config=None,
    )
    jobs = []
    i = 0
    for tol in tolerances:
        for start, n in ((0.5, args.trials), (5.0, args.trials_wide)):
            for kind in kinds:
                i += 1
                if n > 0:
                    jobs.append(("arm", (kind, tol, start, n, args.seed + 100 * i, settings)))
    for tol in tolerances if args.bound else ():
        jobs.append(("bound", (tol, 0.5, args.bound_horizon, settings)))
    for j, kind in enumerate(kinds if not args.no_table5 else ()):
        jobs.append(("table5", (kind, args.table5_repeats, args.seed + 10_000 + j, settings)))
    if args.drift_trials > 0:
        for adapt in (False, True):
            # ~5 pulses per positioning: a per-pulse rate that reaches the final gain by the end
            drift_rate = math.log(args.drift_final_gain) / (5 * args.drift_trials)
            jobs.append(("drift", (adapt, args.drift_trials, args.seed + 20_000, settings, drift_rate)))

    funcs = {"arm": run_arm, "table5": run_table5, "drift": run_drift, "bound": run_bound}
    if args.workers > 1:
        with ProcessPoolExecutor(max_workers=args.workers, mp_context=get_context("spawn")) as ex:
            futures = [ex.submit(funcs[k], *a) for k, a in jobs]
            results = [f.result() for f in futures]
    else:
        results = [funcs[k](*a) for k, a in jobs]
    t_mc = time.perf_counter() - t_start
    timing = decision_timing(settings, args.timing_repeats) if args.timing_repeats > 0 else {}
    t_total = time.perf_counter() - t_start

    arms = [r for (k, _), r in zip(jobs, results) if k == "arm"]
    t5 = [r for (k, _), r in zip(jobs, results) if k == "table5"]
    drift = [r for (k, _), r in zip(jobs, results) if k == "drift"]
    bounds = [r for (k, _), r in zip(jobs, results) if k == "bound"]

    print(f"# Positioning benchmark (seed {args.seed}; vision simulated as truth + N(0, {args.vision_sd_um * 1000:g} nm); "
          f"stop confidence {args.confidence_20} @20 nm, {args.confidence_10} @10 nm, {args.confidence_fine} below; "
          f"max {args.max_pulses} pulses)\n")
    print("| controller     | tol   | start    | n     | truly in  | believed | p50  | p90  | p99  | |e| p50 nm | p95 | p99.9 | max | driven p50 / p99 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for a in arms:
        print(_fmt_arm(a))
    print("\nEnds other than 'within tolerance':")
    for a in arms:
        other = {k: v for k, v in a["reasons"].items() if k != "within tolerance"}
        if other:
            print(f"  {a['kind']} {a['tol_um'] * 1000:.0f} nm ±{a['start_um']} µm: {other}")

    if bounds:
        print("\n## The best any policy can do (same step model, camera and stop rule; both axes from ±0.5 µm)\n")
        print("| tol | ticks p50 | p90 | p99 | P(within 60 ticks) |")
        print("| --- | --- | --- | --- | --- |")
        for bd in bounds:
            pc, j = bd["percentiles"], bd["joint"]
            p60 = f"{100 * j[60]:.2f} %" if j.size > 60 else "n/a"
            print(f"| {bd['tol_um'] * 1000:.0f} nm | {pc[50]} | {pc[90]} | {pc[99]} | {p60} |")

    print(f"\n## Table 5, worked cases ({args.table5_repeats} repeats each, 20 nm; medians of the true |final error|)\n")
    print("| case | start offset X, Y (µm) | paper's final X, Y (µm) | controller | final X, Y median (µm) | p95 (µm) | truly in ±20 nm | pulses p50 |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in t5:
        for case, c in r["cases"].items():
            row = paper.TABLE5[case]
            m, p95 = c["median_final_um"], c["p95_final_um"]
            print(f"| {case} | {row['start_um'][0]:.3f}, {row['start_um'][1]:.3f} | {row['final_um'][0]:.3f}, {row['final_um'][1]:.3f} | "
                  f"{r['kind']} | {m[0]:.4f}, {m[1]:.4f} | {p95[0]:.4f}, {p95[1]:.4f} | {100 * c['ok']:.1f} % | {c['median_pulses']:.0f} |")

    if drift:
        print(f"\n## Drift (greedy/fused, 20 nm, step gain drifting toward ~{args.drift_final_gain} over the run, positionings back to back)\n")
        print("| online gain | n | truly in | pulses p50 (all) | p50 (last half) | p90 | true gain at end (x, y) | estimated |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for d in drift:
            p = d["pulses"]
            tg, eg = d["final_true_gain"], d["final_estimated_gain"]
            print(f"| {'on' if d['adapt'] else 'off'} | {d['trials']} | {100 * d['true_success']:.2f} % | {np.median(p):.0f} | "
                  f"{d['last_half_median_pulses']:.0f} | {np.percentile(p, 90):.0f} | {tg[0]:.3f}, {tg[1]:.3f} | {eg[0]:.3f}, {eg[1]:.3f} |")

    print(f"\n## Time per decision (median of {args.timing_repeats} runs of 20000 calls, this process)\n")
    print("| controller | µs per decision | × rule table |")
    print("| --- | --- | --- |")
    for name, (t, ratio) in timing.items():
        print(f"| {name} | {t * 1e6:.2f} | {ratio:.1f} |")
    print(f"\nMonte-Carlo {t_mc:.1f} s on {args.workers} worker(s); total {t_total:.1f} s "
          f"(DP solved once per tolerance and worker). Python {sys.version.split()[0]}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
