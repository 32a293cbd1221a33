"""Exposure scores of the systemd units (`systemd-analyze security --offline=yes`), now and at an
earlier git revision, with what still counts against each unit.

    python bench/systemd_score.py                 # configs/systemd/*.service
    python bench/systemd_score.py --before d572f2d  # and the units as they were at that commit

Needs systemd-analyze (Debian: apt-get install systemd; it runs without systemd as init).
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("nanoalign.service", "nanoalign-stage.service")


def score(path: Path) -> tuple[float, str, list[str]]:
    out = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(path)], capture_output=True,
                         text=True, timeout=60)
    text = out.stdout + out.stderr
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+) (\w+)", text)
    if not m:
        raise SystemExit(text)
    open_items = [ln.split()[1] for ln in text.splitlines() if ln.startswith("✗")]
    return float(m.group(1)), m.group(2), open_items


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", help="a git revision whose units to score too")
    args = ap.parse_args()
    if shutil.which("systemd-analyze") is None:
        sys.exit("systemd-analyze not found (Debian: apt-get install systemd)")
    with tempfile.TemporaryDirectory() as tmp:
        for name in NAMES:
            now = score(ROOT / "configs" / "systemd" / name)
            line = f"{name:26} now {now[0]:.1f} {now[1]}"
            if args.before:
                old = Path(tmp) / name
                old.write_text(subprocess.run(["git", "show", f"{args.before}:configs/systemd/{name}"], cwd=ROOT,
                                              capture_output=True, text=True, check=True).stdout)
                before = score(old)
                line += f"   (at {args.before}: {before[0]:.1f} {before[1]})"
            print(line)
            print(f"    still open: {', '.join(now[2])}")


if __name__ == "__main__":
    main()
