"""configs/daemon.toml and configs/sim.toml hold every setting with the code's default.

Generic: the key paths are walked from the config dataclasses, so a key added to the code (by
anyone) fails here until the file has it too; a default changed in one place but not the other
fails the equality of the loaded configs."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from daemon.io.daemon_config import load_daemon_config
from daemon.sim.stage import load_sim_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def dataclass_keys(obj, prefix: str = "") -> set[str]:
    """Every leaf key (dotted path) of a config dataclass instance."""
    keys = set()
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            keys |= dataclass_keys(value, key + ".")
        else:
            keys.add(key)
    return keys


def toml_keys(table: dict, prefix: str = "") -> set[str]:
    keys = set()
    for k, v in table.items():
        if isinstance(v, dict):
            keys |= toml_keys(v, f"{prefix}{k}.")
        else:
            keys.add(f"{prefix}{k}")
    return keys


def _daemon():
    return load_daemon_config(CONFIGS / "daemon.toml")[0], load_daemon_config(None)[0]


def _sim():
    return load_sim_config(CONFIGS / "sim.toml"), load_sim_config(None)


@pytest.mark.parametrize("name, load", [("daemon.toml", _daemon), ("sim.toml", _sim)])
def test_config_file_has_every_key_with_its_default(name, load):
    from_file, defaults = load()
    raw = tomllib.loads((CONFIGS / name).read_text())
    missing = sorted(dataclass_keys(defaults) - toml_keys(raw))
    assert not missing, f"configs/{name} lacks {', '.join(missing)}"
    # the file's values are the code's defaults, key by key
    for f in dataclasses.fields(defaults):
        assert getattr(from_file, f.name) == getattr(defaults, f.name), f"configs/{name}: [{f.name}] differs"
