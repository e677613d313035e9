"""The data of a ``frame`` and a ``teach`` request: keypoints (N, 2) px with covariances
(N, 2, 2) px^2 and a mask (N,) of the detected ones, or an image (H, W, 3) uint8 payload.

A keypoint must lie inside the configured image, a covariance be symmetric positive definite with
variances in [1e-6, 1e8] px^2 (``null`` exactly where its keypoint is), an image be of the
configured size. Headers without JSON booleans take a vectorised path that accepts exactly what
the element-wise one accepts; the element-wise one names the first bad element.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from jaxvs.interfaces.bridge import fields
from jaxvs.interfaces.bridge.config import ServoConfig
from jaxvs.interfaces.bridge.fields import ProtocolError

__all__ = ["Frame", "TeachFrame", "parse_frame", "parse_teach"]


@dataclasses.dataclass(frozen=True)
class Frame:
    """A frame request, checked: its ``seq``, ``stamp`` (s), ``dt`` (s, None: the configured),
    and keypoints ``z`` (N, 2), ``Q`` (N, 2, 2), ``mask`` (N,) or an ``image`` (H, W, 3) uint8
    (the others None)."""

    seq: int
    stamp: float
    dt: float | None
    z: np.ndarray | None  # (N, 2)
    Q: np.ndarray | None  # (N, 2, 2)
    mask: np.ndarray | None  # (N,)
    image: np.ndarray | None  # (H, W, 3) uint8


_IMAGE_DTYPES = ("uint8",)


def parse_frame(
    h: dict, payloads: Sequence[bytes], cfg: ServoConfig, n: int, fast: bool = False
) -> Frame:
    """Validate a frame header (and its image payload) against the configuration.

    ``fast``: the raw header holds no JSON boolean (``true``/``false``), so nested lists may be
    converted by NumPy in one call (which would otherwise read ``true`` as 1.0).
    """
    fields.check_fields(h, "frame", ("seq", "stamp"), ("dt", "keypoints", "covariances", "image"))
    seq = fields.integer(h["seq"], "seq", lo=0, hi=2**53)
    stamp = fields.number(h["stamp"], "stamp", lo=0)
    dt = fields.optional(h.get("dt"), fields.number, "dt", lo=0, hi=1.0, lo_open=True)
    return Frame(seq, stamp, dt, *_frame_data(h, payloads, cfg, n, fast))


def _frame_data(h: dict, payloads: Sequence[bytes], cfg: ServoConfig, n: int, fast=False):
    """``(z, Q, mask, image)`` of a frame or teach header: keypoints (+ covariances) with no
    payload, or an image with its payload (the others None)."""
    has_kp, has_img = "keypoints" in h, "image" in h
    if has_kp == has_img:
        raise ProtocolError("keypoints", "a frame carries either keypoints or an image, not both")
    if has_img:
        if "covariances" in h:
            raise ProtocolError("covariances", "not allowed with an image (the network gives them)")
        return None, None, None, _parse_image(h["image"], payloads, cfg)
    if payloads:
        raise ProtocolError("payload", f"a keypoint frame takes no payload, got {len(payloads)}")
    z, mask = _parse_keypoints(h["keypoints"], n, cfg, fast)
    Q = _parse_covariances(h.get("covariances"), mask, n, cfg, fast)
    return z, Q, mask, None


@dataclasses.dataclass(frozen=True)
class TeachFrame:
    """A teach request, checked: a frame's data (:class:`Frame`) and ``restart``."""

    z: np.ndarray | None  # (N, 2)
    Q: np.ndarray | None  # (N, 2, 2)
    mask: np.ndarray | None  # (N,)
    image: np.ndarray | None  # (H, W, 3) uint8
    restart: bool


def parse_teach(h: dict, payloads: Sequence[bytes], cfg: ServoConfig, n: int) -> TeachFrame:
    """Validate a teach header: a frame's ``keypoints`` (+ ``covariances``) or ``image``, no
    ``seq``/``stamp`` (the robot is held still), and ``restart`` (optional boolean: drop the
    frames collected so far first)."""
    fields.check_fields(h, "teach", (), ("keypoints", "covariances", "image", "restart"))
    restart = h.get("restart", False)
    if not isinstance(restart, bool):
        raise ProtocolError("restart", f"must be true or false, got {fields.kind(restart)}")
    return TeachFrame(*_frame_data(h, payloads, cfg, n), restart)


