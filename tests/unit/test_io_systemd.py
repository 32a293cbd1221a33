"""sd_notify messages over a real Unix datagram socket."""

import socket

from daemon.io.systemd import Notifier


def test_ready_watchdog_stopping(tmp_path) -> None:
    path = str(tmp_path / "notify.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind(path)
        srv.settimeout(5.0)
        n = Notifier(path, watchdog_interval_s=1.0)
        assert n.enabled
        n.ready("idle")
        assert srv.recv(1024) == b"READY=1\nSTATUS=idle"
        n.watchdog(now_s=10.0)
        n.watchdog(now_s=10.5)  # rate-limited: not sent
        n.watchdog(now_s=11.0)
        n.stopping()
        assert [srv.recv(1024) for _ in range(3)] == [b"WATCHDOG=1", b"WATCHDOG=1", b"STOPPING=1"]
        n.close()


def test_without_notify_socket_everything_is_a_no_op(monkeypatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled
    n.ready()
    n.watchdog()
    n.stopping()
