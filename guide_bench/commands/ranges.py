"""argparse ``type=`` checks for numeric options: a value out of range is refused while the
arguments are parsed (``error: argument --samples: must be a whole number >= 1, got 0``),
before any work."""

from __future__ import annotations

import argparse
import math


def whole(minimum: int):
    """A whole number >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a whole number >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be a whole number >= {minimum}, got {value}")
        return value

    parse.__name__ = f"whole number >= {minimum}"
    return parse


def real(minimum: float | None = None, maximum: float | None = None, *, above: bool = False,
         below: bool = False):
    """A finite number in [minimum, maximum] (``above``/``below``: the bound itself excluded)."""
    lo = "" if minimum is None else f"{'>' if above else '>='} {minimum:g}"
    hi = "" if maximum is None else f"{'<' if below else '<='} {maximum:g}"
    want = " and ".join(x for x in (lo, hi) if x) or "finite"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        bad = (not math.isfinite(value)
               or (minimum is not None and (value <= minimum if above else value < minimum))
               or (maximum is not None and (value >= maximum if below else value > maximum)))
        if bad:
            raise argparse.ArgumentTypeError(f"must be a number {want}, got {text!r}")
        return value

    parse.__name__ = f"number {want}"
    return parse