def _parse_keypoints(x, n: int, cfg: ServoConfig, fast: bool = False):
    if not isinstance(x, list):
        raise ProtocolError(
            "keypoints", f"must be a list of {n} [u, v] pairs, got {fields.kind(x)}"
        )
    if len(x) != n:
        raise ProtocolError(
            "keypoints", f"must have {n} entries (object {cfg.object!r}), got {len(x)}"
        )
    if fast:  # no JSON boolean anywhere: numpy's own conversion is exact, check it vectorised
        z = fields.numeric(x, (n, 2))
        if z is not None and (z >= 0).all() and (z < (cfg.width, cfg.height)).all():
            return z, np.ones((n,), bool)
    z = np.zeros((n, 2), np.float64)
    mask = np.zeros((n,), bool)
    for i, p in enumerate(x):
        if p is None:
            continue  # not detected
        f = f"keypoints[{i}]"
        z[i] = fields.array(p, f, (2,))
        if not (0.0 <= z[i, 0] < cfg.width and 0.0 <= z[i, 1] < cfg.height):
            raise ProtocolError(
                f, f"({z[i, 0]:g}, {z[i, 1]:g}) is outside the {cfg.width}x{cfg.height} image"
            )
        mask[i] = True
    return z, mask


def _parse_covariances(
    x, mask: np.ndarray, n: int, cfg: ServoConfig, fast: bool = False
) -> np.ndarray:
    if x is None:
        return np.broadcast_to(np.eye(2) * cfg.sigma_px**2, (n, 2, 2)).copy()
    if not isinstance(x, list):
        raise ProtocolError(
            "covariances", f"must be a list of {n} 2x2 matrices, got {fields.kind(x)}"
        )
    if len(x) != n:
        raise ProtocolError("covariances", f"must have {n} entries, got {len(x)}")
    a = fields.numeric(x, (n, 2, 2)) if fast and mask.all() else None
    if a is not None:  # fast path: the checks below, vectorised
        d00, d11, d01, d10 = a[:, 0, 0], a[:, 1, 1], a[:, 0, 1], a[:, 1, 0]
        scale = np.maximum(np.maximum(np.abs(d00), np.abs(d11)), 1e-12)
        ok = (
            (np.abs(d01 - d10) <= 1e-6 * scale)
            & (d00 * d11 - d01 * d10 > 0)
            & (d00 >= 1e-6)
            & (d11 >= 1e-6)
            & (np.maximum(d00, d11) <= 1e8)
        )
        if ok.all():
            return a
    Q = np.broadcast_to(np.eye(2) * cfg.sigma_px**2, (n, 2, 2)).copy()
    for i, c in enumerate(x):
        f = f"covariances[{i}]"
        if c is None:
            if mask[i]:
                raise ProtocolError(f, f"is null but keypoints[{i}] is not")
            continue
        if not mask[i]:
            raise ProtocolError(f, f"must be null where keypoints[{i}] is null")
        a = fields.array(c, f, (2, 2))
        scale = max(abs(a[0, 0]), abs(a[1, 1]), 1e-12)
        if abs(a[0, 1] - a[1, 0]) > 1e-6 * scale:
            raise ProtocolError(f, "must be symmetric")
        det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
        if not (a[0, 0] > 0 and det > 0):
            raise ProtocolError(f, "must be positive definite")
        if a[0, 0] < 1e-6 or a[1, 1] < 1e-6 or max(a[0, 0], a[1, 1]) > 1e8:
            raise ProtocolError(f, "variances must lie in [1e-6, 1e8] px^2")
        Q[i] = a
    return Q


def _parse_image(x, payloads: Sequence[bytes], cfg: ServoConfig) -> np.ndarray:
    if not isinstance(x, dict):
        raise ProtocolError("image", f"must be an object {{shape, dtype}}, got {fields.kind(x)}")
    for k in x:
        if k not in ("shape", "dtype"):
            raise ProtocolError(f"image.{k}", "unexpected field; allowed: ['dtype', 'shape']")
    for k in ("shape", "dtype"):
        if k not in x:
            raise ProtocolError(f"image.{k}", "missing")
    shape = x["shape"]
    if not isinstance(shape, list) or len(shape) != 3:
        raise ProtocolError("image.shape", f"must be [H, W, 3], got {shape!r}")
    H, W, C = (fields.integer(s, f"image.shape[{i}]", lo=1, hi=16384) for i, s in enumerate(shape))
    if (H, W, C) != (cfg.height, cfg.width, 3):
        raise ProtocolError(
            "image.shape", f"must be [{cfg.height}, {cfg.width}, 3] (configured), got {shape}"
        )
    if x["dtype"] not in _IMAGE_DTYPES:
        raise ProtocolError(
            "image.dtype", f"must be one of {list(_IMAGE_DTYPES)}, got {x['dtype']!r}"
        )
    if len(payloads) != 1:
        raise ProtocolError(
            "payload", f"an image frame takes exactly 1 payload, got {len(payloads)}"
        )
    expected = H * W * C
    if len(payloads[0]) != expected:
        raise ProtocolError(
            "payload", f"is {len(payloads[0])} bytes, image.shape {shape} needs {expected}"
        )
    return np.frombuffer(payloads[0], np.uint8).reshape(H, W, C)
