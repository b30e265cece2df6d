"""Load TOML settings files into frozen dataclasses, with errors that name file, key and range.

The dataclasses own their rules: each checks its ranges in `__post_init__` (raising ValueError
that names the field), and this module adds what a file needs on top: unknown keys (typos, with
a suggestion), wrong types, nested sections, and the file name in every message.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")

CONFIG_DIR = Path(__file__).resolve().parent
MISSION_DIR = CONFIG_DIR / "missions"


class ConfigError(ValueError):
    """A settings file or value that cannot be used; the message says where and why."""


def check_range(name: str, value: float, lo: float, hi: float, unit: str = "") -> None:
    """Raise ValueError naming the field and the allowed closed range (NaN never passes)."""
    if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
        u = f" {unit}" if unit else ""
        raise ValueError(f"{name} must be in [{lo}, {hi}]{u}, got {value!r}")


def check_finite(obj: Any) -> None:
    """Raise ValueError naming the first float field of dataclass `obj` (or entry of a tuple
    field) that is NaN or infinite: no setting means them, and NaN passes every `not x > 0`."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        items = value if isinstance(value, tuple | list) else (value,)
        for i, v in enumerate(items):
            for j, w in enumerate(v if isinstance(v, tuple | list) else (v,)):
                if isinstance(w, float) and not math.isfinite(w):
                    at = f"[{i}]" if items is value else ""
                    at += f"[{j}]" if isinstance(v, tuple | list) else ""
                    raise ValueError(f"{f.name}{at} must be a finite number, got {w!r}")


def read_toml(path: str | Path) -> dict[str, Any]:
    """The file's table; every way a path can be unusable is a ConfigError naming it."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a settings file") from None
    except PermissionError:
        raise ConfigError(f"{path}: cannot read the file (permission denied)") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start}): not a TOML file?") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    if not data:
        # An empty file used to mean "all defaults", which hid a truncated or wrong file.
        raise ConfigError(f"{path}: empty (no settings): delete it or give settings")
    return data


def load(cls: type[T], path: str | Path) -> T:
    return from_dict(cls, read_toml(path), where=str(path))


def from_dict(cls: type[T], data: Mapping[str, Any], where: str) -> T:
    """Build `cls` from a mapping; every error message starts with `where` and the key path."""
    return _build(cls, data, where, prefix="")


def _build(cls: type[T], data: Any, where: str, prefix: str) -> T:
    section = prefix.rstrip(".") or "top level"
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: [{section}] must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            close = difflib.get_close_matches(key, fields, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(
                f"{where}: unknown key '{prefix}{key}'{hint}; allowed keys: {', '.join(fields)}"
            )
        kwargs[key] = _coerce(hints[key], value, where, f"{prefix}{key}")
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: [{section}] {exc}") from None


def _coerce(tp: Any, value: Any, where: str, key: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        last: ConfigError | None = None
        for arg in non_none:
            try:
                return _coerce(arg, value, where, key)
            except ConfigError as exc:
                last = exc
        assert last is not None
        raise last
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, where, prefix=f"{key}.")
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: {key} must be a number, got {value!r}")
        if not math.isfinite(value):  # TOML has nan and inf literals; no setting means them
            raise ConfigError(f"{where}: {key} must be a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: {key} must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {key} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {key} must be a string, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: {key} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, where, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: {key} must have {len(args)} entries, got {len(value)}")
        return tuple(
            _coerce(a, v, where, f"{key}[{i}]")
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {key} must be one of {list(args)}, got {value!r}")
        return value
    return value


def to_dict(obj: Any) -> Any:
    """A dataclass tree as plain data (for logs and metadata)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return obj
