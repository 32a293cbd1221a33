"""Many stations on one Zenoh network: list them, follow them, address one by name.

``Fleet(session)`` declares, once, liveliness subscribers on every station's daemon and stage
tokens (``nanoalign/*/daemon/alive``, ``nanoalign/*/stage/alive``, with history: the tokens alive
now arrive at once) and a subscriber on every daemon's status (``nanoalign/*/daemon/status``).
Callbacks only store the newest value. ``stations()`` is the live list (a station is live while
either of its tokens is); ``refresh()`` asks each live daemon for its status (``api/status``,
one query per station, all in flight together) for a list that is current without waiting for
the next publication; ``station(name)`` is a ``DaemonClient`` for one station's requests.

A station killed (its processes gone, or its connection to the router lost) disappears with its
tokens: the router withdraws them as soon as the connection closes (a hung process only after the
Zenoh lease, 10 s by default). Access control applies as everywhere: a station whose status
query is denied lists with the status from its publications only, a denied request gets no reply
(``DaemonClient.request`` then says "not running, or access denied").
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from daemon.errors import NanoalignError
from daemon.io.ctl import DaemonClient
from daemon.io.keys import PREFIX, StationKeys


@dataclass(frozen=True)
class StationView:
    """One station as the fleet sees it (``status`` is the daemon's newest status, docs/api.md)."""

    name: str
    daemon_alive: bool
    stage_alive: bool
    status: dict[str, Any] | None = field(default=None, repr=False)
    status_age_s: float | None = None  # since the newest status arrived

    @property
    def mode(self) -> str | None:
        return self.status.get("mode") if self.status else None

    @property
    def fault(self) -> str:
        return (self.status or {}).get("fault") or ""

    @property
    def last_result(self) -> dict[str, Any]:
        return (self.status or {}).get("last_result") or {}

    @property
    def lateness_ms(self) -> dict[str, float] | None:
        return (self.status or {}).get("lateness_ms")

    def line(self) -> str:
        """One line for the table of ``nanoalign fleet``."""
        lat = self.lateness_ms or {}
        late = f"{lat['p50']:.2f}/{lat['p99']:.2f}" if lat.get("p50") is not None else "-"
        mode = (self.mode or "-") + (f" ({self.fault})" if self.fault else "")
        return (f"{self.name:12} {'up' if self.daemon_alive else 'DOWN':6} {'up' if self.stage_alive else 'DOWN':6} "
                f"{mode:24} {result_text(self.last_result):44} {late:>12}")


HEADER = (f"{'station':12} {'daemon':6} {'stage':6} {'mode':24} {'last result':44} {'late p50/p99 ms':>12}")


def result_text(r: dict[str, Any]) -> str:
    if not r:
        return "-"
    s = f"{r.get('op', '?')} {'ok' if r.get('success') else 'failed'}"
    if r.get("pulses") is not None:
        s += f", {r['pulses']} pulses"
    nm = r.get("residual_nm")
    if nm and all(v is not None for v in nm):
        s += f", {nm[0]:+.1f},{nm[1]:+.1f} nm"
    elif not r.get("success") and r.get("reason"):
        s += f": {r['reason'][:24]}"
    return s


def _station(key: Any) -> str | None:
    parts = str(key).split("/")
    return parts[1] if len(parts) >= 3 and parts[0] == PREFIX else None


class Fleet:
    """Every live station on the session's network (see the module's docstring)."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self._cond = threading.Condition()
        self._daemons: set[str] = set()
        self._stages: set[str] = set()
        self._status: dict[str, tuple[float, dict[str, Any]]] = {}
        live = session.liveliness()
        self._subs = [
            live.declare_subscriber(f"{PREFIX}/*/daemon/alive", lambda s: self._on_alive(s, self._daemons), history=True),
            live.declare_subscriber(f"{PREFIX}/*/stage/alive", lambda s: self._on_alive(s, self._stages), history=True),
            session.declare_subscriber(f"{PREFIX}/*/daemon/status", self._on_status),
        ]

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # the session may be closed already
                pass

    def __enter__(self) -> Fleet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ callbacks
    def _on_alive(self, sample: zenoh.Sample, names: set[str]) -> None:
        name = _station(sample.key_expr)
        if name is None:
            return
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                names.add(name)
            else:
                names.discard(name)
            self._cond.notify_all()

    def _on_status(self, sample: zenoh.Sample) -> None:
        name = _station(sample.key_expr)
        try:
            st = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if name is None or not isinstance(st, dict):
            return
        with self._cond:
            self._status[name] = (time.monotonic(), st)
            self._cond.notify_all()

    # ------------------------------------------------------------------ the list
    def stations(self) -> list[StationView]:
        """Every live station (either token alive), by name; a gone station's status is forgotten."""
        now = time.monotonic()
        with self._cond:
            names = sorted(self._daemons | self._stages)
            for gone in set(self._status) - set(names):
                del self._status[gone]
            out = []
            for n in names:
                at, st = self._status.get(n, (None, None))
                out.append(StationView(n, n in self._daemons, n in self._stages, st,
                                       None if at is None else now - at))
            return out

    def names(self) -> list[str]:
        return [s.name for s in self.stations()]

    def refresh(self, timeout_s: float = 1.0) -> list[StationView]:
        """Ask every live daemon for its status now (one ``api/status`` query each, in flight
        together), then the list."""
        with self._cond:
            names = sorted(self._daemons)
        pending = [(n, self.session.get(StationKeys(n).api("status"), timeout=timeout_s)) for n in names]
        for name, replies in pending:
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    st = json.loads(reply.ok.payload.to_bytes())
                except ValueError:
                    continue
                with self._cond:
                    self._status[name] = (time.monotonic(), st)
                break
        return self.stations()

    def wait(self, predicate: Callable[[list[StationView]], Any], timeout_s: float, what: str) -> Any:
        """Wait until ``predicate(stations())`` is truthy; NanoalignError naming ``what`` on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                value = predicate(self.stations())
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    raise NanoalignError(f"timed out after {timeout_s} s waiting for {what}; fleet: "
                                         f"{[(s.name, s.mode) for s in self.stations()]}")
                self._cond.wait(min(left, 0.1))

    def station(self, name: str) -> DaemonClient:
        """A client for one station's daemon (requests, status); close it when done."""
        return DaemonClient(self.session, name)

    def request(self, name: str, op: str, body: dict[str, Any] | None = None, timeout_s: float = 5.0) -> dict[str, Any]:
        """One request to station ``name``'s daemon; NanoalignError when refused, and a clear one
        when its daemon is live but nothing answered: access control denied this user the request."""
        client = DaemonClient(self.session, name)
        try:
            return client.request(op, body, timeout_s=timeout_s)
        except NanoalignError as exc:
            with self._cond:
                live = name in self._daemons
            if live and str(exc).startswith("no daemon answered"):
                raise AccessDenied(f"access denied: station {name!r} is live but its daemon did not answer {op!r} "
                                   f"(the router's access control does not let this user send {op!r} to {name!r})"
                                   ) from exc
            raise
        finally:
            client.close()


class AccessDenied(NanoalignError):
    """A live station's daemon did not answer: the router's access control denied the request."""


class LocalStation:
    """A whole station in this process on one session: the stage server (simulated drivers) and
    a daemon ticking in its own thread. For tests and benchmarks of many stations on one machine;
    production runs ``nanoalign stage`` and ``nanoalign daemon`` as two processes."""

    def __init__(self, session: zenoh.Session, station: str, seed: int = 0, workdir: str = ".",
                 daemon_overrides: dict[str, Any] | None = None, sim_overrides: dict[str, Any] | None = None):
        from pathlib import Path

        from daemon.io.daemon_config import load_daemon_config
        from daemon.loop import open_daemon
        from daemon.schema import merge
        from daemon.stage.config import load_station_config
        from daemon.stage.station import make_server

        self.name = station
        self.server = make_server(load_station_config(merge({"station": station, "seed": seed},
                                                            sim_overrides or {})), session)
        self.server.start()
        cal = {"matrix_file": str(Path(workdir) / f"{station}-matrix.json"),
               "characterization_file": str(Path(workdir) / f"{station}-characterization.json")}
        audit = {"file": str(Path(workdir) / f"{station}-audit.jsonl")}  # beside its calibration
        config, _ = load_daemon_config(None, merge({"station": station, "calibration": cal, "audit": audit},
                                                   daemon_overrides or {}))
        self.daemon = open_daemon(config, session)
        self._thread = threading.Thread(target=self.daemon.run, name=f"daemon-{station}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.daemon.request_stop()
        self._thread.join(5.0)
        self.daemon.shutdown()
        self.server.stop()


def print_fleet(fleet: Fleet, watch: bool, seconds: float, stop: threading.Event, out=print) -> None:
    """The table of ``nanoalign fleet``: once, or every second while ``watch``."""
    deadline = time.monotonic() + seconds if seconds > 0 else None
    first = True
    while True:
        views = fleet.refresh() if first or not watch else fleet.stations()
        first = False
        out(HEADER)
        for v in views:
            out(v.line())
        if not views:
            out("(no station is live on this network)")
        if not watch:
            return
        out("")
        if stop.wait(1.0) or (deadline is not None and time.monotonic() > deadline):
            return


__all__ = ["AccessDenied", "Fleet", "HEADER", "LocalStation", "StationView", "print_fleet", "result_text"]
