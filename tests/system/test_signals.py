"""SIGTERM ends a process whichever of its threads the kernel hands the signal to.

A process-directed signal goes to any thread that does not block it: often the main thread,
sometimes one of Zenoh's. CPython's C handler then only flags the signal; the Python handler
runs when the main thread next returns to the interpreter. A main thread that waited without a
deadline never did, and the process ignored that SIGTERM (a stage process did, ~1 start in 100).
These tests send the signal to a Zenoh thread on purpose, with tgkill(2), so the case is not left
to chance.
"""

from __future__ import annotations

import ctypes
import platform
import signal
import subprocess
from pathlib import Path

import pytest

from daemon.io.processes import _spawn, end_process, spawn_stage, wait_listening
from daemon.io.zenoh_session import free_port

pytestmark = [pytest.mark.system, pytest.mark.skipif(not Path("/proc/self/task").is_dir(),
                                                     reason="needs Linux's /proc/PID/task and tgkill(2)")]

_SYS_TGKILL = {"x86_64": 234, "aarch64": 131}


def tgkill(pid: int, tid: int, sig: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    fn = getattr(libc, "tgkill", None)
    rc = fn(pid, tid, sig) if fn is not None else libc.syscall(_SYS_TGKILL[platform.machine()], pid, tid, sig)
    if rc != 0:
        raise OSError(ctypes.get_errno(), f"tgkill({pid}, {tid}, {sig}) failed")


def other_thread(pid: int) -> tuple[int, str]:
    """A thread of the process that is not its main thread, preferring one of Zenoh's."""
    tasks = []
    for t in Path(f"/proc/{pid}/task").iterdir():
        tid = int(t.name)
        if tid != pid:
            tasks.append((tid, (t / "comm").read_text().strip()))
    assert tasks, f"process {pid} has no thread besides its main thread"
    zenoh = [t for t in tasks if t[1].split("-")[0] in ("rx", "tx", "net", "app", "acc")]
    return (zenoh or tasks)[0]


def term_via_thread(proc: subprocess.Popen) -> str:
    tid, name = other_thread(proc.pid)
    tgkill(proc.pid, tid, signal.SIGTERM)
    try:
        rc = proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        end_process(proc)
        raise AssertionError(f"SIGTERM handed to thread {tid} ({name}) was ignored for 15 s") from None
    proc.output.join()  # type: ignore[attr-defined]
    assert rc == 0, proc.output.text()  # type: ignore[attr-defined]
    return proc.output.text()  # type: ignore[attr-defined]


def test_stage_ends_on_a_sigterm_landing_on_a_zenoh_thread() -> None:
    proc = spawn_stage(None, free_port(), station="sig1", seed=1)
    try:
        wait_listening(proc, 30.0)
        assert "nanoalign stage: stopped at 0 V" in term_via_thread(proc)
    finally:
        end_process(proc)


def test_router_ends_on_a_sigterm_landing_on_a_zenoh_thread() -> None:
    proc = _spawn(["router", "--listen", f"tcp/127.0.0.1:{free_port()}"])
    try:
        wait_listening(proc, 30.0)
        assert "nanoalign router: stopped" in term_via_thread(proc)
    finally:
        end_process(proc)

