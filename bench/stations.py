"""Each shipped camera driver serving a running daemon, started as a user would (README commands):

    nanoalign stage --config <station.toml> --listen tcp/127.0.0.1:P1
    nanoalign daemon --config configs/daemon.toml --connect tcp/127.0.0.1:P1 --listen tcp/127.0.0.1:P2
    nanoalign ctl status --connect tcp/127.0.0.1:P2       # until "mark": {"found": true, ...}
    nanoalign ctl home --wait 30 --connect tcp/127.0.0.1:P2

for the simulator (configs/sim.toml), the OpenCV driver on a lossless video of the simulated mark
(configs/stage-opencv.toml) and pylon's emulated Basler camera serving PNGs
(configs/stage-basler.toml, PYLON_CAMEMU=1; skipped without pypylon). The video and PNGs show the
mark at (400.25, 240.75) px; the simulator's is at (383.5, 246.5).

    python bench/stations.py
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from daemon.io.zenoh_session import free_port  # noqa: E402
from daemon.sim.frames import render_frames, write_frames  # noqa: E402

NANOALIGN = str(Path(sys.executable).with_name("nanoalign"))


def run_station(name: str, config: Path, work: Path, env: dict[str, str] | None = None) -> str:
    p1, p2 = free_port(), free_port()
    e = {**os.environ, **(env or {})}
    stage = subprocess.Popen([NANOALIGN, "stage", "--config", str(config), "--listen", f"tcp/127.0.0.1:{p1}"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, env=e)
    daemon = subprocess.Popen([NANOALIGN, "daemon", "--config", str(ROOT / "configs/daemon.toml"), "--connect",
                               f"tcp/127.0.0.1:{p1}", "--listen", f"tcp/127.0.0.1:{p2}"], cwd=work,
                              stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    ctl = [NANOALIGN, "ctl", "--connect", f"tcp/127.0.0.1:{p2}"]
    try:
        t0, mark = time.monotonic(), None
        while time.monotonic() - t0 < 60:
            out = subprocess.run([*ctl[:2], "status", *ctl[2:]], capture_output=True, text=True)
            if out.returncode == 0:
                st = json.loads(out.stdout)
                mark = st.get("mark")
                if mark and mark["found"]:
                    break
        home = subprocess.run([*ctl[:2], "home", "--wait", "30", *ctl[2:]], capture_output=True, text=True)
        homed = home.returncode == 0
        return (f"{name:8} mark.found={bool(mark and mark['found'])} center_px="
                f"{[round(v, 3) for v in mark['center_px']] if mark and mark['found'] else None} "
                f"stage_alive={st['stage_alive']} home={'ok' if homed else 'FAILED'} "
                f"({time.monotonic() - t0:.1f} s)")
    finally:
        for p in (daemon, stage):
            p.terminate()
            p.wait(15)


def main() -> int:
    with tempfile.TemporaryDirectory(prefix="nanoalign-stations-") as d:
        work = Path(d)
        frames = render_frames(30, (400.25, 240.75))
        video = write_frames(work / "mark.avi", frames)
        folder = write_frames(work / "frames", frames[:5])
        opencv = work / "opencv.toml"
        opencv.write_text((ROOT / "configs/stage-opencv.toml").read_text().replace('"mark.avi"', f'"{video}"'))
        print(run_station("sim", ROOT / "configs/sim.toml", work))
        print(run_station("opencv", opencv, work))
        try:
            import pypylon  # noqa: F401
        except ImportError:
            print("basler   skipped: pypylon is not installed")
            return 0
        basler = work / "basler.toml"
        basler.write_text(re.sub(r'image_folder = ""', f'image_folder = "{folder}"',
                                 (ROOT / "configs/stage-basler.toml").read_text()))
        print(run_station("basler", basler, work, env={"PYLON_CAMEMU": "1"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
