"""Opening Zenoh sessions: loopback peer by default, router/client/TLS through a config file.

Peer mode defaults (in Zenoh) to multicast scouting and listening on every interface; nanoalign
turns scouting off and, when no endpoint is configured, listens on 127.0.0.1 only. Reaching other
machines is an explicit choice: configure endpoints, or a full Zenoh config file (TLS, auth,
access control).
"""

from __future__ import annotations

import json
import socket

import zenoh

from daemon.errors import ConfigError
from daemon.io.config import ZenohConfig


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """Build a ``zenoh.Config`` from our typed config."""
    try:
        zc = zenoh.Config.from_file(cfg.config_file) if cfg.config_file else zenoh.Config()
    except Exception as exc:  # zenoh raises its own error type for a bad file
        raise ConfigError(f"zenoh.config_file = {cfg.config_file!r}: {exc}") from exc
    zc.insert_json5("mode", json.dumps(cfg.mode))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
    listen = list(cfg.listen)
    if not listen and not cfg.config_file:
        listen = ["tcp/127.0.0.1:0"]
    if listen:
        zc.insert_json5("listen/endpoints", json.dumps(listen))
    if cfg.connect:
        zc.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    return zc


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """Open a session; a configuration Zenoh rejects raises ConfigError."""
    try:
        return zenoh.open(zenoh_config(cfg))
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"cannot open a Zenoh session with {cfg!r}: {exc}") from exc


def free_port(host: str = "127.0.0.1") -> int:
    """A currently free TCP port on ``host`` (loopback by default)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
