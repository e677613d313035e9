"""Argument checks shared by the public functions.

Shapes are static under ``jax.jit``, so these checks run at trace time as well as in eager calls:
a wrong shape or a non-floating dtype raises ``ValueError`` naming the argument and what was
expected. Values of arrays (NaN, inf, points behind the camera) are never checked here: inside jit
they are handled by masks and reported in status fields. Options given as Python or NumPy numbers
(a count, a period, a scale) are checked when they are concrete (:func:`int_at_least`,
:func:`finite_positive`); traced ones pass through. Fields of a frozen configuration dataclass
are checked once, when it is made (:func:`integer`, :func:`real`), not deep inside a compiled
program.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np


def _fmt(shape: Sequence[int | str | None]) -> str:
    return "(" + ", ".join("..." if s is None else str(s) for s in shape) + ")"


def as_float(x, name: str, shape: Sequence[int | str | None], *, batch: bool = False):
    """Return ``x`` as a floating JAX array after checking its trailing shape.

    Args:
      x: array-like input.
      name: argument name used in error messages.
      shape: expected trailing shape; an int fixes a dimension, a string names a dimension that
        must agree with other arguments (checked by the caller), ``None`` accepts any size.
      batch: if True, any number of leading batch dimensions is accepted.
    """
    arr = jnp.asarray(x)
    if not (jnp.issubdtype(arr.dtype, jnp.floating)):
        raise ValueError(f"{name} must be a floating-point array, got dtype {arr.dtype}")
    nd = len(shape)
    ok = arr.ndim >= nd if batch else arr.ndim == nd
    if ok:
        tail = arr.shape[arr.ndim - nd :]
        ok = all(not isinstance(s, int) or s == d for s, d in zip(shape, tail, strict=True))
    if not ok:
        expected = ("(..., " + _fmt(shape)[1:]) if batch and nd else _fmt(shape)
        raise ValueError(f"{name} must have shape {expected}, got {tuple(arr.shape)}")
    return arr


def real_scalar(x, name: str, dtype=None):
    """``x`` as a JAX scalar (shape ``()``) of a real (integer or floating) dtype, cast to ``dtype``
    when given, or a ValueError naming the argument. Traced values are checked too (their shape
    and dtype are static); their value is not."""
    arr = jnp.asarray(x)
    if arr.dtype == bool or not (
        jnp.issubdtype(arr.dtype, jnp.floating) or jnp.issubdtype(arr.dtype, jnp.integer)
    ):
        raise ValueError(f"{name} must be a real number, got dtype {arr.dtype}")
    if arr.shape != ():
        raise ValueError(f"{name} must be a scalar, got shape {tuple(arr.shape)}")
    return arr if dtype is None else arr.astype(dtype)


def same_dim(name_a: str, a: int, name_b: str, b: int, what: str = "N") -> None:
    """Raise if two named dimensions disagree."""
    if a != b:
        raise ValueError(f"{name_a} and {name_b} must agree on {what}: got {a} and {b}")


def positive_scalar(x, name: str) -> None:
    """Reject a concrete non-positive Python/NumPy scalar (traced values pass through)."""
    if isinstance(x, (int, float)) and not x > 0:
        raise ValueError(f"{name} must be > 0, got {x}")


def real_number(x, name: str) -> float:
    """``float(x)`` of a concrete real number, or a ValueError naming the argument."""
    try:
        if isinstance(x, (bool, str, bytes)):
            raise TypeError
        return float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {x!r}") from None


def int_at_least(x, name: str, low: int) -> int:
    """``int(x)`` of a Python or NumPy integer ``>= low`` (a bool is not one), or a ValueError
    naming the argument."""
    if isinstance(x, bool) or not isinstance(x, int | np.integer) or x < low:
        raise ValueError(f"{name} must be an int >= {low}, got {x!r}")
    return int(x)


def finite_positive(x, name: str, why: str = "") -> float | None:
    """``float(x)`` of a concrete real number that is finite and > 0, or a ValueError naming the
    argument (``why`` is appended to the message); None for a traced value (not checked)."""
    if isinstance(x, jax.core.Tracer):
        return None
    v = real_number(x, name)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {x!r}{why}")
    return v


def concrete_values(x, name: str) -> np.ndarray | None:
    """The values of ``x`` (a number or an array of them) as a float64 NumPy array, for checks
    that can only run on known values; None for a traced ``x`` (its values are not known at trace
    time: it passes unchecked). A ValueError names the argument if ``x`` holds no real numbers."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        a = np.asarray(x)
    except (TypeError, ValueError):
        a = np.asarray(None)
    if a.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be a real number or an array of them, got {x!r}")
    return a.astype(np.float64)


def bool_mask(mask, n: int, name: str = "mask"):
    """``mask`` as a boolean ``(n,)`` array (all True when None), or a ValueError naming it."""
    if mask is None:
        return jnp.ones((n,), bool)
    mask = jnp.asarray(mask)
    if mask.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {tuple(mask.shape)}")
    return mask.astype(bool)


def choice(value: str, name: str, options: Sequence[str]) -> str:
    if value not in options:
        raise ValueError(f"{name} must be one of {list(options)}, got {value!r}")
    return value


def integer(value, name: str, lo: int = 0) -> None:
    """A configuration field ``value`` is an int (a NumPy integer too, not a bool) and ``>= lo``,
    or a ValueError naming the field."""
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
    """A configuration field ``value`` is a finite real number (not a bool) within ``[lo, hi]``
    (an end open where asked; ``None``: unbounded), or a ValueError naming the field and the
    interval."""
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
