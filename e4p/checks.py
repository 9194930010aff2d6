"""Argument checks the library's entry points share: a count or rate out of range named by its
parameter, where it was a ZeroDivisionError, a message from deep in torch, or a quiet answer (a
boundary read off a grid of no flow times, the starting noise returned as actions)."""

from __future__ import annotations

import math
import numbers


def count(name: str, value, low: int = 1, what: str = "") -> int:
    """`value` as a whole number of at least `low` (numpy's integers too, not bool or 2.0)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise ValueError(f"{name} must be a whole number{f' of {what}' if what else ''}, at least {low}, "
                         f"got {value!r}")
    return int(value)


def within(name: str, value, lo: float, hi: float, *, open_lo: bool = False, open_hi: bool = False) -> float:
    """`value` as a finite number in [lo, hi], either end left open on request."""
    ok = (isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
          and (lo < value if open_lo else lo <= value) and (value < hi if open_hi else value <= hi))
    if not ok:
        raise ValueError(f"{name} must be a number in {'(' if open_lo else '['}{lo:g}, {hi:g}{')' if open_hi else ']'}, "
                         f"got {value!r}")
    return float(value)
