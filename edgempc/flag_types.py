"""argparse types that check a flag with its owner's rule, as a one-line usage error."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from configs.loader import check_range


def flag(kind: type, check: Callable[[Any], object]) -> Callable[[str], Any]:
    """An argparse type: `kind(text)`, then `check(value)`, whose ValueError (the owner's
    message, with the range) becomes argparse's one-line usage error."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {kind.__name__}: {text!r}") from None
        try:
            check(value)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def in_range(name: str, lo: float, hi: float, unit: str = "") -> Callable[[float], None]:
    return lambda value: check_range(name, value, lo, hi, unit)


PORT = flag(int, in_range("port", 0, 65535))  # 0 = a free port
