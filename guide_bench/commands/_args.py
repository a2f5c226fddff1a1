"""argparse ``type=`` validators for the commands' numeric options: a value out of range is an
argparse error naming the option ("argument --n: must be an integer >= 2, got 0") before any work.
"""

from __future__ import annotations

import argparse
import math


def at_least(lo: int, or_zero: bool = False):
    """An integer >= ``lo`` (``at_least(1)``: a count of workers, samples ...); ``or_zero``: 0
    too, meaning "none" (``--bootstrap 0``)."""
    want = f"0 (none) or an integer >= {lo}" if or_zero else f"an integer >= {lo}"

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {want}, got {text!r}") from None
        if v < lo and not (or_zero and v == 0):
            raise argparse.ArgumentTypeError(f"must be {want}, got {v}")
        return v

    parse.__name__ = want
    return parse


def number_in(lo: float | None = None, hi: float | None = None, lo_open: bool = False, hi_open: bool = False):
    """A finite float in the interval from ``lo`` to ``hi`` (None: unbounded), ``*_open``
    excluding that end (``number_in(0, lo_open=True)``: a positive length)."""
    left = "" if lo is None else f"{'>' if lo_open else '>='} {lo:g}"
    right = "" if hi is None else f"{'<' if hi_open else '<='} {hi:g}"
    want = " and ".join(x for x in (left, right) if x)
    want = f"a number {want}" if want else "a finite number"

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {want}, got {text!r}") from None
        if not math.isfinite(v) or (lo is not None and (v <= lo if lo_open else v < lo)) \
                or (hi is not None and (v >= hi if hi_open else v > hi)):
            raise argparse.ArgumentTypeError(f"must be {want}, got {text}")
        return v

    parse.__name__ = want
    return parse


def int_list(lo: int):
    """Comma-separated integers, each >= ``lo`` ("16,32,48")."""

    def parse(text: str) -> list[int]:
        try:
            values = [int(t) for t in text.split(",") if t.strip()]
        except ValueError:
            values = []
        if not values or min(values) < lo:
            raise argparse.ArgumentTypeError(f"must be comma-separated integers >= {lo}, got {text!r}")
        return values

    parse.__name__ = f"integers >= {lo}"
    return parse
