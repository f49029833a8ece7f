"""The one config dialect of every command: dicts, JSON/TOML files and ``--set KEY=VALUE`` overrides, read
into frozen dataclasses with unknown keys and wrong types rejected (:class:`~.errors.ConfigError`).

A dataclass's ``__post_init__`` may raise ``ValueError``/``AssertionError`` for bad values; they become a
ConfigError naming the section. Integers are not bools, numbers are never NaN, tuples take lists or
comma-separated strings.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import types
import typing
from pathlib import Path

from .errors import ConfigError


def require_table(values, where: str) -> dict:
    """``values`` if it is a table (dict; None → {}), else a ConfigError naming ``where``."""
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: expected a table of settings, got {type(values).__name__} {values!r}")
    return values


def coerce(cls, values, where: str):
    """Build dataclass ``cls`` from ``values`` (a dict), rejecting unknown keys and checking types."""
    values = require_table(values, where)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs = {k: check_type(v, hints[k], f"{where}.{k}") for k, v in values.items()}
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{where}: {e}") from None
    except (ValueError, AssertionError) as e:
        raise ConfigError(f"{where}: {e}") from None


def check_type(v, hint, where: str):
    """``v`` converted to ``hint`` (bool, int, float, str, tuple[...], Optional), else a ConfigError."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        errs = []
        for a in args:
            if a is type(None):
                continue
            try:
                return check_type(v, a, where)
            except ConfigError as e:
                errs.append(str(e))
        raise ConfigError(errs[0] if errs else f"{where}: bad value {v!r}")
    if origin is tuple:
        if isinstance(v, str):
            v = [s for s in v.split(",") if s]
        if not isinstance(v, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {v!r}")
        inner = args[0] if args else str
        return tuple(check_type(x, inner, where) for x in v)
    if hint is bool:
        if isinstance(v, bool):
            return v
        if isinstance(v, str) and v.lower() in ("true", "false", "1", "0", "yes", "no"):
            return v.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected true/false, got {v!r}")
    if hint is int:
        if isinstance(v, bool) or not isinstance(v, (int, str)):
            if isinstance(v, float) and v.is_integer():
                return int(v)
            raise ConfigError(f"{where}: expected an integer, got {v!r}")
        try:
            return int(v)
        except ValueError:
            raise ConfigError(f"{where}: expected an integer, got {v!r}") from None
    if hint is float:
        if isinstance(v, bool) or not isinstance(v, (int, float, str)):
            raise ConfigError(f"{where}: expected a number, got {v!r}")
        try:
            f = float(v)
        except ValueError:
            raise ConfigError(f"{where}: expected a number, got {v!r}") from None
        if math.isnan(f):
            raise ConfigError(f"{where}: expected a number, got {v!r}")
        return f
    if hint is str:
        if not isinstance(v, str):
            raise ConfigError(f"{where}: expected a string, got {v!r}")
        return v
    return v


def set_by_path(raw: dict, dotted: str, value) -> None:
    """Apply one ``--set stages.watertight.resolution=128`` override to a raw config (the value is parsed
    as JSON where it is JSON, else kept as a string)."""
    keys = [k.strip() for k in dotted.split(".")]
    if not all(keys):
        raise ConfigError(f"--set {dotted}: empty key")
    d = raw
    for k in keys[:-1]:
        d = d.setdefault(k, {})
        if not isinstance(d, dict):
            raise ConfigError(f"--set {dotted}: {k} is not a table")
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            pass
    d[keys[-1]] = value


def apply_sets(raw: dict, sets) -> dict:
    """Apply ``KEY=VALUE`` strings (``--set``) to ``raw`` in order; returns ``raw``."""
    for s in sets or ():
        if not isinstance(s, str) or "=" not in s:
            raise ConfigError(f"--set expects KEY=VALUE, got {s!r}")
        k, v = s.split("=", 1)
        set_by_path(raw, k.strip(), v.strip())
    return raw


def read_config_file(path: str | os.PathLike, what: str = "--config") -> dict:
    """A JSON or TOML (by suffix) config file as a dict; a missing, unreadable or malformed file, or one
    that is not a table, is a ConfigError naming it."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what}: config file does not exist: {p}")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{what}: cannot read config file {p}: {e}") from None
    try:
        if p.suffix.lower() == ".toml":
            import tomllib

            raw = tomllib.loads(text)
        else:
            raw = json.loads(text)
    except ValueError as e:  # JSONDecodeError and TOMLDecodeError are ValueErrors
        raise ConfigError(f"{what}: cannot parse config file {p}: {e}") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{what}: config file {p} must hold a table, not a {type(raw).__name__}")
    return raw


def plain(x):
    """Tuples → lists, recursively (a config dataclass's ``asdict`` made JSON-shaped)."""
    if isinstance(x, (tuple, list)):
        return [plain(v) for v in x]
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    return x
