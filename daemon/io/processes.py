"""Starting and ending nanoalign's own processes (demo, benchmarks, system tests).

A child's output is drained continuously by a thread into memory: a child that prints (the
daemon logs its events) must never block on a full pipe. ``proc.output.text()`` is everything
it printed so far; ``proc.output.wait_line(text, timeout_s)`` waits for a line with a deadline,
``wait_listening(proc)`` for the start line that says its Zenoh session listens (a client
connects at once then, not on Zenoh's connect retry a second later). Processes are ended by their PID: SIGTERM, then SIGKILL if they do not go in time.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path


class OutputDrain:
    """Reads a text stream line by line in a thread; lines are kept and can be waited for."""

    def __init__(self, stream) -> None:
        self._lines: list[str] = []
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, args=(stream,), daemon=True, name="output-drain")
        self._thread.start()

    def _run(self, stream) -> None:
        try:
            for line in stream:
                with self._cond:
                    self._lines.append(line)
                    self._cond.notify_all()
        finally:
            stream.close()
            with self._cond:
                self._closed = True
                self._cond.notify_all()

    def text(self) -> str:
        with self._cond:
            return "".join(self._lines)

    def join(self, timeout_s: float = 5.0) -> None:
        self._thread.join(timeout_s)

    def wait_line(self, text: str, timeout_s: float) -> str:
        """The first line containing ``text``; AssertionError when the deadline passes first."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self._lines:
                    if text in line:
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    raise AssertionError(f"no output line with {text!r} within {timeout_s} s; got:\n{''.join(self._lines)[-2000:]}")
                self._cond.wait(left)


#: the line each process prints once its Zenoh session listens
LISTENING = {"stage": "nanoalign stage: station", "daemon": "nanoalign daemon: station",
             "router": "nanoalign router: listening"}


def wait_listening(proc: subprocess.Popen, timeout_s: float = 60.0) -> str:
    """Wait for the start line of a stage, daemon or router process started here (``spawn_stage``,
    ``spawn_daemon``, ``_spawn``) that says its session listens; AssertionError when the deadline
    passes first."""
    return proc.output.wait_line(LISTENING[proc.args[3]], timeout_s)  # type: ignore[attr-defined]


def _spawn(args: list[str], cwd: Path | None = None, env: dict[str, str] | None = None) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "daemon.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=cwd,
                            env=None if env is None else {**os.environ, **env})
    proc.output = OutputDrain(proc.stdout)  # type: ignore[attr-defined]
    return proc


def spawn_stage(config_path: Path | None, port: int, station: str = "sim1", seed: int = 0,
                extra: list[str] | None = None, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start ``nanoalign stage`` as a child process listening on 127.0.0.1:port (``env``: more
    environment variables)."""
    args = ["stage", "--station", station, "--seed", str(seed), "--listen", f"tcp/127.0.0.1:{port}"]
    if config_path is not None:
        args += ["--config", str(config_path)]
    return _spawn(args + (extra or []), env=env)


def spawn_daemon(config_path: Path | None, stage_port: int, port: int, station: str = "sim1",
                 record: Path | None = None, cwd: Path | None = None,
                 env: dict[str, str] | None = None, listen_scheme: str = "tcp") -> subprocess.Popen:
    """Start ``nanoalign daemon`` connecting to the stage and listening on 127.0.0.1:port
    (``listen_scheme`` "tls" with the certificates in its Zenoh config file)."""
    args = ["daemon", "--station", station, "--connect", f"tcp/127.0.0.1:{stage_port}",
            "--listen", f"{listen_scheme}/127.0.0.1:{port}"]
    if config_path is not None:
        args += ["--config", str(config_path)]
    if record is not None:
        args += ["--record", str(record)]
    if cwd is not None and "STATE_DIRECTORY" not in (env or {}):
        # its calibration files in its working directory, never in the user's state directory
        env = {**(env or {}), "STATE_DIRECTORY": str(Path(cwd).absolute())}
    return _spawn(args, cwd=cwd, env=env)


def end_process(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    """SIGTERM the process by its PID and wait; SIGKILL if it does not end in time."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout_s)
    drain = getattr(proc, "output", None)
    if drain is not None:
        drain.join()
    return proc.returncode
