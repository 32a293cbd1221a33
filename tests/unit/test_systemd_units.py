"""The systemd units in configs/systemd: hardened (systemd-analyze security) and valid
(systemd-analyze verify), with what the loop needs kept. Skipped without systemd-analyze."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from daemon.io.systemd import EXIT_CONFIG

UNITS = Path(__file__).resolve().parents[2] / "configs" / "systemd"
NAMES = ("nanoalign.service", "nanoalign-stage.service")
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed "
                                   "(Debian: apt-get install systemd; it runs without systemd as init)")


def exposure(unit: Path) -> float:
    out = subprocess.run([ANALYZE, "security", "--offline=yes", str(unit)], capture_output=True, text=True,
                         timeout=60)
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", out.stdout + out.stderr)
    assert m, out.stdout + out.stderr
    return float(m.group(1))


@needs_analyze
@pytest.mark.parametrize("name", NAMES)
def test_units_are_hardened(name: str) -> None:
    assert exposure(UNITS / name) <= 2.0


@needs_analyze
def test_units_verify(tmp_path: Path) -> None:
    # verify wants the executable to exist: point it at this installation's nanoalign
    exe = Path(sys.executable).with_name("nanoalign")
    if not exe.exists():
        pytest.skip(f"no nanoalign entry point next to {sys.executable}")
    for name in NAMES:
        (tmp_path / name).write_text((UNITS / name).read_text().replace("/opt/nanoalign/.venv/bin/nanoalign", str(exe)))
    out = subprocess.run([ANALYZE, "verify", "--man=no", *(str(tmp_path / n) for n in NAMES)], capture_output=True,
                         text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.parametrize("name", NAMES)
def test_units_keep_what_the_loop_needs(name: str) -> None:
    text = (UNITS / name).read_text()
    lines = {ln.split("=", 1)[0]: ln.split("=", 1)[1] for ln in text.splitlines() if "=" in ln and not ln.startswith("#")}
    assert lines["RestartPreventExitStatus"] == str(EXIT_CONFIG)  # a config error is not restarted in a loop
    assert lines["IPAddressAllow"] == "localhost" and lines["IPAddressDeny"] == "any"
    assert "AF_INET" in lines["RestrictAddressFamilies"] and "AF_UNIX" in lines["RestrictAddressFamilies"]
    assert "RestrictRealtime" not in lines  # real-time scheduling stays possible (LimitRTPRIO=)
    assert "~@resources" not in text  # sched_setscheduler() allowed
    assert lines["User"] == "nanoalign" and lines["ConfigurationDirectory"] == "nanoalign"
    if name == "nanoalign.service":
        assert lines["StateDirectory"] == "nanoalign" and lines["Type"] == "notify"
