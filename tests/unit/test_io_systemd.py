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


def test_status_line_for_systemctl(tmp_path) -> None:
    path = str(tmp_path / "notify.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind(path)
        srv.settimeout(5.0)
        n = Notifier(path)
        from daemon.io.systemd import status_text

        assert status_text("sim1", "fault", "stall") == "station sim1: fault (stall)"
        n.status("mode aligning:\nto target (400.0, 240.0) px")
        assert srv.recv(1024) == b"STATUS=mode aligning: to target (400.0, 240.0) px"
        n.close()


def test_journal_priorities_only_when_stdout_is_the_journal(tmp_path, monkeypatch) -> None:
    import io
    import os

    from daemon.io.systemd import journal_prefix, journal_stdout, log_line

    assert [journal_prefix(x) for x in ("error", "fault", "warn", "info", "debug", "whatever")] == [
        "<3>", "<3>", "<4>", "<6>", "<7>", "<6>"]
    buf = io.StringIO()
    log_line("warn", "pulse 7 not executed\nsecond line", buf, journal=True)
    assert buf.getvalue() == "<4>pulse 7 not executed\n<4>second line\n"
    buf = io.StringIO()
    log_line("error", "fault: stall", buf, journal=False)
    assert buf.getvalue() == "fault: stall\n"
    # $JOURNAL_STREAM names the journal's stream by device and inode: only that file matches
    with open(tmp_path / "out.txt", "w") as f:
        st = os.fstat(f.fileno())
        assert journal_stdout(f, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
        assert not journal_stdout(f, {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"})
        assert not journal_stdout(f, {})
