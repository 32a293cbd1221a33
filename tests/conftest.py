"""Fixtures shared by the unit and system tests."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

RERUN = str(Path(sys.executable).with_name("rerun"))


@pytest.fixture(scope="session")
def rerun_cli_env(tmp_path_factory) -> dict[str, str]:
    """Environment for the rerun CLI: its own config dir with analytics switched off.

    The CLI (not the SDK) starts Rerun's usage analytics, which read ``analytics.json`` from
    the XDG config dir; with it disabled nothing is sent.
    """
    root = tmp_path_factory.mktemp("rerun-home")
    env = dict(os.environ, XDG_CONFIG_HOME=str(root / "config"), XDG_DATA_HOME=str(root / "data"))
    subprocess.run([RERUN, "analytics", "disable"], env=env, check=True, capture_output=True, timeout=60)
    cfg = json.loads((root / "config" / "rerun" / "analytics.json").read_text())
    assert cfg["analytics_enabled"] is False
    return env


@pytest.fixture()
def verify_rrd(rerun_cli_env) -> Callable[[str | Path], None]:
    """``verify_rrd(path)``: `rerun rrd verify` passes (the file is complete, footer included)."""

    def verify(path: str | Path) -> None:
        out = subprocess.run([RERUN, "rrd", "verify", str(path)], env=rerun_cli_env, capture_output=True,
                             text=True, timeout=60)
        assert out.returncode == 0, out.stdout + out.stderr

    return verify
