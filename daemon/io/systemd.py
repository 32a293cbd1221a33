"""systemd integration: readiness and watchdog notifications (sd_notify protocol).

When started by systemd with ``Type=notify``, ``$NOTIFY_SOCKET`` names a Unix datagram socket;
``READY=1`` says the daemon is up, ``WATCHDOG=1`` (sent from the control loop) proves the loop
still ticks, ``STOPPING=1`` that it is shutting down, ``STATUS=...`` a line for ``systemctl
status``. Without ``$NOTIFY_SOCKET`` every call is a no-op.

Log lines: under systemd, stdout goes to the journal, which reads a ``<N>`` prefix as the
line's priority (``SyslogLevelPrefix=``, on by default). ``log_line(level, text)`` adds it when
stdout is the journal (``$JOURNAL_STREAM`` names it) and nothing on a terminal.

Exit codes: ``EXIT_CONFIG`` (78, sysexits' EX_CONFIG) for a configuration the daemon cannot
start with — the unit's ``RestartPreventExitStatus=78`` does not restart it in a loop;
``EXIT_TEMPFAIL`` (75) for a condition that may pass (a port still in use): restarted.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from typing import TextIO

EXIT_CONFIG = 78
EXIT_TEMPFAIL = 75

#: syslog priorities of nanoalign's levels (journalctl -p)
PRIORITIES = {"critical": 2, "error": 3, "fault": 3, "warn": 4, "warning": 4, "notice": 5, "info": 6,
              "debug": 7}


def status_text(station: str, mode: str, fault: str = "") -> str:
    """The ``STATUS=`` line for a mode: ``station sim1: aligning``, ``station sim1: fault (stall)``."""
    return f"station {station}: {mode}" + (f" ({fault})" if fault else "")


def journal_stdout(stream: TextIO | None = None, environ: dict[str, str] | None = None) -> bool:
    """Whether ``stream`` (stdout) is connected to the journal (``$JOURNAL_STREAM`` = dev:inode)."""
    env = os.environ if environ is None else environ
    js = env.get("JOURNAL_STREAM", "")
    if not js:
        return False
    stream = sys.stdout if stream is None else stream
    try:
        st = os.fstat(stream.fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return js == f"{st.st_dev}:{st.st_ino}"


def journal_prefix(level: str) -> str:
    """``<3>`` for errors, ``<4>`` for warnings, ``<6>`` for info (unknown levels: info)."""
    return f"<{PRIORITIES.get(level.strip().lower(), 6)}>"


def log_line(level: str, text: str, stream: TextIO | None = None, journal: bool | None = None) -> None:
    """Print one line at ``level``, with its journal priority prefix when stdout is the journal."""
    stream = sys.stdout if stream is None else stream
    use = journal_stdout(stream) if journal is None else journal
    for line in text.splitlines() or [""]:
        stream.write((journal_prefix(level) if use else "") + line + "\n")
    stream.flush()


class Notifier:
    def __init__(self, address: str | None = None, watchdog_interval_s: float | None = None):
        addr = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        self._sock: socket.socket | None = None
        self._addr = ""
        if addr:
            # an abstract socket is written with a leading '@'
            self._addr = "\0" + addr[1:] if addr.startswith("@") else addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        usec = os.environ.get("WATCHDOG_USEC", "")
        # systemd wants a ping at least every WATCHDOG_USEC; send at twice that rate
        self.watchdog_interval_s = (watchdog_interval_s if watchdog_interval_s is not None
                                    else (int(usec) / 2e6 if usec.isdigit() else 1.0))
        self._last_ping = 0.0

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *lines: str) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto("\n".join(lines).encode(), self._addr)
        except OSError:
            pass  # systemd gone: nothing to tell

    def ready(self, status: str = "") -> None:
        self.notify("READY=1", *( [f"STATUS={status}"] if status else []))

    def watchdog(self, now_s: float | None = None) -> None:
        """Ping the watchdog, at most every ``watchdog_interval_s`` (cheap to call every tick)."""
        now = time.monotonic() if now_s is None else now_s
        if self._sock is not None and now - self._last_ping >= self.watchdog_interval_s:
            self._last_ping = now
            self.notify("WATCHDOG=1")

    def stopping(self) -> None:
        self.notify("STOPPING=1")

    def status(self, text: str) -> None:
        """One line for ``systemctl status`` (``STATUS=``), e.g. on each mode change."""
        self.notify("STATUS=" + " ".join(text.split()))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
