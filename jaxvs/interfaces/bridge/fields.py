"""The protocol's field checks: every value read from the wire goes through one of these, and
each error is a :class:`ProtocolError` naming the JSON field (``keypoints[4]``, ``image.shape``).

They read JSON values (``json.loads``' ``dict``, ``list``, ``int``, ``float``, ``str``, ``bool``,
``None``): a boolean is not a number, a number must be finite, and the ranges keep the float32
servo finite (a focal length of at most 1e6 px, variances in [1e-6, 1e8] px^2).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

__all__ = ["ProtocolError"]


class ProtocolError(ValueError):
    """A malformed request; ``field`` names what was wrong (``"header"`` for the message itself)."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


def numeric(x, shape) -> np.ndarray | None:
    """Fast path for nested lists of JSON numbers (the caller has ruled out booleans): a finite
    float64 array of ``shape``, or None (then the element-wise path finds and names the error)."""
    try:
        a = np.array(x)
    except (ValueError, TypeError, OverflowError):
        return None
    if a.shape != shape or a.dtype.kind not in "fi":
        return None
    a = a.astype(np.float64)
    return a if np.isfinite(a).all() else None


def is_number(x) -> bool:
    """A JSON number (a boolean is not one)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def number(x, field: str, *, lo=None, hi=None, lo_open=False) -> float:
    """A finite JSON number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``) as a float."""
    if not is_number(x):
        raise ProtocolError(field, f"must be a number, got {kind(x)}")
    try:
        v = float(x)
    except OverflowError:
        v = math.inf
    if not math.isfinite(v):
        raise ProtocolError(field, f"must be finite, got {v}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ProtocolError(field, f"must be {'>' if lo_open else '>='} {lo}, got {v}")
    if hi is not None and v > hi:
        raise ProtocolError(field, f"must be <= {hi}, got {v}")
    return v


def integer(x, field: str, *, lo=None, hi=None) -> int:
    """A JSON integer in ``[lo, hi]``."""
    if not isinstance(x, int) or isinstance(x, bool):
        raise ProtocolError(field, f"must be an integer, got {kind(x)}")
    if lo is not None and x < lo:
        raise ProtocolError(field, f"must be >= {lo}, got {x}")
    if hi is not None and x > hi:
        raise ProtocolError(field, f"must be <= {hi}, got {x}")
    return x


def optional(x, parse: Callable, field: str, **kw):
    """None for a JSON null, else ``parse(x, field, **kw)``."""
    return None if x is None else parse(x, field, **kw)


def kind(x) -> str:
    """What a JSON value is, for an error message (``"a string"``, ``"a list of 3"``)."""
    if x is None:
        return "null"
    if isinstance(x, bool):
        return "a boolean"
    if isinstance(x, str):
        return "a string"
    if isinstance(x, list):
        return f"a list of {len(x)}"
    if isinstance(x, dict):
        return "an object"
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return type(x).__name__


def array(x, field: str, shape: Sequence[int]) -> np.ndarray:
    """Nested JSON lists of finite numbers of exactly ``shape`` -> float64 array."""
    if not shape:
        return np.float64(number(x, field))
    if not isinstance(x, list):
        raise ProtocolError(field, f"must be a list of {shape[0]}, got {kind(x)}")
    if len(x) != shape[0]:
        raise ProtocolError(field, f"must have {shape[0]} entries, got {len(x)}")
    return np.array([array(e, f"{field}[{i}]", shape[1:]) for i, e in enumerate(x)], np.float64)


def vector6_positive(x, field: str) -> tuple:
    """Six numbers > 0 (per-axis limits) as a tuple of floats."""
    a = array(x, field, (6,))
    for i, v in enumerate(a):
        if not v > 0:
            raise ProtocolError(f"{field}[{i}]", f"must be > 0, got {v}")
    return tuple(float(v) for v in a)


def intrinsics(x, field: str) -> tuple:
    """A pinhole ``K`` (3, 3) as a tuple of rows."""
    K = array(x, field, (3, 3))
    if not (0 < K[0, 0] <= 1e6 and 0 < K[1, 1] <= 1e6):
        # 1e6 px: far beyond any lens, and well inside the servo's float32.
        raise ProtocolError(field, "focal lengths K[0][0] and K[1][1] must be in (0, 1e6] px")
    if not (K[0, 1] == 0 and K[1, 0] == 0 and K[2, 0] == 0 and K[2, 1] == 0 and K[2, 2] == 1):
        raise ProtocolError(field, "must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    return tuple(map(tuple, K.tolist()))


def pose(x, field: str) -> np.ndarray:
    """A 4x4 rigid transform (rotation orthonormal to 1e-4, det +1, last row 0 0 0 1)."""
    T = array(x, field, (4, 4))
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ProtocolError(field, "last row must be [0, 0, 0, 1]")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ProtocolError(field, "rotation block must be orthonormal with determinant +1")
    if np.abs(T[:3, 3]).max() > 100.0:
        raise ProtocolError(field, "translation must be within 100 m")
    return T


def check_fields(h: dict, where: str, required: Sequence[str], allowed: Sequence[str]) -> None:
    """The fields of a ``where`` request ``h``: every ``required`` one, and no other than these,
    ``allowed`` and ``type``."""
    for name in required:
        if name not in h:
            raise ProtocolError(name, f"missing (required in a {where} request)")
    allowed = set(required) | set(allowed) | {"type"}
    for name in h:
        if name not in allowed:
            raise ProtocolError(
                name, f"unexpected field in a {where} request; allowed: {sorted(allowed)}"
            )


def probability(x, field) -> float:
    """A number in (0, 1)."""
    v = number(x, field, lo=0, hi=1, lo_open=True)
    if v >= 1:
        raise ProtocolError(field, f"must be < 1, got {v}")
    return v


def desired_pose(x, field) -> tuple:
    """A rigid ``T_cdo`` (4, 4) with the object in front of the camera, as a tuple of rows."""
    T = pose(x, field)
    if T[2, 3] <= 0:
        raise ProtocolError(field, "the object must be in front of the camera (t_z > 0)")
    return tuple(map(tuple, T.tolist()))


def choice(x, field, options):
    """A string among ``options``."""
    if not isinstance(x, str) or x not in options:
        raise ProtocolError(field, f"must be one of {list(options)}, got {x!r}")
    return x
