"""Typed configuration: TOML files (configs/*.toml) onto dataclasses, validated.

Each step defines its own ``@dataclass`` of options (``MatchConfig``, ``ResectionConfig``, ...).
A project configuration is a TOML file whose tables are named after the steps::

    [match]
    levels = 2
    [resection]
    threshold_px = 2.0

:func:`from_dict` fills a dataclass from a mapping; unknown keys are errors that list the valid
ones, and values are checked against the field's type (int → float is allowed).
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from pathlib import Path

from .errors import ConfigError, PhotoregError

__all__ = ["from_dict", "load_toml", "to_dict"]


def load_toml(path) -> dict:
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError("configuration file not found", path=path) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"not valid TOML: {e}", path=path) from None


def _check_type(value, tp, where: str, source):
    origin = typing.get_origin(tp)
    if tp is typing.Any:
        return value
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in typing.get_args(tp):
            if arg is type(None) and value is None:
                return None
            try:
                return _check_type(value, arg, where, source)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{value!r} does not fit {tp}", path=source, field=where)
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{value!r} is not one of {list(typing.get_args(tp))}", path=source, field=where)
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected a list, got {value!r}", path=source, field=where)
        return tuple(value) if origin is tuple else list(value)
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, source=source, prefix=where)
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"expected {tp.__name__}, got {value!r}", path=source, field=where)
    return value


def from_dict(cls, data: dict | None, *, source=None, prefix: str = ""):
    """Build dataclass ``cls`` from ``data``; unknown keys raise :class:`ConfigError`."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"expected a table, got {data!r}", path=source, field=prefix or None)
    data = dict(data)
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown}; valid keys: {', '.join(names)}", path=source,
                          field=(prefix + "." if prefix else "") + unknown[0])
    kwargs = {k: _check_type(v, hints.get(k, typing.Any), (prefix + "." if prefix else "") + k, source)
              for k, v in data.items()}
    try:
        return cls(**kwargs)
    except PhotoregError as e:  # a value check of the class: name the file it came from
        if e.path is not None or source is None:
            raise
        raise ConfigError(e.message, path=source, field=e.field) from None


def to_dict(obj) -> dict:
    return dataclasses.asdict(obj)
