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
is sqrt(trace of the (cx, cy) block of I^-1), RMS over the first ``CRLB_FRAMES`` (64) frames of a
condition (the frames are drawn independently, so these are a random sample of them; with the
radius drawn from 60-200 px one frame's bound differs from another's by up to 1.8x, and 8 frames
left the condition's bound ±15 % uncertain, 64 leave ±2 %). For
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
#: frames of a condition whose Cramér-Rao bounds are computed (module docstring)
CRLB_FRAMES = 64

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
    crlb = crlb_px(Camera(cfg, seed), [f[1] for f in frames[: min(CRLB_FRAMES, n)]])
    return frames, crlb, cfg.mark


def model_frames(maker, n: int, seed: int) -> tuple[list, float, str]:  # noqa: ANN001
    """Frames of an independent-model condition (``bench/imagemodel.py``), with its CRLB (RMS
    over the first ``CRLB_FRAMES`` frames' bounds)."""
    rng = np.random.default_rng(seed)
    frames, bounds, mark = [], [], "circle"
    for i in range(n):
        scene = maker(rng)
        mark = scene.mark
        mu = imagemodel.expected(scene)
        frames.append((imagemodel.render(scene, rng, mu), scene.center_px, scene.radius_px))
        if i < CRLB_FRAMES:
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
What the figures say (100 frames per condition, the run above; the accuracy figures are
deterministic for the seed, the times are not: the 2-core machine ran at a load average of
8–14 during this run (other benchmarks and daemons on the machine), so the ms figures are inflated
several times over and even the same-run ratios to Hough scatter from 0.3 to 2 between
neighbouring conditions; the speed figures below come from a separate interleaved run):
- **Failures: none** on any circle condition of either model where at least 55 % of the
  circumference is visible: radius 8–250 px (the coarse region only seeds the fit; the radius
  limits apply to the fitted circle), 20–45 % of the circumference outside the frame, 10–25 %
  covered by a straight strip at any level, dust and a scratch, contrast 20, either polarity,
  vignetting 0.6 with a 30 % gradient, 12-bit frames in uint16, shot noise at 1500 e⁻. Mostly
  outside (55–70 % out): refused on every frame, "the mark is mostly outside the frame (30–45 %
  of its edge inside; min_coverage 0.5)". Before this work the independent set's failures were
  13 %, and partial/covered marks were 0.06–0.1 px RMS.
- **Against each model's own Cramér–Rao bound**: simulated camera 1.01–1.35× on every circle
  condition ("clean" 1.88× is the 8-bit rounding alone, 0.0008 px); independent model
  1.15–1.45× on every circle condition (target ≤ 1.5×: met); partial 20–40 % 1.18× and
  40–45 % 1.40×, occluded 10–25 % 1.44× (target ≤ 2×: met). The two models agree within
  ~0.2 in the ratio on the conditions they share (noise, blur/defocus, contrast 20, bright,
  uneven light, dust, partial), so nothing here is tuned to one camera.
- **Overall RMS**: independent model: **0.0057 px** over all conditions, 0.0059 px over the
  circles (target ≤ 0.007: met). Simulated camera, circles: 0.0106 px — not met, and no
  unbiased estimator could meet it: the twelve circle conditions' own bounds have an RMS of
  **0.0099 px** (contrast 20: 0.027, read noise 10: 0.015), and those two conditions sit at
  1.01× and 1.09× of them; the other ten circle conditions together are 0.0058 px.
