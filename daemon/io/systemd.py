"""systemd integration: readiness and watchdog notifications (sd_notify protocol).

When started by systemd with ``Type=notify``, ``$NOTIFY_SOCKET`` names a Unix datagram socket;
``READY=1`` says the daemon is up, ``WATCHDOG=1`` (sent from the control loop) proves the loop
still ticks, ``STOPPING=1`` that it is shutting down, ``STATUS=...`` a line for ``systemctl
status``. Without ``$NOTIFY_SOCKET`` every call is a no-op.
"""

from __future__ import annotations

import os
import socket
import time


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

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
