"""argparse value types that refuse what a command cannot use, with one clear message."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import Any


def _number(kind: Callable[[str], Any], lo: float, lo_open: bool) -> Callable[[str], Any]:
    what = "an integer" if kind is int else "a number"
    bound = f"> {lo:g}" if lo_open else f">= {lo:g}"

    def parse(text: str) -> Any:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} {bound}, got {text!r}") from None
        if not math.isfinite(v) or v < lo or (lo_open and v == lo):
            raise argparse.ArgumentTypeError(f"expected {what} {bound}, got {text!r}")
        return v

    parse.__name__ = f"{what} {bound}"
    return parse


positive_int = _number(int, 1, False)
nonneg_int = _number(int, 0, False)
positive_float = _number(float, 0.0, True)
nonneg_float = _number(float, 0.0, False)
