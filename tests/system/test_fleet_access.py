"""Access control through the router, per station and role, with the files in configs/zenoh/:
real Zenoh sessions on 127.0.0.1 — a router with configs/zenoh/router.json5 and two stations
(linea, lineb) whose processes log in with their own users."""

from __future__ import annotations

import json
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from daemon import paper
from daemon.control import identify_characteristic_matrix
from daemon.io.calibration import save_characteristic_matrix
from daemon.io.config import ZenohConfig
from daemon.io.fleet import AccessDenied, Fleet, LocalStation
from daemon.io.router import open_router
from daemon.io.zenoh_session import free_port, zenoh_config

pytestmark = pytest.mark.system
CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "zenoh"
A = np.asarray(paper.TABLE4_CASE_I)


def login(endpoint: str, role_file: str, user: str, password: str | None = None) -> zenoh.Session:
    """A client session from a role's config file, with this user's credentials."""
    zc = zenoh_config(ZenohConfig(mode="client", connect=(endpoint,), config_file=str(CONFIGS / role_file)))
    zc.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    zc.insert_json5("transport/auth/usrpwd/password", json.dumps(password or f"change-me-{user}"))
    return zenoh.open(zc)


@pytest.fixture()
def lines(tmp_path: Path) -> Iterator[dict]:
    users = tmp_path / "zenoh-users.txt"
    shutil.copy(CONFIGS / "zenoh-users.txt", users)
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([ep], str(CONFIGS / "router.json5"), str(users))
    opened: list[zenoh.Session] = []
    stations: list[LocalStation] = []
    try:
        for line in ("linea", "lineb"):
            moves = np.array([[5.0, 0.0], [0.0, 5.0], [-5.0, 0.0], [0.0, -5.0]])
            save_characteristic_matrix(tmp_path / f"{line}-matrix.json",
                                       identify_characteristic_matrix(moves, moves @ A.T), {"station": line})
            s = login(ep, "station-daemon.json5", f"daemon-{line}")
            opened.append(s)
            stations.append(LocalStation(s, line, workdir=str(tmp_path)))
        roles = {}
        for user in ("operator-linea", "observer"):
            s = login(ep, "console.json5", user)
            opened.append(s)
            roles[user] = Fleet(s)
        yield {"endpoint": ep, "roles": roles, "stations": stations, "sessions": opened}
    finally:
        for f in locals().get("roles", {}).values():
            f.close()
        for st in stations:
            st.close()
        for s in opened:
            s.close()
        router.close()


def _both_idle(views) -> bool:
    return sorted(v.name for v in views if v.mode == "idle" and v.stage_alive) == ["linea", "lineb"]


def test_an_operator_commands_only_its_line_and_an_observer_only_reads(lines) -> None:
    op, obs = lines["roles"]["operator-linea"], lines["roles"]["observer"]
    op.wait(_both_idle, 60.0, "both lines idle, seen by the operator")
    obs.wait(_both_idle, 60.0, "both lines idle, seen by the observer")
    assert {v.name: v.mode for v in obs.refresh()} == {"linea": "idle", "lineb": "idle"}  # api/status allowed

    # the operator of line A: requests to line A are served, to line B denied (no reply at all)
    reply = op.request("linea", "target", {"target_px": [390.0, 240.0]})
    assert reply["ok"] is True
    op.wait(lambda vs: next(v for v in vs if v.name == "linea").status["target_px"] == [390.0, 240.0], 10.0,
            "the new target on linea")
    for verb, body in (("target", {"target_px": [390.0, 240.0]}), ("stop", None), ("align", None)):
        with pytest.raises(AccessDenied, match="access denied: station 'lineb' is live but its daemon did not answer"):
            op.request("lineb", verb, body, timeout_s=1.0)
    # a wildcard over the stations does not reach line B either
    assert list(op.session.get("nanoalign/*/api/stop", timeout=1.0)) == []

    # the observer reads everything and commands nothing
    for line in ("linea", "lineb"):
        with pytest.raises(AccessDenied):
            obs.request(line, "stop", timeout_s=1.0)

    # nobody but the station itself may talk to its stage: a put on line A's stage/cmd from a
    # console, or from line B's daemon, is dropped at the router
    station_a, station_b = lines["sessions"][0], lines["sessions"][1]
    got = threading.Event()
    sub = station_a.declare_subscriber("nanoalign/linea/stage/cmd", lambda _s: got.set())
    try:
        cmd = b'{"v":3,"type":"cmd","seq":1,"op":"stop","src":"intruder"}'
        for s in (op.session, obs.session, station_b):
            s.put("nanoalign/linea/stage/cmd", cmd)
        assert not got.wait(0.5)  # a deadline for something that must not happen
    finally:
        sub.undeclare()
    assert lines["stations"][0].daemon.mode == "idle" and lines["stations"][1].daemon.status().target_px != (390.0, 240.0)


def test_wrong_or_missing_credentials_are_refused_at_open(lines) -> None:
    with pytest.raises(Exception, match="Unable to connect"):
        login(lines["endpoint"], "console.json5", "observer", password="wrong")
    zc = zenoh_config(ZenohConfig(mode="client", connect=(lines["endpoint"],)))
    with pytest.raises(Exception, match="Unable to connect"):
        zenoh.open(zc)