- **Covariance**: e·Σ⁻¹·e 1.54–2.28 on the simulated camera's circles, 1.76–2.55 on the
  independent model's: back-lit 2.55 and 12-bit 2.51 above the target's 2.5 (**not met**;
  radius 60–200 2.38, radius 200 2.34). The noise part of the covariance is not what is low:
  40 noisy frames of each of 3 radius-200 scenes scatter by 0.82–0.89 of the reported variance,
  30 of each of 6 back-lit scenes by 0.73–1.28 (mean 0.91). The excess is a bias that differs
  from scene to scene, 0.0003–0.0009 px (0.3–0.6 of the centre's SD, which is only 0.0013 px
  on these large marks): 0.0001–0.0004 px of it on noise-free frames, and part of it the edge
  estimator's response to a defocus disk's edge, 0.96–0.98 of a shift (docs/vision.md), which
  leaves 2–4 % of the first pass's 0.01–0.03 px error in the centre. A further model pass when
  the centre moved by more than 8 of its SDs brought back-lit to 2.24 and 12-bit to 2.42 but
  ran on 35–90 % of the frames; not kept. A shorter arc gets a larger covariance, and an honest
  one: the sandwich runs over the used spokes only (partial 40–45 %: 2.24; the unit test
  `test_coverage_and_covariance_grow_with_a_shorter_arc` checks the growth and the scatter).
  A covariance floor was tried on paper and not applied: a per-axis floor f² of
  (0.0003 px)², the smallest of the biases measured, would bring back-lit to ≈ 2.45 and 12-bit
  to ≈ 2.43 but read noise 2 (1.54) to ≈ 1.52 and clean (2.03) to ≈ 1.58 (estimated as
  RMS² / (RMS² / e·Σ⁻¹·e + f²) from the figures above), and the simulated camera's Gaussian
  edge has no such bias to model; the two excesses over 2.5 (0.05 and 0.01) are inside the
  sampling error of a 100-frame mean of e·Σ⁻¹·e (about ± 0.2: a χ² with 2 degrees of freedom
  has an SD of 2), so nothing here would be fitting more than noise. Left as it is.
- **Crosses**: 1.15–1.19× their bound on the simulated camera, 1.33× on the independent model,
  a cross with 20–50 % of an arm outside the frame 1.43× (0 failures). A cross with an arm
  covered by a bright strip: **0.0051 px RMS, 1.78× its bound, e·Σ⁻¹·e 1.90** (was 0.0208 px,
  7.2×, 5.0; target ≤ 2× for a covered mark: met, ≤ 1.5×: not). What fixed it: each bar's
  profiles are linearised about a robust line through their centres instead of one median
  offset (a first pass pulled by the covered arm gave a guess line with the wrong slope, and
  the profiles far along the bar, linearised a pixel from it, bowed by up to 0.24 px); the
  windows stop short of a cover's edge found in a bar's median profile (where it runs parallel
  to the other bar, 9–20 px beyond its edge, through all its profiles); and profiles beside a
  covered stretch are left out. The worst frame is now 0.017 px off (was 0.144).
