"""The one JSON rule for what this project writes: NaN and infinities are null (orjson's rule,
as in the MCAP logs), so every file and bus sample is strict JSON any parser reads."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import orjson


def dumps(obj: Any, *, indent: bool = False, default: Callable[[Any], Any] | None = None) -> str:
    """`obj` as JSON text (numpy arrays and scalars natively); NaN -> null."""
    option = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS
    if indent:
        option |= orjson.OPT_INDENT_2
    return orjson.dumps(obj, default=default, option=option).decode()


def dumps_bytes(obj: Any, *, default: Callable[[Any], Any] | None = None) -> bytes:
    option = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS
    return orjson.dumps(obj, default=default, option=option)
