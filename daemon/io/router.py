"""``nanoalign router``: the Zenoh router a fleet of stations joins (docs/fleet.md).

A Python session in ``mode: "router"`` is Zenoh's own router: every station's stage and daemon
and every console connect to it in ``client`` mode. Access control and user/password checks live
here, in its JSON5 file (``configs/zenoh/router.json5``): the router is the one place that sees
every connection's credentials, so it filters who may put, query or declare what, per station and
role. Loopback only unless an endpoint says otherwise; multicast scouting off.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

from daemon.errors import ConfigError
from daemon.io.config import ZenohConfig
from daemon.io.stop_signals import on_stop_signals, wait_stop
from daemon.io.zenoh_session import zenoh_config

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)


def router_config(listen: Sequence[str] = DEFAULT_LISTEN, config_file: str = "",
                  dictionary_file: str = "") -> zenoh.Config:
    """The router's ``zenoh.Config``: ``config_file`` (ACL, credentials) first, then the endpoints;
    ``dictionary_file`` overrides the file's ``transport/auth/usrpwd/dictionary_file``."""
    zc = zenoh_config(ZenohConfig(mode="router", listen=tuple(listen) or DEFAULT_LISTEN, config_file=config_file))
    if dictionary_file:
        zc.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(dictionary_file))
    # a router that starts with no peers must not try to reach any (no scouting, no gossip out)
    zc.insert_json5("scouting/gossip/enabled", "false")
    return zc


def open_router(listen: Sequence[str] = DEFAULT_LISTEN, config_file: str = "", dictionary_file: str = "") -> zenoh.Session:
    """Open the router; ConfigError naming the problem when Zenoh refuses (a port in use, a bad file)."""
    try:
        return zenoh.open(router_config(listen, config_file, dictionary_file))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"cannot start the Zenoh router on {list(listen)}: {exc}") from exc


def run_router(listen: Sequence[str], config_file: str = "", dictionary_file: str = "") -> int:
    """Serve until SIGTERM/SIGINT."""
    session = open_router(listen, config_file, dictionary_file)
    done = on_stop_signals()
    print(f"nanoalign router: listening on {', '.join(listen)} (zid {session.info.zid()})"
          + (f", config {config_file}" if config_file else ""), flush=True)
    wait_stop(done)
    session.close()
    print("nanoalign router: stopped", flush=True)
    return 0


__all__ = ["DEFAULT_LISTEN", "open_router", "router_config", "run_router"]
