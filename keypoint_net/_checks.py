"""Checks of configuration values: a bad one raises a ValueError naming the field and what was
expected, when the configuration is made, not deep inside a compiled program."""

from __future__ import annotations

import math
import numbers


def integer(value, name: str, lo: int = 0) -> None:
    """``value`` is an int (a NumPy integer too, not a bool) and ``>= lo``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")


def real(
    value,
    name: str,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    """``value`` is a finite real number (not a bool) within ``[lo, hi]`` (an end open where
    asked; ``None``: unbounded)."""
    ok = not isinstance(value, bool) and isinstance(value, numbers.Real)
    ok = ok and math.isfinite(value)
    if ok and lo is not None:
        ok = value > lo if lo_open else value >= lo
    if ok and hi is not None:
        ok = value < hi if hi_open else value <= hi
    if not ok:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        span = f"{left}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}{right}"
        raise ValueError(f"{name} must be a finite number in {span}, got {value!r}")
