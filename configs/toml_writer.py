"""The one TOML writer: settings as TOML, and top-level keys rewritten in a file that keeps its
comments. A non-finite float is refused here, as the loader refuses it: no setting means it."""

from __future__ import annotations

import json
import math
import re
import tomllib
from collections.abc import Mapping
from typing import Any

from configs.loader import ConfigError

_KEY_LINE = re.compile(r"^(?P<key>[A-Za-z0-9_-]+)\s*=\s*(?P<rest>.*)$")


def toml_value(value: Any) -> str:
    """A TOML literal for what our settings hold (bool, int, float, str, nested lists)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ConfigError(f"cannot write {value!r} to TOML: settings are finite numbers")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # JSON's string escapes are valid in a TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def dump_toml(data: Mapping[str, Any]) -> str:
    """Plain data (as `configs.loader.to_dict` gives) as TOML that `from_dict` reads back to the
    same settings. None means "the default" and is left out, as TOML has no null."""
    lines: list[str] = []

    def table(prefix: str, d: Mapping[str, Any]) -> None:
        scalars = {k: v for k, v in d.items() if v is not None and not isinstance(v, dict)}
        if prefix and scalars:
            lines.append(f"[{prefix}]")
        lines.extend(f"{k} = {toml_value(v)}" for k, v in scalars.items())
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    return "\n".join(lines) + "\n"


def _comment_of(rest: str) -> str:
    """The trailing comment of a simple `key = value  # comment` line (strings without '#')."""
    in_str = False
    for i, ch in enumerate(rest):
        if ch == '"':
            in_str = not in_str
        elif ch == "#" and not in_str:
            return "  " + rest[i:].rstrip() if i else rest.rstrip()
    return ""


def _bracket_balance(text: str) -> int:
    """'[' minus ']' outside strings and comments (to skip multi-line arrays)."""
    balance, in_str = 0, False
    for ch in text:
        if ch == '"':
            in_str = not in_str
        elif not in_str:
            if ch == "#":
                break
            balance += (ch == "[") - (ch == "]")
    return balance


def set_toml_keys(text: str, changes: Mapping[str, Any]) -> str:
    """`text` with the given top-level keys set: replaced in place, or added before the first
    table. Comments, order and the tables are kept. Only top-level keys; checked by re-parsing."""
    lines = text.splitlines()
    todo = dict(changes)
    first_table = len(lines)
    depth = 0  # open brackets of a multi-line array value
    for n, line in enumerate(lines):
        stripped = line.strip()
        if depth:
            depth += _bracket_balance(stripped)
            continue
        if stripped.startswith("["):
            first_table = n
            break
        m = _KEY_LINE.match(stripped)
        if m:
            depth = _bracket_balance(m["rest"])
        if m and m["key"] in todo:
            key = m["key"]
            lines[n] = f"{key} = {toml_value(todo.pop(key))}{_comment_of(m['rest'])}"
    added = [f"{key} = {toml_value(value)}" for key, value in todo.items()]
    # After the last top-level line, so the blank line before the first table stays.
    at = first_table
    while at > 0 and not lines[at - 1].strip():
        at -= 1
    lines[at:at] = added
    out = "\n".join(lines) + "\n"
    parsed = tomllib.loads(out)
    for key, value in changes.items():
        want = list(value) if isinstance(value, tuple) else value
        if parsed.get(key) != want:
            raise ValueError(f"rewriting {key!r} failed: got {parsed.get(key)!r}")
    return out
