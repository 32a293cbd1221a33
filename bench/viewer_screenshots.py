"""Look at a recording the way a person does: open it in the real Rerun viewer, headless with
software Vulkan, and save screenshots of both tabs of the default blueprint.

    python bench/viewer_screenshots.py --out shots/                 # makes a recording first
    python bench/viewer_screenshots.py --rrd run.rrd --out shots/   # or uses yours

Making the recording: the stage and the daemon as processes on loopback, then home, a short
characterisation (--repetitions, default 10), identification and three alignments.
Needs Debian's mesa-vulkan-drivers (lavapipe); docs/viewer.md has the commands.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon.client import Station  # noqa: E402
from daemon.errors import NanoalignError  # noqa: E402
from daemon.io.processes import end_process, spawn_daemon, spawn_stage  # noqa: E402
from daemon.io.recording import default_blueprint  # noqa: E402
from daemon.io.zenoh_session import free_port  # noqa: E402

LVP = "/usr/share/vulkan/icd.d/lvp_icd.x86_64.json"


def make_recording(work: Path, repetitions: int) -> Path:
    rrd = work / "session.rrd"
    sp, dp = free_port(), free_port()
    stage = spawn_stage(None, sp, seed=1)
    daemon = spawn_daemon(None, sp, dp, record=rrd, cwd=work)
    try:
        with Station.connect("sim1", f"tcp/127.0.0.1:{dp}") as st:
            st.wait_status(lambda s: s.mode == "idle" and s.target_px is not None, 60.0)
            def run(what, call):
                # a loaded machine may fault a procedure ("stage gone"): reset and try again once
                for attempt in (1, 2):
                    try:
                        r = call()
                    except NanoalignError as exc:
                        print(f"{what}: {exc}")
                        st.reset()
                        st.wait_status(lambda s: s.mode == "idle" and s.stage_alive, 30.0)
                        continue
                    print(f"{what}: {'ok' if r.success else r.reason}")
                    if r.success or attempt == 2:
                        return r
                    st.reset()

            run("home", lambda: st.home(wait=60))
            run("characterize", lambda: st.characterize(repetitions, wait=600))
            run("identify", lambda: st.identify(wait=300))
            for t in ((403.75, 236.0), (348.5, 261.25), (383.9, 247.2)):
                run(f"align {t}", lambda t=t: st.align(t, wait=120))
    finally:
        for p in (daemon, stage):
            end_process(p, timeout_s=30)
    return rrd


def screenshots(rrd: Path, out: Path, size: str) -> list[Path]:
    import rerun as rr

    env_ok = os.environ.get("VK_ICD_FILENAMES") or (os.environ.setdefault("VK_ICD_FILENAMES", LVP) and True)
    assert env_ok
    if not os.environ.get("XDG_RUNTIME_DIR"):
        xdg = Path(tempfile.mkdtemp(prefix="xdg-"))
        os.environ["XDG_RUNTIME_DIR"] = str(xdg)
    exe = Path(sys.executable).with_name("rerun")
    subprocess.run([str(exe), "analytics", "disable"], capture_output=True, check=False)
    out.mkdir(parents=True, exist_ok=True)
    viewer = rr.Viewer.spawn(headless=True, port=free_port(), hide_welcome_screen=True, executable_path=str(exe),
                             extra_args=["--window-size", size])
    shots = []
    try:
        viewer.open(str(rrd))
        deadline = time.monotonic() + 60
        while not viewer.get_state().recordings and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(3.0)  # let the viewer load the chunks and lay out the views
        shots.append(out / "alignment.png")
        viewer.save_screenshot(str(shots[-1]))
        # the calibration tab: make it the active tab of the recording's blueprint
        bp = viewer.get_blueprint(of="recording")
        for path, comp in bp.blueprint.items():
            c = comp.get("ContainerBlueprint", {})
            if c.get("container_kind") == "Tabs" and len(c.get("contents", [])) > 1:
                viewer.set_blueprint({path: {"ContainerBlueprint": {**c, "active_tab": c["contents"][1]}}},
                                     of="recording", mode="partial")
        time.sleep(3.0)
        shots.append(out / "calibration.png")
        viewer.save_screenshot(str(shots[-1]))
    finally:
        viewer.quit()
    return shots


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rrd", type=Path, help="a recording to look at (default: make one)")
    ap.add_argument("--keep", type=Path, help="where to keep the recording it makes")
    ap.add_argument("--out", type=Path, default=Path("viewer-shots"))
    ap.add_argument("--repetitions", type=int, default=10)
    ap.add_argument("--window-size", default="1600x1000")
    args = ap.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="nanoalign-shots-"))
    work.mkdir(parents=True, exist_ok=True)
    rrd = args.rrd or make_recording(work, args.repetitions)
    print(f"recording {rrd} ({rrd.stat().st_size / 1e6:.1f} MB)")
    for p in screenshots(rrd, args.out, args.window_size):
        print(f"saved {p}")


if __name__ == "__main__":
    main()
