"""Typed, frozen configuration: the schema helpers every section uses (the ground floor).

Every config section is a frozen dataclass; ``load_section(cls, mapping, key)`` fills it from a
mapping, rejecting unknown keys, wrong types and out-of-range values with a ``ConfigError``
that names the full key, the value and what was expected. Range rules live next to the field
as ``field(metadata=...)``:

- ``min`` / ``max``: inclusive bounds of a number (or of every element of a tuple);
- ``gt``: exclusive lower bound;
- ``choices``: the allowed strings.

Nested dataclass fields are loaded recursively; a tuple field accepts a TOML array. Pure: no
files, no sockets (reading TOML files is ``daemon.io.config``'s job), so the cores may use it.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from daemon.errors import ConfigError

T = TypeVar("T")




def rule(default: Any = dataclasses.MISSING, **metadata: Any) -> Any:
    """A dataclass field with a default and range metadata (``min``, ``max``, ``gt``, ``choices``)."""
    if isinstance(default, (list, dict)):
        raise TypeError("mutable default")
    return dataclasses.field(default=default, metadata=metadata)


def merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Deep-merge ``override`` into a copy of ``base`` (tables merge, other values replace)."""
    out = dict(base)
    for k, v in override.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def _check_number(key: str, value: Any, meta: Mapping[str, Any], kind: type) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key} = {value!r}: expected a number")
    if kind is int:
        if isinstance(value, float) and not value.is_integer():
            raise ConfigError(f"{key} = {value!r}: expected an integer")
        value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{key} = {value!r}: expected a finite number")
    if "min" in meta and value < meta["min"]:
        raise ConfigError(f"{key} = {value!r}: expected >= {meta['min']}")
    if "max" in meta and value > meta["max"]:
        raise ConfigError(f"{key} = {value!r}: expected <= {meta['max']}")
    if "gt" in meta and not value > meta["gt"]:
        raise ConfigError(f"{key} = {value!r}: expected > {meta['gt']}")
    return value


def check_rules(instance: Any, section: str) -> None:
    """Check every field of a dataclass ``instance`` against its ``rule`` metadata.

    For ``__post_init__``: a config built in code then fails as loudly as one loaded from TOML.
    Errors name ``section.field``.
    """
    for f in dataclasses.fields(instance):
        value = getattr(instance, f.name)
        meta = f.metadata
        key = f"{section}.{f.name}" if section else f.name
        if "choices" in meta and value not in meta["choices"]:
            raise ConfigError(f"{key} = {value!r}: expected one of {', '.join(map(repr, meta['choices']))}")
        if isinstance(value, (int, float)) and not isinstance(value, bool) and meta:
            _check_number(key, value, meta, int if isinstance(value, int) else float)


def _convert(key: str, value: Any, tp: Any, meta: Mapping[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} = {value!r}: expected a table")
        return load_section(tp, value, key)
    if origin is typing.Union or (origin is not None and str(origin) == "<class 'types.UnionType'>"):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(key, value, inner[0], meta)
    if tp is float or tp is int:
        return _check_number(key, value, meta, tp)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r}: expected true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r}: expected a string")
        if "choices" in meta and value not in meta["choices"]:
            raise ConfigError(f"{key} = {value!r}: expected one of {', '.join(map(repr, meta['choices']))}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} = {value!r}: expected an array")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{key}[{i}]", v, args[0], meta) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key} = {value!r}: expected an array of {len(args)} values")
        return tuple(_convert(f"{key}[{i}]", v, a, meta) for i, (v, a) in enumerate(zip(value, args)))
    if tp is typing.Any:
        return value
    raise TypeError(f"unsupported config type {tp!r} for {key}")


def load_section(cls: type[T], mapping: Mapping[str, Any] | None, key: str = "") -> T:
    """Build the frozen dataclass ``cls`` from ``mapping``; errors name ``key.field``."""
    mapping = {} if mapping is None else mapping
    if not isinstance(mapping, Mapping):
        raise ConfigError(f"{key or '<root>'} = {mapping!r}: expected a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        where = f"{key}." if key else ""
        raise ConfigError(
            f"unknown config key {where}{unknown[0]}: expected one of {', '.join(sorted(fields))}"
        )
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        full = f"{key}.{name}" if key else name
        if name in mapping:
            kwargs[name] = _convert(full, mapping[name], hints[name], f.metadata)
        elif dataclasses.is_dataclass(hints[name]) and f.default is dataclasses.MISSING and (
            f.default_factory is dataclasses.MISSING  # type: ignore[misc]
        ):
            kwargs[name] = load_section(hints[name], {}, full)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:  # type: ignore[misc]
            raise ConfigError(f"missing config key {full}")
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{key or '<root>'}: {exc}") from exc