- **Speed — the compiled kernels (docs/vision.md, "Compiled kernels"): 2.3× faster, the
  absolute targets met, 2× Hough not everywhere.** Interleaved in one process
  (`bench/vision_speed.py --before df036a1 "sim:read noise 2" "model:R 53 (paper's hole)"
  "model:R 200"`: 40 frames × 5 repetitions; the vision code before this work (df036a1), this
  code and HOUGH_GRADIENT on the same frames, the order of the first two alternated; two runs,
  12:45–12:46 UTC, load average 4.4–6.7): this code / the code before, per frame, median:
  0.43–0.44 (simulated camera, read noise 2; independent model, radius 53), 0.52–0.54 (radius
  200). Medians 0.74–0.88 ms (read noise 2), **0.81–0.83 ms at radius 53**, **1.39–1.72 ms at
  radius 200**; fastest calls 0.64–0.72, 0.64–0.68 and 1.06–1.19 ms. This code / Hough:
  0.49–0.52, 0.51–0.53, 0.20–0.26. Targets: ≤ 1.0 ms at radius 53: **met**; ≤ 2 ms at radius
  200: **met**; ≥ 2× faster than Hough on every circle condition: **not met**. Over all 27
  circle conditions (the same command with every circle condition of both models, 20 frames ×
  3 repetitions, 12:46–12:49 UTC, load 4.4–6.5) this code / Hough, per frame: 0.16–0.49 on 12
  of them (radius 53 0.49 in this run, 0.51–0.53 in the longer runs above; radius 60–200 0.43, 200 0.24, 230–250 0.16, read noise 10 0.38,
  shot noise 0.35, defocus 0.42, contrast 20 0.38, back-lit 0.35, vignetting 0.41, dust +
  scratch 0.41, occluded 0.44), but 0.51–0.58 on the others: the simulated camera's other eleven
  conditions 0.52–0.57 (its frames are the cheapest for Hough: 1.3–1.7 ms), radius 8–20 0.54,
  partial 20–40 % 0.51, 40–45 % 0.58, 12-bit 0.56 (Hough is given the frame shifted to 8 bits;
  this code converts it to float). This code / the code before: 0.34–0.54 on every condition.
  What was compiled: every stage's numpy glue (spoke positions, both edge estimators, the spoke
  fit, the model pass's spoke choice, the covariance and its noise tables, the illumination
  fit, the noise SD, the coarse search's standing-out pixels and flattened frame, the seed's
  Kåsa and RANSAC fits, integer-frame conversion); what is left is OpenCV's own work (shrinking
  the frame, block means, morphology, contours, two remaps: about 0.2 ms of the 0.65–0.8) and
  Python's between the stages. Found on the way: the spoke trig and window caches held 32
  entries, so a bench condition's 40 frames of different radii missed on every call (now 256
  and 128), the covariance's noise tables took 0.3 ms on a miss (now 0.05 ms compiled), and
  OpenCV's remap doubled its time on spokes that leave the frame (their positions are now
  clamped into the box: their profiles are never used). The numpy path (without numba, or
  `NANOALIGN_NO_JIT=1`) is the code before, as fast as it was; both paths give the same
  results (3e-13 px apart on every condition). Precision is unchanged: every figure of the
  tables above equals the run before this work to the digits shown. Crosses are not compiled
  (4–7 ms; Hough finds no circle there and returns early, so its ratio means nothing).
  HoughCircles is ~100× less accurate on every condition and fails on low contrast, heavy noise
  and large radii.
- What the independent model found, and what fixed it: the illumination surface was fitted to
  all blocks but the extreme tenth, so a mark covering a third of the frame pulled it into a
  bowl and flipped the polarity (radius ≥ 180 px: refused); it now starts on the frame's outer
  ring of blocks near their median. A straight structure merged with the mark bent the seed
  circle; the seed is now RANSAC on the outline (triples near and far along it) when the Kåsa
  circle does not fit every outline pixel, and an edge search along the spokes takes over when
  the first pass finds the edge on too few spokes. Next to a covered stretch the cover's own
  blurred edge leaned into the profiles (0.08 px bias at 34 px radius): a guard band of
  1 px + 2 edge widths now sits beside every rejected run longer than 12 px. The relative step
  of the edge model came from the coarse region's 90th-percentile level, which vignetting plus
  a gradient shifts (bias along the gradient, e·Σ⁻¹·e 3.3); it now comes from the first pass's
  own edge levels (2.15). Windows 14 px + 5 edge widths instead of 8 (the levels pinned down:
  1.34 → 1.24× at radius 53 on the independent model, 1.57 → 1.38× at defocus 4), small marks'
  windows reaching 0.8 of the radius inwards instead of 0.5 (radius 8–20: 1.60 → 1.28×),
  max_spokes 1100 instead of 720 (radius 200: 1.43 → 1.30×). Tried and dropped: fitting a
  last pass with the edge's own measured profile instead of the logistic step (no gain on
  the defocus disk: the logistic's shape is not what limits it).
- The Otsu baselines are 4–20× less accurate and fail outright under uneven light, low
  contrast, partial and covered marks and small radii; HOUGH_GRADIENT_ALT is both slower and
  less accurate than HOUGH_GRADIENT.
"""

if __name__ == "__main__":
    raise SystemExit(main())
