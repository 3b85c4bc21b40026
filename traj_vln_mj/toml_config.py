"""TOML configuration files: the one way a file is read and a table checked against its schema.

Every reader of a TOML file goes through :func:`read_toml` (one message for a missing, unreadable
or malformed file) and checks its keys with :func:`check_keys` (unknown keys are rejected and the
valid ones listed). A file whose schema is a kw-only dataclass loads with :func:`load_toml_config`:
top-level keys are the dataclass's fields, a table whose field is itself a dataclass becomes that
dataclass (nested to any depth), numbers, strings, booleans, paths, tuples, literals and enums are
checked and converted, and the dataclass's own checks (``__post_init__`` raising
:class:`~traj_vln_mj.errors.ConfigError`) are reported with the file and the table.

Messages are one line, ``<file>: <table>: <what is wrong>; valid ...``.
"""

from __future__ import annotations

import dataclasses
import enum
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from traj_vln_mj.errors import ConfigError

T = TypeVar("T")


def read_toml(path: str | Path, *, what: str) -> dict[str, Any]:
    """The parsed TOML document at ``path``; ``what`` names the file for the message (e.g.
    ``"response profile"``). :class:`ConfigError` if it is missing, unreadable or not TOML."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{what} {path} does not exist (cannot read it)") from None
    except (OSError, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) else "not UTF-8 text"
        raise ConfigError(f"{what} {path}: cannot read it ({reason})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{what} {path} is not valid TOML: {err}") from None


def check_keys(table: Mapping[str, Any], valid: Iterable[str], where: str) -> None:
    """Raise :class:`ConfigError` ``"<where>: unknown key(s) ...; valid keys: ..."`` if ``table``
    has a key outside ``valid`` (listed in the order given)."""
    allowed = list(valid)
    unknown = [key for key in table if key not in allowed]
    if unknown:
        raise ConfigError(
            f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}; "
            f"valid keys: {', '.join(allowed) or '(none)'}"
        )


def config_from_table(cls: type[T], table: Mapping[str, Any], *, source: str) -> T:
    """``cls`` (a dataclass) from a parsed TOML table; ``source`` (the file) starts every message.

    Unknown keys, tables where a value is expected (and the reverse), wrong types and missing
    required keys raise a one-line :class:`ConfigError` naming the key."""
    return _build(cls, table, source, "")


def load_toml_config(path: str | Path, cls: type[T], *, what: str) -> T:
    """``cls`` (a kw-only dataclass) from the TOML file at ``path``: :func:`read_toml` then
    :func:`config_from_table`. ``what`` names the file in messages (``"controller config"``)."""
    return config_from_table(cls, read_toml(path, what=what), source=str(path))


# --- building a dataclass from a table ------------------------------------------------------------


def _build(cls: type[T], table: Mapping[str, Any], source: str, section: str) -> T:
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    fields = [f for f in dataclasses.fields(cls) if f.init]
    where = f"{source}: {section}" if section else source
    check_keys(table, [f.name for f in fields], where)
    required = [
        f.name
        for f in fields
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    missing = [name for name in required if name not in table]
    if missing:
        plural = "s" if len(missing) > 1 else ""
        raise ConfigError(f"{where}: missing key{plural} {', '.join(missing)}")
    hints = typing.get_type_hints(cls)
    values = {
        key: _convert(value, hints[key], source, _dotted(section, key))
        for key, value in table.items()
    }
    try:
        return cls(**values)
    except ConfigError as err:
        msg = str(err)
        if section and not msg.startswith(f"{section}."):
            msg = f"{section}: {msg}"
        raise ConfigError(f"{source}: {msg}") from None


def _dotted(section: str, key: str) -> str:
    return f"{section}.{key}" if section else key


def _convert(value: Any, hint: Any, source: str, name: str) -> Any:
    """``value`` checked against (and converted to) the type ``hint`` of key ``name``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        return _convert(value, options[0], source, name) if len(options) == 1 else value
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            keys = ", ".join(f.name for f in dataclasses.fields(hint) if f.init)
            raise ConfigError(f"{source}: [{name}] must be a table with keys {keys}")
        return _build(hint, value, source, name)
    if isinstance(value, dict):
        raise ConfigError(f"{source}: {name} must be a value, not a table")
    if origin is typing.Literal:
        if value not in args:
            valid = ", ".join(repr(a) for a in args)
            raise ConfigError(f"{source}: {name} must be one of {valid}, got {value!r}")
        return value
    if origin is tuple:
        return _tuple(value, args, source, name)
    if isinstance(hint, type):
        return _scalar(value, hint, source, name)
    return value


def _tuple(value: Any, args: tuple[Any, ...], source: str, name: str) -> tuple[Any, ...]:
    if not isinstance(value, list):
        raise ConfigError(f"{source}: {name} must be a list, got {value!r}")
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(_convert(v, args[0], source, f"{name}[{i}]") for i, v in enumerate(value))
    if args and len(value) != len(args):
        raise ConfigError(f"{source}: {name} must be a list of {len(args)}, got {value!r}")
    if not args:
        return tuple(value)
    return tuple(
        _convert(v, a, source, f"{name}[{i}]")
        for i, (v, a) in enumerate(zip(value, args, strict=True))
    )


def _scalar(value: Any, kind: type, source: str, name: str) -> Any:
    if issubclass(kind, enum.Enum):
        try:
            return kind(value)
        except ValueError:
            valid = ", ".join(repr(m.value) for m in kind)
            raise ConfigError(f"{source}: {name} must be one of {valid}, got {value!r}") from None
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {name} must be true or false, got {value!r}")
        return value
    if kind in (int, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{source}: {name} must be a number, got {value!r}")
        if kind is int:
            if not float(value).is_integer():
                raise ConfigError(f"{source}: {name} must be an integer, got {value!r}")
            return int(value)
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: {name} must be a string, got {value!r}")
        return value
    if issubclass(kind, Path):
        if not isinstance(value, str):
            raise ConfigError(f"{source}: {name} must be a path (a string), got {value!r}")
        return Path(value)
    return value


__all__ = ["check_keys", "config_from_table", "load_toml_config", "read_toml"]
