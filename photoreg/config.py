"""Typed configuration: TOML files (configs/*.toml) onto dataclasses, validated.

Each step defines its own ``@dataclass`` of options (``MatchConfig``, ``ResectionConfig``, ...).
A project configuration is a TOML file whose tables are named after the steps::

    [match]
    levels = 2
    [resection]
    threshold_px = 2.0

:func:`from_dict` fills a dataclass from a mapping; unknown keys are errors that list the valid
ones, and values are checked against the field's type (int → float is allowed; a boolean is not a number,
a string not a float, NaN not a value; ``list[str]`` checks the elements). Numeric ranges are declared next to
the fields with :func:`bounded` and checked by :func:`check_bounds` in the class's ``__post_init__`` (so a
value given on the command line is checked too). :func:`check_tables` refuses unknown or non-table tables.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path

from .errors import ConfigError, InputError

__all__ = ["bounded", "check_bounds", "check_tables", "from_dict", "load_toml", "out_of_range", "to_dict"]


def load_toml(path) -> dict:
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError("configuration file not found", path=path) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"not valid TOML: {e}", path=path) from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"not UTF-8 text (a TOML file is UTF-8): byte {e.start} is {e.object[e.start:e.start + 1]!r}",
                          path=path) from None


def check_tables(data: dict, valid, path, *, what: str = "table") -> None:
    """The top-level entries of a TOML file ``data`` must be among ``valid`` (unknown ones are errors that list
    the valid tables) and each must be a table."""
    valid = list(valid)
    unknown = sorted(set(data) - set(valid))
    if unknown:
        raise ConfigError(f"unknown {what}(s) {unknown}; valid {what}s: {', '.join(valid)}", path=path,
                          field=unknown[0])
    for k, v in data.items():
        if not isinstance(v, dict):
            raise ConfigError(f"must be a table ([{k}] with key = value lines), got {v!r}", path=path, field=k)


def bounded(default=dataclasses.MISSING, *, ge=None, gt=None, le=None, lt=None, **kw):
    """A dataclass field with a numeric range, checked by :func:`check_bounds` (None values are not checked)."""
    if default is not dataclasses.MISSING:
        kw["default"] = default
    return dataclasses.field(metadata={"bounds": (ge, gt, le, lt)}, **kw)


def _range_text(ge, gt, le, lt) -> str:
    lo = f"≥ {ge}" if ge is not None else (f"> {gt}" if gt is not None else "")
    hi = f"≤ {le}" if le is not None else (f"< {lt}" if lt is not None else "")
    return " and ".join(x for x in (lo, hi) if x)


def out_of_range(v, *, ge=None, gt=None, le=None, lt=None, integer: bool = False) -> str | None:
    """None when ``v`` is a finite number (an integer if ``integer``) in the range, else what it must be
    ("an integer ≥ 1"); a boolean is not a number."""
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    ok = ok and not isinstance(v, bool) and math.isfinite(v)
    ok = ok and (ge is None or v >= ge) and (gt is None or v > gt) and (le is None or v <= le) and (
        lt is None or v < lt)
    return None if ok else f"{'an integer' if integer else 'a number'} {_range_text(ge, gt, le, lt)}".rstrip()


def check_bounds(obj, prefix: str = "") -> None:
    """Every :func:`bounded` field of dataclass instance ``obj`` is a finite number in its range, else
    :class:`ConfigError` naming ``prefix.field``."""
    for f in dataclasses.fields(obj):
        b = f.metadata.get("bounds")
        v = getattr(obj, f.name)
        if b is None or v is None:
            continue
        ge, gt, le, lt = b
        want = out_of_range(v, ge=ge, gt=gt, le=le, lt=lt, integer=f.type in (int, "int"))
        if want:
            raise ConfigError(f"must be {want}, got {v!r}", field=(prefix + "." if prefix else "") + f.name)


def _check_type(value, tp, where: str, source):
    origin = typing.get_origin(tp)
    if tp is typing.Any:
        return value
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in typing.get_args(tp):
            if arg is type(None):
                if value is None:
                    return None
                continue
            try:
                return _check_type(value, arg, where, source)
            except ConfigError as e:
                errors.append(e)
        if len(errors) == 1:  # X | None: X's own message
            raise errors[0]
        raise ConfigError(f"{value!r} does not fit {tp}", path=source, field=where)
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{value!r} is not one of {list(typing.get_args(tp))}", path=source, field=where)
        return value
    if origin in (tuple, list) or tp in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected a list, got {value!r}", path=source, field=where)
        args = typing.get_args(tp)
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],)
        if len(args) == 1:  # list[X] / tuple[X, ...]: every element an X
            value = [_check_type(v, args[0], f"{where}[{i}]", source) for i, v in enumerate(value)]
        return tuple(value) if tuple in (origin, tp) else list(value)
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"expected a table, got {value!r}", path=source, field=where)
        return value
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, source=source, prefix=where)
    if tp in (int, float) and isinstance(value, bool):
        raise ConfigError(f"expected {'an integer' if tp is int else 'a number'}, got the boolean {value!r}",
                          path=source, field=where)
    if tp is float and isinstance(value, int):
        return float(value)
    if tp is float and isinstance(value, float) and math.isnan(value):
        raise ConfigError("expected a number, got nan", path=source, field=where)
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
    except InputError as e:  # a value check of the class: name the file it came from, and the table
        field = e.field
        if prefix and field and "." not in field:
            field = f"{prefix}.{field}"
        if e.path is not None or (source is None and field == e.field):
            raise
        raise ConfigError(e.message, path=source, field=field) from None


def to_dict(obj) -> dict:
    return dataclasses.asdict(obj)
