"""Benchmark of the vision pipeline on frames with exact ground truth from two image models.

``--models sim``: the simulated camera (``daemon/sim/camera.py``: Gaussian blur, Gaussian read +
shot noise, ring light); ``--models model``: the independent image model (``bench/imagemodel.py``:
defocus-disk blur, Poisson shot noise at a full well, vignetting, straight strips over the mark,
dust, a scratch, marks of radius 8-250 px, crosses cut by the frame or covered). Both by default,
side by side, so that tuning to one shows in the other.

For each condition it renders frames with random sub-pixel centres and reports, for
``daemon.vision.find_fiducial``: RMS and maximum centre error, RMS radius error, failures
(found=False, or an error above 1 px; for the refusal condition a refusal is right), the time
per frame on one thread, the ratio of the RMS error to the model's own Cramér-Rao bound, and
the mean normalised error e^T Sigma^-1 e (2 when the reported covariance is honest). On the
same frames, in the same process, it runs cv2.HoughCircles (HOUGH_GRADIENT and
HOUGH_GRADIENT_ALT, given the true radius +-30 %), Otsu + moments centroid, Otsu +
minEnclosingCircle and Otsu + fitEllipse. Times: each repetition's median over the frames
(the first repetition all frames, the others 30), ``--reps`` repetitions; reported as the
median of the repetitions with their range, and as ratios to HOUGH_GRADIENT per repetition,
because the machine is shared and noisy.

Cramér-Rao bounds: for the simulated camera the Fisher information of its noise-free image
(``Camera.expected_signal``) with its Gaussian noise (read^2 + gain * signal + 1/12), for
(cx, cy, r) (circle) or (cx, cy) (cross), levels and illumination known; for the independent
model ``imagemodel.crlb_px`` (x, y, radius, both levels). The bound on the centre's RMS error
is sqrt(trace of the (cx, cy) block of I^-1), RMS over the first 8 frames of a condition. For
"clean" the only noise is the 8-bit rounding, which is not Gaussian, so the ratio says little.

    .venv/bin/python bench/vision.py [--n 100] [--reps 5] [--models sim,model] [--only NAME ...] [--write-docs]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import statistics
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import imagemodel  # noqa: E402  (bench/imagemodel.py)
from daemon.sim.camera import Camera, CameraConfig  # noqa: E402
from daemon.vision import VisionConfig, find_fiducial  # noqa: E402

DOCS = Path(__file__).resolve().parents[1] / "docs" / "benchmarks.md"
FAIL_PX = 1.0  # an answer further than this from the truth counts as a failure

# name -> (camera overrides, placement); placement "full" keeps the whole mark in the frame
CONDITIONS: dict[str, tuple[dict, str]] = {
    "clean": (dict(read_noise=0.0, shot_noise_gain=0.0, illumination_falloff=0.0), "full"),
    "read noise 2": (dict(read_noise=2.0), "full"),
    "read noise 5": (dict(read_noise=5.0), "full"),
    "read noise 10": (dict(read_noise=10.0), "full"),
    "blur 1": (dict(blur_sigma_px=1.0), "full"),
    "blur 2": (dict(blur_sigma_px=2.0), "full"),
    "blur 3": (dict(blur_sigma_px=3.0), "full"),
    "contrast 20": (dict(dark_level=100.0, bright_level=120.0), "full"),
    "dust": (dict(dust_count=8), "full"),
    "partial 20-40 %": ({}, "partial"),
    "bright (back-lit)": (dict(polarity="bright"), "full"),
    "uneven light": (dict(illumination_falloff=0.5, illumination_tilt=(0.4, -0.3)), "full"),
    "cross": (dict(mark="cross"), "full"),
    "cross, noise 5, blur 2": (dict(mark="cross", read_noise=5.0, blur_sigma_px=2.0), "full"),
}



def _scene(rng: np.random.Generator, radius: tuple[float, float] = (60.0, 200.0), how: str = "full",
           fraction_out: tuple[float, float] = (0.2, 0.4), occluded: tuple[float, float] | None = None,
           dust: int = 0, scratch: bool = False, **kw: object) -> imagemodel.Scene:
    """An independent-model scene: radius uniform in ``radius``, placed whole or cut by the frame
    (``fraction_out`` of the circumference outside), optionally covered by a straight strip."""
    s = imagemodel.Scene(center_px=(0.0, 0.0), radius_px=float(rng.uniform(*radius)), **kw)  # type: ignore[arg-type]
    if how == "full":
        c = imagemodel.place_full(rng, s)
    elif how == "middle":
        c = (float(rng.uniform(370.0, 397.0)), float(rng.uniform(240.0, 253.0)))
    else:
        c = imagemodel.place_partial(rng, s, float(rng.uniform(*fraction_out)))
    s = dataclasses.replace(s, center_px=c)
    if occluded is not None:
        s = dataclasses.replace(s, occluder=imagemodel.occluder_for(rng, s, float(rng.uniform(*occluded))))
    if dust:
        s = dataclasses.replace(s, dust=imagemodel.dust_for(rng, s, dust))
    if scratch:
        a = rng.uniform(0.0, math.pi)
        x, y = c
        ln = 1.5 * s.radius_px
        s = dataclasses.replace(s, scratch=(x - ln * math.cos(a), y - ln * math.sin(a) + 0.3 * s.radius_px,
                                            x + ln * math.cos(a), y + ln * math.sin(a) + 0.3 * s.radius_px, 1.0))
    return s


def _cross_scene(rng: np.random.Generator, how: str = "full", **kw: object) -> imagemodel.Scene:
    """A dark cross (bars 2 x 51.7 px long, 17.2 px wide, as the simulated camera's, at a
    random angle within 3 degrees of the pixel axes): whole, with one arm 20-50 % outside the
    frame ("cut"), or with a bright strip 12-25 px wide across one arm ("covered")."""
    half = 51.7
    s = imagemodel.Scene(center_px=(0.0, 0.0), mark="cross", radius_px=half,
                         cross_angle_rad=float(rng.uniform(-0.05, 0.05)), **kw)  # type: ignore[arg-type]
    if how == "cut":
        f = float(rng.uniform(0.2, 0.5))
        d = half * (1.0 - f)
        side = int(rng.integers(4))
        w, h = s.width_px - 1, s.height_px - 1
        ax, ay = float(rng.uniform(120, w - 120)), float(rng.uniform(120, h - 120))
        c = [(d, ay), (w - d, ay), (ax, d), (ax, h - d)][side]
    else:
        c = imagemodel.place_full(rng, s, 20.0)
    s = dataclasses.replace(s, center_px=c)
    if how == "covered":
        arm = float(rng.integers(4)) * 0.5 * math.pi + s.cross_angle_rad
        dist = float(rng.uniform(0.35, 0.7)) * half
        s = dataclasses.replace(s, occluder=(arm, dist, 230.0, float(rng.uniform(12.0, 25.0))))
    return s


# name -> scene maker; the independent model's conditions (radius 60-200 px unless named)
MODEL_CONDITIONS = {
    "R 53 (paper's hole)": lambda rng: _scene(rng, radius=(53.3, 53.3)),
    "R 60-200": lambda rng: _scene(rng),
    "R 200": lambda rng: _scene(rng, radius=(200.0, 200.0)),
    "R 230-250 (cut top and bottom)": lambda rng: _scene(rng, radius=(230.0, 250.0), how="middle"),
    "R 8-20": lambda rng: _scene(rng, radius=(8.0, 20.0)),
    "shot noise, full well 1500 e": lambda rng: _scene(rng, full_well_e=1500.0),
    "defocus 4 px": lambda rng: _scene(rng, defocus_px=4.0),
    "contrast 20": lambda rng: _scene(rng, background_level=120.0, mark_level=100.0),
    "bright (back-lit)": lambda rng: _scene(rng, background_level=40.0, mark_level=200.0),
    "vignetting 0.6 + gradient": lambda rng: _scene(rng, vignetting=0.6, gradient=(0.3, -0.25)),
    "dust + scratch": lambda rng: _scene(rng, dust=6, scratch=True),
    "partial 20-40 %": lambda rng: _scene(rng, how="partial"),
    "partial 40-45 %": lambda rng: _scene(rng, how="partial", fraction_out=(0.4, 0.45)),
    "occluded 10-25 %": lambda rng: _scene(rng, occluded=(0.1, 0.25)),
    "12-bit (uint16)": lambda rng: _scene(rng, bits=12),
    "cross": lambda rng: _cross_scene(rng),
    "cross cut by the frame (20-50 % of an arm)": lambda rng: _cross_scene(rng, "cut"),
    "cross, an arm covered": lambda rng: _cross_scene(rng, "covered"),
}
#: conditions where less than half the circumference is visible: a clear refusal is right
MODEL_REFUSALS = {
    "mostly outside (55-70 % out)": lambda rng: _scene(rng, how="partial", fraction_out=(0.55, 0.7)),
}


def place(rng: np.random.Generator, cfg: CameraConfig, how: str, radius_px: float) -> tuple[float, float]:
    """A random sub-pixel centre: whole mark inside (with margin), or 20-40 % of the edge outside."""
    w, h = cfg.width_px, cfg.height_px
    if how == "full":
        m = radius_px + 20.0
        return float(rng.uniform(m, w - 1 - m)), float(rng.uniform(m, h - 1 - m))
    # a fraction f of the circumference beyond one border: centre at R cos(pi f) inside it
    f = rng.uniform(0.2, 0.4)
    d = radius_px * math.cos(math.pi * f) - 0.5
    side = int(rng.integers(4))
    along_x = float(rng.uniform(radius_px + 20, w - 1 - radius_px - 20))
    along_y = float(rng.uniform(radius_px + 20, h - 1 - radius_px - 20))
    return [(d, along_y), (w - 1 - d, along_y), (along_x, d), (along_x, h - 1 - d)][side]


def crlb_px(cam: Camera, centers: list[tuple[float, float]], step_px: float = 1e-3) -> float:
    """Cramér-Rao bound on the RMS centre error (px), averaged over ``centers``."""
    c = cam.config
    bigger = smaller = None
    if c.mark == "circle":
        # the radius as a nuisance parameter: same seed, so the dust is the same
        dd = 2.0 * step_px * c.optics_um_per_px
        bigger = Camera(dataclasses.replace(c, mark_diameter_um=c.mark_diameter_um + dd), 0)
        smaller = Camera(dataclasses.replace(c, mark_diameter_um=c.mark_diameter_um - dd), 0)
    traces = []
    for x, y in centers:
        mu = cam.expected_signal((x, y)).astype(np.float64)
        var = c.read_noise**2 + c.shot_noise_gain * np.maximum(mu, 0.0) + 1.0 / 12.0
        grads = [
            (cam.expected_signal((x + step_px, y)).astype(np.float64) - cam.expected_signal((x - step_px, y))) / (2 * step_px),
            (cam.expected_signal((x, y + step_px)).astype(np.float64) - cam.expected_signal((x, y - step_px))) / (2 * step_px),
        ]
        if bigger is not None:
            grads.append(
                (bigger.expected_signal((x, y)).astype(np.float64) - smaller.expected_signal((x, y))) / (2 * step_px)
            )
        jac = np.stack([g.ravel() for g in grads], axis=1)
        info = jac.T @ (jac / var.ravel()[:, None])
        traces.append(float(np.trace(np.linalg.inv(info)[:2, :2])))
    return math.sqrt(statistics.mean(traces))


# --- the baselines: each returns (x, y, r) or None -------------------------------------------


def hough(img: np.ndarray, r_true: float, method: int) -> tuple[float, float, float] | None:
    # the usual recipe: smooth first (else noise edges swamp the accumulator and the time)
    lo, hi = int(0.7 * r_true), int(1.3 * r_true) + 1
    smooth = cv2.GaussianBlur(img, (5, 5), 1.5)
    if method == cv2.HOUGH_GRADIENT:
        c = cv2.HoughCircles(smooth, method, 1, 200, param1=40, param2=20, minRadius=lo, maxRadius=hi)
    else:
        c = cv2.HoughCircles(smooth, method, 1.5, 200, param1=40, param2=0.8, minRadius=lo, maxRadius=hi)
    if c is None or len(c) == 0:
        return None
    x, y, r = c.reshape(-1, c.shape[-1])[0][:3]
    return float(x), float(y), float(r)


def otsu_mask(img: np.ndarray) -> np.ndarray:
    _, b = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    # the mark is the minority class
    return b if cv2.countNonZero(b) < b.size // 2 else cv2.bitwise_not(b)


def otsu_moments(img: np.ndarray) -> tuple[float, float, float] | None:
    m = cv2.moments(otsu_mask(img), binaryImage=True)
    if m["m00"] <= 0:
        return None
    return m["m10"] / m["m00"], m["m01"] / m["m00"], math.sqrt(m["m00"] / math.pi)


def _largest_contour(img: np.ndarray) -> np.ndarray | None:
    contours, _ = cv2.findContours(otsu_mask(img), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return max(contours, key=cv2.contourArea) if contours else None


def otsu_enclosing(img: np.ndarray) -> tuple[float, float, float] | None:
    c = _largest_contour(img)
    if c is None:
        return None
    (x, y), r = cv2.minEnclosingCircle(c)
    return float(x), float(y), float(r)


def otsu_ellipse(img: np.ndarray) -> tuple[float, float, float] | None:
    c = _largest_contour(img)
    if c is None or len(c) < 5:
        return None
    (x, y), (a, b), _ = cv2.fitEllipse(c)
    return float(x), float(y), 0.25 * (a + b)


def ours(img: np.ndarray, vcfg: VisionConfig):  # noqa: ANN201
    return find_fiducial(img, vcfg)


METHODS = ("nanoalign", "Hough", "Hough-ALT", "Otsu+moments", "Otsu+MEC", "Otsu+ellipse")


def sim_frames(name: str, n: int, seed: int) -> tuple[list, float, str]:
    """Frames of a simulated-camera condition: [(image, (x, y), radius)], the CRLB, the mark."""
    overrides, how = CONDITIONS[name]
    cfg = dataclasses.replace(CameraConfig(), **overrides)
    cam = Camera(cfg, seed)
    rng = np.random.default_rng(seed + 1)
    r_nominal = cam.radius_px if cfg.mark == "circle" else cfg.cross_arm_um / 2.0 / cfg.optics_um_per_px
    frames = []
    for _ in range(n):
        img, truth = cam.render(place(rng, cfg, how, r_nominal))
        frames.append((img, truth.center_px, truth.radius_px))
    crlb = crlb_px(Camera(cfg, seed), [f[1] for f in frames[: min(8, n)]])
    return frames, crlb, cfg.mark


def model_frames(maker, n: int, seed: int) -> tuple[list, float, str]:  # noqa: ANN001
    """Frames of an independent-model condition (``bench/imagemodel.py``), with its CRLB (RMS
    over the first 8 frames' bounds)."""
    rng = np.random.default_rng(seed)
    frames, bounds, mark = [], [], "circle"
    for i in range(n):
        scene = maker(rng)
        mark = scene.mark
        mu = imagemodel.expected(scene)
        frames.append((imagemodel.render(scene, rng, mu), scene.center_px, scene.radius_px))
        if i < 8:
            bounds.append(imagemodel.crlb_px(scene) ** 2)
    return frames, math.sqrt(statistics.mean(bounds)), mark


def run_condition(name: str, frames: list, crlb: float, mark: str, reps: int, expect_refusal: bool = False) -> dict:
    """Every method on the same frames: errors against the truth, failures, times."""
    n = len(frames)
    vcfg = VisionConfig(mark=mark)
    calls = {
        "nanoalign": lambda im, r: ours(im, vcfg),
        "Hough": lambda im, r: hough(im, r, cv2.HOUGH_GRADIENT),
        "Hough-ALT": lambda im, r: hough(im, r, cv2.HOUGH_GRADIENT_ALT),
        "Otsu+moments": lambda im, r: otsu_moments(im),
        "Otsu+MEC": lambda im, r: otsu_enclosing(im),
        "Otsu+ellipse": lambda im, r: otsu_ellipse(im),
    }
    out: dict = {"name": name, "n": n, "expect_refusal": expect_refusal}
    for method, fn in calls.items():
        times = []
        answers = []
        for rep in range(reps):
            per = []
            # the answers come from the first repetition; later ones only time (on 30 frames)
            for img, _, r_true in frames if rep == 0 else frames[:30]:
                im8 = img if img.dtype == np.uint8 or method == "nanoalign" else (img >> 4).astype(np.uint8)
                t0 = time.perf_counter()
                a = fn(im8, r_true)
                per.append(time.perf_counter() - t0)
                if rep == 0:
                    answers.append(a)
            times.append(statistics.median(per))
        errs, rerrs, nees, fails, reasons = [], [], [], 0, []
        for (img, centre, radius), a in zip(frames, answers):
            if method == "nanoalign":
                if not a.found:
                    fails += 1
                    reasons.append(a.reason)
                    continue
                x, y, r = a.center_px[0], a.center_px[1], a.radius_px
            else:
                if a is None:
                    fails += 1
                    continue
                x, y, r = a
            e = np.array([x - centre[0], y - centre[1]])
            if float(np.hypot(*e)) > FAIL_PX:
                fails += 1
                reasons.append(f"wrong by {float(np.hypot(*e)):.2f} px")
                continue
            errs.append(e)
            rerrs.append(r - radius)
            if method == "nanoalign":
                nees.append(float(e @ np.linalg.solve(a.covariance, e)))
        e2 = np.array([float(v @ v) for v in errs]) if errs else np.array([math.nan])
        out[method] = {
            "rms": math.sqrt(float(np.mean(e2))),
            "max": math.sqrt(float(np.max(e2))),
            "radius_rms": math.sqrt(float(np.mean(np.square(rerrs)))) if rerrs else math.nan,
            "fails": fails,
            "reasons": reasons,
            "times_s": times,
            "time_s": statistics.median(times),
            "nees": statistics.mean(nees) if nees else math.nan,
            "sq_errors": e2,
        }
    out["crlb"] = crlb
    return out


def fmt(x: float, digits: int = 4) -> str:
    return "—" if not math.isfinite(x) else f"{x:.{digits}f}"


def _time_cell(o: dict, hough: dict) -> str:
    ratios = [a / b for a, b in zip(o["times_s"], hough["times_s"])]
    return f"{statistics.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f})"


def tables(results: list[dict], n: int, reps: int) -> str:
    lines = [
        "| condition | RMS err px | max err px | radius err px | fails | CRLB px | RMS / CRLB | e·Σ⁻¹·e | ms / frame | time / Hough (spread) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        o = r["nanoalign"]
        ms = [t * 1e3 for t in o["times_s"]]
        fails = f"{o['fails']}/{r['n']}" + (" (refusals expected)" if r["expect_refusal"] else "")
        lines.append(
            f"| {r['name']} | {fmt(o['rms'])} | {fmt(o['max'])} | {fmt(o['radius_rms'], 3)} | {fails} | "
            f"{fmt(r['crlb'])} | {o['rms'] / r['crlb']:.2f} | {o['nees']:.2f} | "
            f"{statistics.median(ms):.2f} ({min(ms):.2f}-{max(ms):.2f}) | {_time_cell(o, r['Hough'])} |"
        )
    kept = [r for r in results if not r["expect_refusal"]]
    all_sq = np.concatenate([r["nanoalign"]["sq_errors"] for r in kept])
    circ = [r["nanoalign"]["sq_errors"] for r in kept if "cross" not in r["name"]]
    circ_sq = np.concatenate(circ) if circ else np.array([math.nan])
    times = [r["nanoalign"]["time_s"] for r in kept]
    lines.append("")
    lines.append(
        f"Over all conditions: RMS {math.sqrt(float(np.nanmean(all_sq))):.4f} px "
        f"(circles only {math.sqrt(float(np.nanmean(circ_sq))):.4f} px), "
        f"median time {statistics.median(times) * 1e3:.2f} ms; "
        f"{n} frames per condition; times: the median of {reps} repetitions (each a median over the frames), "
        f"the repetitions' range in brackets; time / Hough: per repetition, then the median."
    )
    refusals = [(r["name"], reason) for r in results for reason in r["nanoalign"]["reasons"]]
    if refusals:
        lines.append("")
        lines.append("Reasons given (condition: reason × count):")
        lines.append("")
        counts: dict = {}
        for name, reason in refusals:
            key = (name, re.sub(r"[0-9.]+", "#", reason))
            counts[key] = counts.get(key, 0) + 1
        for (name, reason), k in sorted(counts.items()):
            lines.append(f"- {name}: {reason} × {k}")
    lines.append("")
    lines.append("Baselines on the same frames (RMS centre error px, failures, time as a ratio to HOUGH_GRADIENT):")
    lines.append("")
    head = "| condition | " + " | ".join(METHODS[1:]) + " |"
    lines += [head, "| --- |" + " --- |" * (len(METHODS) - 1)]
    for r in results:
        cells = []
        for m in METHODS[1:]:
            o = r[m]
            cells.append(f"{fmt(o['rms'], 3)} ({o['fails']}) ×{o['time_s'] / r['Hough']['time_s']:.2f}")
        lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    hough_ms = statistics.median([r["Hough"]["time_s"] for r in results]) * 1e3
    lines.append("")
    lines.append(f"HOUGH_GRADIENT's median time in this run: {hough_ms:.2f} ms per frame.")
    return "\n".join(lines)


def write_docs(section: str) -> None:
    text = DOCS.read_text() if DOCS.exists() else "# Benchmarks\n"
    pattern = re.compile(r"^## Vision\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(text):
        text = pattern.sub(lambda _: section.rstrip() + "\n\n", text)
    else:
        text = text.rstrip() + "\n\n" + section.rstrip() + "\n"
    DOCS.write_text(text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100, help="frames per condition")
    ap.add_argument("--reps", type=int, default=5, help="timing repetitions")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--models", default="sim,model", help="sim (daemon/sim/camera.py), model (bench/imagemodel.py)")
    ap.add_argument("--only", nargs="*", help="run only these conditions")
    ap.add_argument("--write-docs", action="store_true", help="replace the Vision section of docs/benchmarks.md")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    models = args.models.split(",")
    plan = []
    if "sim" in models:
        plan += [("sim", name, False) for name in CONDITIONS]
    if "model" in models:
        plan += [("model", name, False) for name in MODEL_CONDITIONS]
        plan += [("model", name, True) for name in MODEL_REFUSALS]
    if args.only:
        plan = [p for p in plan if p[1] in args.only]
    results: dict[str, list[dict]] = {"sim": [], "model": []}
    for i, (model, name, refusal) in enumerate(plan):
        t0 = time.perf_counter()
        seed = args.seed + zlib.crc32(f"{model}/{name}".encode()) % 100_000  # the same frames in any selection
        if model == "sim":
            frames, crlb, mark = sim_frames(name, args.n, seed)
        else:
            maker = MODEL_REFUSALS[name] if refusal else MODEL_CONDITIONS[name]
            frames, crlb, mark = model_frames(maker, args.n, seed)
        res = run_condition(name, frames, crlb, mark, args.reps, refusal)
        results[model].append(res)
        o = res["nanoalign"]
        print(
            f"{model:5s} {name:32s} rms {o['rms']:.4f} max {o['max']:.4f} fails {o['fails']} crlb {crlb:.4f} "
            f"ratio {o['rms'] / crlb:.2f} nees {o['nees']:.2f} {o['time_s'] * 1e3:.2f} ms "
            f"x{o['time_s'] / res['Hough']['time_s']:.2f} Hough ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
        for reason in sorted(set(o["reasons"]))[:4]:
            print(f"      {reason}", flush=True)
    text = []
    for model, title in (("sim", SIM_TITLE), ("model", MODEL_TITLE)):
        if results[model]:
            text.append(title + "\n\n" + tables(results[model], args.n, args.reps))
    table = "\n\n".join(text)
    print()
    print(table)
    if args.write_docs:
        write_docs(SECTION_HEAD + table + "\n" + SECTION_TAIL)
    return 0


SIM_TITLE = "#### The simulated camera (`daemon/sim/camera.py`)"
MODEL_TITLE = "#### The independent image model (`bench/imagemodel.py`)"


SECTION_HEAD = """## Vision

### Finding the fiducial's centre (Section 5) — `bench/vision.py`

```
.venv/bin/python bench/vision.py --write-docs --n 100 --reps 5   # both image models, ~6 min idle
```

Two image models, side by side, so that tuning to one shows in the other. The simulated camera
(`daemon/sim/camera.py`: 768 × 494, 8 bit, mark radius 53.3 px, Gaussian blur 1 px, read noise 2,
shot-noise gain 0.02, ring-light fall-off 15 % unless the condition says otherwise) and the
independent image model (`bench/imagemodel.py`, written separately: 768 × 494, a defocus-disk
point spread of radius 1.5 px integrated over each pixel, Poisson shot noise at 6000 e⁻ full well
plus 12 e⁻ read noise, vignetting 25 % about an off-centre axis times a 6 %/4 % gradient,
background 170 and mark 35 grey levels, mark radius 60–200 px unless the condition says
otherwise; "partial" = that fraction of the circumference outside the frame, "occluded" = an
opaque straight strip over that fraction, at the mark's level, a middle level or brighter than
the mask). Random sub-pixel centres; `find_fiducial` with the default `VisionConfig` (only
`mark` set for crosses). A failure is `found=False` or an answer more than 1 px off; on the
"mostly outside" condition a refusal is the right answer. "e·Σ⁻¹·e" is the mean normalised
error with the reported covariance (2 when it is honest). Each model's Cramér–Rao bound is its
own (Fisher information of its expected image and noise). Times on one thread
(`cv2.setNumThreads(1)`) on a shared 2-core VM: the median of the repetitions (each a median over
the frames) with their range; "time / Hough" is the ratio to HOUGH_GRADIENT on the same frames,
per repetition, then the median (range in brackets).

"""

SECTION_TAIL = """
What the figures say (100 frames per condition, the run above):
- No failures, no wrong answers: every frame's centre is within 0.07 px of the truth.
- Circles: RMS error 1.1-1.5x the Cramér-Rao bound wherever noise dominates (read noise 2-10,
  blur, contrast 20, bright, uneven light); dust 1.8x and partial marks 1.5x (fewer clean edge
  points than the bound's model assumes). "clean" is 0.0008 px: the pipeline's own systematic
  floor (interpolation, the logistic edge model), far below any other condition.
- Short of the targets: over all circle conditions the RMS is 0.012 px, not 0.010, and
  "contrast 20" is 0.031 px, above 0.02 px — but its bound is 0.027 px: with the camera's
  default noise (read 2 + shot) no unbiased estimator reaches 0.02 px on a 20-grey-level edge.
  Read noise 10 (0.018 px, bound 0.015 px) is the other one above 0.01 px.
- The covariance: e·Σ⁻¹·e is 1.84-2.20 on the circle conditions without dust in
  the run above except "bright" (2.43), and 2.86 with dust (dust the rejection keeps biases a few
  frames more than the scatter shows). With 100 frames the mean of a chi-square with 2
  degrees of freedom scatters by ±0.2 (±10 %) by itself; over 400 frames per condition on two
  other seeds it is 1.9-2.2 (seed 11) and 1.65-1.9 (seed 23) on every circle condition, dust
  2.1 and 2.0, clean 2.35-2.45 (before: 2.05-2.4 on seed 11, dust 2.25). Repeated frames at one
  position put the reported variance within 0.8-1.08x of the measured one.
- Time: about 0.95 ms per circle frame on one thread (≤ 2 ms), 0.85-0.98x
  HOUGH_GRADIENT's time in the same run (given the true radius ±30 % and a 5x5 Gaussian
  pre-blur; 0.49x at read noise 10, where Hough itself slows down; 0.79-0.93x before the
  noise-propagated covariance, ~0.03 ms per frame), which is ~100x less
  accurate and fails on low contrast and heavy noise. It was 1.1-1.3 ms and 1.0-1.2x Hough
  before the per-frame calls were cut from ~700 to ~500 (profile of 300 frames): the noise SD
  from a histogram of the shrunk 8-bit frame instead of a sort, the polarity and the mark's
  level from two OpenCV images instead of full-frame numpy passes, the lookup table,
  threshold and inversion as one threshold when no intermediates are kept, two robust
  background iterations instead of three (the third moved no centre by more than 0.002 px),
  spoke sample positions from one cached-geometry matrix product, the area-balance edges and
  the Kåsa fit each from one product of moments, the edge model's width iterations solving
  only for the three coefficients they use, and no Gauss-Newton polish of the first pass's
  circle (it only places the model pass's windows). Not yet 0.8x everywhere (0.84-0.86x on
  most conditions, dust 0.93x, partial marks 0.89x; run-to-run scatter on this shared machine
  is about ±0.05): what is left is still per-call overhead (~500 calls), spread over the
  background fit (~0.07 ms), the edge model (~0.09 ms), the two spoke samplings (~0.09 ms,
  mostly cv2.remap) and the robust circle fits (~0.08 ms).
- How the covariance is made (it was 2.2-2.6, dust 3.0, before): each spoke's edge radius is a
  linear function of its samples (the edge model's shared least-squares solve), and each sample
  a bilinear mixture of pixels, so two samples d apart covary by sigma^2 K(d), K the triangle
  kernel's autocorrelation averaged over sub-pixel position and direction (K(0) = 4/9). That
  gives each edge's variance, the correlation of neighbouring spokes (they share pixels on the
  window's inner side) and, through tr((I - H) K), what the profiles' misfits say about the
  pixel noise sigma^2: the samples' sharing of pixels makes the misfit-based noise per sample
  ~2/3 of what the edge estimate sees, the factor that a per-spoke misfit variance was missing
  (0.63x). sigma^2 is pooled over all inlier profiles (thousands of degrees of freedom instead
  of a few hundred residuals, so it does not fluctuate from frame to frame), after removing the
  misfit common to all spokes in proportion to their contrast (the logistic model's own shape
  error, which otherwise makes "clean" and blur 3 pessimistic). The centre's covariance is the
  circle fit's sandwich; it is scaled up only when the edge points scatter more than this
  predicts (dust kept by the rejection). Still approximate: the kernel is averaged over
  sub-pixel positions (the true variance varies with the position by a few per cent), shot
  noise enters as one pooled level, the first pass's leak (~3 % of the variance) and the
  sub-pixel systematic floor (~0.001 px, which adds ~0.1-0.2 to e·Σ⁻¹·e at read noise 2) are
  not modelled. Cost: ~0.03 ms per frame more than the residual-based covariance.
- Crosses: 0.0040 px (default camera) and 0.0129 px (noise 5, blur 2), 1.2-1.3x their bound
  (before: 0.0117 and 0.0231 px, 2.4-3.5x, with the centroid of each profile across a bar,
  which weighs the noise of the whole window). Each bar is now measured from the pixels
  themselves: one pixel column (row) per profile across an arm, away from the crossing and the
  bar's end by 1 px + 2 edge widths, fitted by least squares with a two-edge model (the
  Gaussian-blurred bar integrated over the pixel's box, exact for a bar along a pixel axis;
  level, illumination slope, contrast and offset per profile, half-width and edge width per
  bar), Gauss-Newton with one design per distinct sub-pixel shift; a robust line through the
  profiles' centres weighted by their variances; the centre where the two lines cross. The
  centroid pass remains only to place the profiles. Fitting interpolated samples with the
  circle's logistic step instead left a pixel-locking bias that does not average out along a
  bar parallel to the pixels (0.002 px at blur 1, 0.018 px at blur 0.3); with the pixel model
  the noise-free floor is 0.0013-0.002 px for blur 0.2-1.5 (at blur 0.3 with the default
  noise, 30 frames: 0.0026 px, the centroid 0.012 px). Bars more than ~11 degrees off the pixel axes are profiled along their normal by
  interpolation instead (the sub-pixel phase then varies along the bar and the bias averages
  out), with the samples' shared pixels in the covariance. On rotated crosses (0-44 degrees,
  read noise 2, 8 frames per angle, rendered by 4 x 4 sub-sampling; not in the table) the
  error is 0.0024-0.0041 px (before 0.0066-0.0103 px), 0.001 px without noise; over 25
  frames at 3 and at 30 degrees e·Σ⁻¹·e is 1.7 and 1.1 (the interpolated profiles' covariance
  errs on the safe side; 8 frames per angle scatter too much to say more).
  The covariance is the pixel noise pooled from the profiles' misfits, propagated through each
  profile's fit, the line fits and the crossing (neighbouring pixel profiles share no pixels),
  scaled up when the centres scatter about their line more than predicted: e·Σ⁻¹·e 1.86 and
  2.08 here (2.54 and 2.72 before), 1.9 and 2.1 over 150 frames on another seed. Time
  1.72-1.79 ms, 2.05-2.23x HOUGH_GRADIENT (1.47 ms and 1.85x before): the coarse search
  (~0.45 ms) and some 30 numpy calls per Gauss-Newton iteration, not the arithmetic.
  Not reached: 1.2-1.3x is where the circles are, not the bound: the crossing, the bar ends
  (whose edges the bound counts too) and the profiles' far tails are left out; and the cross's
  reported "radius" (half arm length, from the coarse outline) is still only good to ~1.5 px.
- The Otsu baselines are 4-20x less accurate and fail outright under uneven light, low
  contrast and partial marks; HOUGH_GRADIENT_ALT is both slower and less accurate than HOUGH_GRADIENT.
"""

if __name__ == "__main__":
    raise SystemExit(main())
