"""What an operator sees: the `nanoalign` command line and the Python client (docs/api.md's
example) against a real daemon and stage on free loopback ports."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from daemon import paper
from daemon.control import identify_characteristic_matrix
from daemon.io.calibration import save_characteristic_matrix
from daemon.io.processes import end_process, spawn_daemon, spawn_stage
from daemon.io.systemd import EXIT_CONFIG
from daemon.io.zenoh_session import free_port

pytestmark = pytest.mark.system
DOCS = Path(__file__).resolve().parents[2] / "docs"


def nanoalign(*args: str, timeout_s: float = 60.0, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "daemon.cli", *args], capture_output=True, text=True,
                          timeout=timeout_s, cwd=cwd)


@pytest.fixture(scope="module")
def daemon_port(tmp_path_factory) -> Iterator[int]:
    work = tmp_path_factory.mktemp("operator")
    a = np.asarray(paper.TABLE4_CASE_I)
    moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0], [5.0, 5.0]])
    save_characteristic_matrix(work / "nanoalign-matrix.json", identify_characteristic_matrix(moves, moves @ a.T))
    sp, dp = free_port(), free_port()
    stage = spawn_stage(None, sp, seed=2)
    daemon = spawn_daemon(None, sp, dp, cwd=work)
    try:
        daemon.output.wait_line("matrix:", 60.0)
        from daemon.client import Station

        with Station.connect("sim1", f"tcp/127.0.0.1:{dp}") as st:
            st.wait_status(lambda s: s.mode == "idle" and s.target_px is not None, 60.0)
        yield dp
    finally:
        for p in (daemon, stage):
            end_process(p)
    out = daemon.output.text()
    # the daemon said where it listens, where its calibration is (absolute) and how old
    assert f"listening on tcp/127.0.0.1:{dp}" in out
    assert f"matrix:    {work / 'nanoalign-matrix.json'} (identified" in out


def test_version_flag() -> None:
    out = nanoalign("--version")
    assert out.returncode == 0 and out.stdout.strip().startswith("nanoalign ")


def test_no_daemon_is_said_plainly() -> None:
    port = free_port()  # nobody listens there
    out = nanoalign("watch", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "0.5")
    assert out.returncode != 0 and "no daemon on station 'sim1'" in out.stderr
    out = nanoalign("ctl", "status", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "0.5")
    assert out.returncode != 0 and "no daemon answered on station 'sim1'" in out.stderr


def test_a_missing_config_starts_nothing(tmp_path: Path) -> None:
    out = nanoalign("demo", "--config", str(tmp_path / "missing.toml"), "--workdir", str(tmp_path / "w"))
    assert out.returncode == EXIT_CONFIG
    assert "config file not found" in out.stderr and "PID" not in out.stdout and "exit -15" not in out.stdout
    out = nanoalign("daemon", "--config", str(tmp_path / "missing.toml"))
    assert out.returncode == EXIT_CONFIG


def test_a_busy_port_names_the_port_not_the_library_source() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = nanoalign("stage", "--listen", f"tcp/127.0.0.1:{port}")
    assert out.returncode != 0
    assert f"127.0.0.1:{port}" in out.stderr and "already in use" in out.stderr and "--listen" in out.stderr
    assert ".rs:" not in out.stderr and "cargo" not in out.stderr


def test_ctl_status_is_short_and_json_on_request(daemon_port: int) -> None:
    c = f"tcp/127.0.0.1:{daemon_port}"
    text = nanoalign("ctl", "status", "--connect", c)
    assert text.returncode == 0, text.stderr
    assert len(text.stdout.splitlines()) <= 8 and "station sim1: idle" in text.stdout
    assert not re.search(r"\d\.\d{8,}", text.stdout)  # no 17-digit floats
    raw = nanoalign("ctl", "status", "--json", "--connect", c)
    assert raw.returncode == 0 and '"type": "status"' in raw.stdout


def test_ctl_align_waits_with_progress_and_a_readable_result(daemon_port: int) -> None:
    out = nanoalign("ctl", "align", "--target", "403.75", "236.0", "--wait", "60",
                    "--connect", f"tcp/127.0.0.1:{daemon_port}")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "align: accepted" in out.stderr  # progress goes to stderr, the result to stdout
    assert re.search(r"align \(request \d+\): done, \d+ pulses", out.stdout)
    assert re.search(r"residual \([+-]\d+\.\d, [+-]\d+\.\d\) nm", out.stdout)
    for banned in ("drive unit", "paper unit", "Section 3.1"):
        assert banned not in out.stdout + out.stderr


def test_the_documented_client_example_runs(daemon_port: int, tmp_path: Path) -> None:
    text = (DOCS / "api.md").read_text()
    m = re.search(r"<!-- example: client -->\s*```python\n(.*?)```", text, re.S)
    assert m, "docs/api.md has no client example"
    code = m.group(1).replace("tcp/127.0.0.1:7448", f"tcp/127.0.0.1:{daemon_port}")
    script = tmp_path / "example.py"
    script.write_text(code)
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "sim1: idle" in out.stdout
    assert re.search(r"aligned in \d+ pulses; residual [+-]\d+\.\d, [+-]\d+\.\d nm", out.stdout), out.stdout
    assert time.monotonic() - t0 < 120


def test_ctrl_c_in_the_demo_stops_cleanly_and_names_the_recording(tmp_path: Path) -> None:
    import os
    import signal

    # Ctrl-C in a terminal sends SIGINT to the whole foreground process group: the demo and its
    # two children. A new session stands for that group here.
    p = subprocess.Popen([sys.executable, "-m", "daemon.cli", "demo", "--workdir", str(tmp_path)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    lines = []
    try:
        assert p.stdout is not None
        for line in p.stdout:  # the demo prints a progress line a second while identifying
            lines.append(line)
            if line.strip().startswith("identifying"):
                os.killpg(p.pid, signal.SIGINT)
                break
        lines += p.stdout.readlines()
        assert p.wait(timeout=60) == 130
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        p.stdout.close()
    out = "".join(lines)
    assert "Traceback" not in out and "demo: interrupted" in out
    assert f"Rerun recording {tmp_path / 'demo.rrd'}" in out and "daemon stopped" in out


def test_characterize_prints_the_derived_rules_next_to_table_2(tmp_path: Path) -> None:
    out = nanoalign("characterize", "--out", str(tmp_path / "c.json"), "--repetitions", "20", "--seed", "1")
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "Table 1 mean" in text and "next to the paper's Table 2" in text
    assert text.count("     derived ") == 4 and text.count("     Table 2 ") == 4  # P and V rows, both axes
    assert "-0.680" in text and "+0.760" in text  # Table 2's outer thresholds, x and y


def test_daemon_whose_output_reader_went_away_still_stops_cleanly(tmp_path: Path, verify_rrd) -> None:
    import os
    import signal

    # its parent (a terminal, a supervisor) is gone: the next line it prints has no reader
    sp, dp = free_port(), free_port()
    stage = spawn_stage(None, sp)
    d = subprocess.Popen([sys.executable, "-m", "daemon.cli", "daemon", "--state-dir", str(tmp_path),
                          "--connect", f"tcp/127.0.0.1:{sp}", "--listen", f"tcp/127.0.0.1:{dp}",
                          "--record", str(tmp_path / "r.rrd")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    try:
        assert d.stdout is not None
        for line in d.stdout:
            if "stage up" in line:
                break
        d.stdout.close()
        os.kill(d.pid, signal.SIGTERM)
        assert d.wait(timeout=30) == 0
    finally:
        if d.poll() is None:
            d.kill()
            d.wait()
        end_process(stage)
    verify_rrd(tmp_path / "r.rrd")  # the shutdown went to its end: footer written
