"""Pinhole camera in OpenCV/ViSP conventions: x right, y down, z along the optical axis.

``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` (pixels; ``s`` is the skew, 0 for real cameras),
``u = fx X/Z + s Y/Z + cx``, ``v = fy Y/Z + cy``. No lens distortion: undistort keypoints
beforehand (``cv2.undistortPoints`` with ``P=K``) when using a distorted camera.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs._checks import as_float

__all__ = [  # the functions; the constants D435_K and D435_SIZE are module attributes
    "project",
    "project_jacobian",
    "normalize",
    "denormalize",
    "intrinsics",
    "in_image",
]

D435_K = ((615.0, 0.0, 320.0), (0.0, 615.0, 240.0), (0.0, 0.0, 1.0))
"""Intel RealSense D435 colour intrinsics at 640 x 480 px (:data:`D435_SIZE`), the paper's
camera: ``K`` (3, 3) as nested tuples (hashable, a default of frozen settings; no JAX array at
import). ``jnp.asarray(D435_K, dtype)`` is the matrix."""

D435_SIZE = (640, 480)
"""``(width, height)`` of the D435 colour image of :data:`D435_K`, px."""


@xb.full_precision
def intrinsics(fx, fy, cx, cy, dtype=None):
    """The 3x3 matrix ``K`` from focal lengths and principal point (pixels)."""
    return jnp.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


@xb.full_precision
def project(K, p_c):
    """Pixel ``(u, v)`` (..., 2) of camera-frame points ``p_c`` (..., 3) in metres.

    Points at or behind the camera give non-finite or meaningless pixels; the filter and the
    controllers mask them with ``p_c[..., 2] > min_depth`` before use.
    """
    K = as_float(K, "K", (3, 3))
    p_c = as_float(p_c, "p_c", (3,), batch=True)
    x = p_c[..., 0] / p_c[..., 2]
    y = p_c[..., 1] / p_c[..., 2]
    u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
    v = K[1, 1] * y + K[1, 2]
    return jnp.stack([u, v], axis=-1)


@xb.full_precision
def project_jacobian(K, p_c):
    """``d project(K, p_c) / d p_c`` (..., 2, 3).

    ``[[fx/Z, s/Z, -(fx X + s Y)/Z^2], [0, fy/Z, -fy Y/Z^2]]``.
    """
    K = as_float(K, "K", (3, 3))
    p_c = as_float(p_c, "p_c", (3,), batch=True)
    X, Y, Z = p_c[..., 0], p_c[..., 1], p_c[..., 2]
    iz = 1.0 / Z
    iz2 = iz * iz
    fx, s, fy = K[0, 0], K[0, 1], K[1, 1]
    zero = jnp.zeros_like(X)
    row_u = jnp.stack([fx * iz, s * iz, -(fx * X + s * Y) * iz2], axis=-1)
    row_v = jnp.stack([zero, fy * iz, -fy * Y * iz2], axis=-1)
    return jnp.stack([row_u, row_v], axis=-2)


@xb.full_precision
def normalize(K, uv):
    """Normalised image coordinates ``(x, y) = (X/Z, Y/Z)`` (..., 2) of pixels ``uv`` (..., 2)."""
    K = as_float(K, "K", (3, 3))
    uv = as_float(uv, "uv", (2,), batch=True)
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return jnp.stack([x, y], axis=-1)


@xb.full_precision
def denormalize(K, xy):
    """Pixels (..., 2) of normalised coordinates ``xy`` (..., 2); inverse of :func:`normalize`."""
    K = as_float(K, "K", (3, 3))
    xy = as_float(xy, "xy", (2,), batch=True)
    u = K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2]
    v = K[1, 1] * xy[..., 1] + K[1, 2]
    return jnp.stack([u, v], axis=-1)


@xb.full_precision
def in_image(uv, width, height):
    """Boolean (...,): pixel inside ``[0, width) x [0, height)``."""
    uv = as_float(uv, "uv", (2,), batch=True)
    return (uv[..., 0] >= 0) & (uv[..., 0] < width) & (uv[..., 1] >= 0) & (uv[..., 1] < height)
