"""Configuration at the edge: TOML files read from disk, and the Zenoh session settings.

The schema helpers (``rule``, ``check_rules``, ``load_section``, ``merge``) live in
``daemon.schema`` so that the pure cores can use them without importing ``daemon.io``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from daemon.errors import ConfigError
from daemon.schema import rule


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing file or a syntax error raises ConfigError naming the file."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as exc:
        raise ConfigError(f"config file not found: {p}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {p} is not valid TOML: {exc}") from exc


@dataclass(frozen=True)
class ZenohConfig:
    """Zenoh session: loopback peer by default. Endpoints like 'tcp/127.0.0.1:7447'."""

    mode: str = rule("peer", choices=("peer", "client", "router"))
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    config_file: str = ""  # a full Zenoh JSON5 config file, applied first
