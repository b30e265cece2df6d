"""The one JSON rule for what this project writes: NaN and infinities are null (orjson's rule,
as in the MCAP logs), so every file and bus sample is strict JSON any parser reads."""

from __future__ import annotations

import math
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


def nan_to_null(obj: Any) -> Any:
    """`obj` with every non-finite float (numpy arrays as lists first) replaced by None, for
    the json module, whose float text the bus keeps (orjson writes float32 arrays shorter)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: nan_to_null(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [nan_to_null(v) for v in obj]
    if hasattr(obj, "tolist"):
        return nan_to_null(obj.tolist())
    return obj
