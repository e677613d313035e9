"""Image side of :mod:`jaxvs.edges`: gradient pyramids and bilinear sampling (jittable).

Images are ``(H, W)`` grey or ``(H, W, 3)`` RGB ``uint8``; pixel ``(u, v)`` is the centre of
column ``u``, row ``v`` (OpenCV's convention, :mod:`jaxvs.camera`). Level ``l`` of a pyramid is
at scale ``2^-l`` (2x2 averages), its pixel ``(u_l, v_l)`` centred at full-resolution
``(2^l (u_l + 0.5) - 0.5, ...)``.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

__all__ = ["prepare", "channel_pyramid", "gradient_levels", "bilinear"]


def _channels(image, colour: bool):
    """(H, W, C) float32 channels: the grey level, or R, G and B."""
    x = image.astype(jnp.float32)
    if x.ndim == 2:
        return x[..., None]
    if colour:
        return x
    return (x @ jnp.array([0.299, 0.587, 0.114], jnp.float32))[..., None]


def _blur(x, sigma: float):
    """Separable Gaussian blur of (H, W, C) channels, edges replicated."""
    r = max(1, int(math.ceil(2.5 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k = (k / k.sum()).astype(np.float32)
    pad = jnp.pad(x, ((r, r), (r, r), (0, 0)), mode="edge")
    h, w = x.shape[:2]
    rows = sum(float(k[i]) * pad[:, i : i + w] for i in range(2 * r + 1))
    return sum(float(k[i]) * rows[i : i + h] for i in range(2 * r + 1))


def _gradient(x):
    """(H, W, 2C): ``d/du`` then ``d/dv`` of each of the (H, W, C) channels (central)."""
    p = jnp.pad(x, ((1, 1), (1, 1), (0, 0)), mode="edge")
    gx = 0.5 * (p[1:-1, 2:] - p[1:-1, :-2])
    gy = 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])
    return jnp.concatenate([gx, gy], axis=-1)


def channel_pyramid(image, levels: int, colour: bool = False):
    """The channels of an image at ``levels`` scales: a tuple of ``(H_l, W_l, C)`` float32
    arrays (the grey level, or R, G and B with ``colour``), level ``l`` at scale ``2^-l`` (2x2
    averages; odd sizes drop the last row or column)."""
    g = _channels(jnp.asarray(image), colour)
    out = [g]
    for _ in range(1, levels):
        h, w = (g.shape[0] // 2) * 2, (g.shape[1] // 2) * 2
        g = g[:h, :w].reshape(h // 2, 2, w // 2, 2, -1).mean((1, 3))
        out.append(g)
    return tuple(out)


def gradient_levels(channels, blur: float = 1.0):
    """``(H_l, W_l, 2C)`` gradients (``d/du`` of the ``C`` channels, then ``d/dv``) of the
    blurred ``(H_l, W_l, C)`` channel images ``channels`` (:func:`channel_pyramid`), grey
    levels per pixel of each level."""
    return tuple(_gradient(_blur(g, blur) if blur > 0 else g) for g in channels)


def prepare(image, levels: int, blur: float = 1.0, colour: bool = False):
    """The gradient pyramid of an image: a tuple of ``levels`` arrays ``(H_l, W_l, 2C)``
    (``d/du`` of the ``C`` channels, then ``d/dv``, of the blurred image, grey levels per pixel
    of that level; ``C = 3`` for an RGB image with ``colour``, else 1, the grey level), level
    ``l`` at scale ``2^-l`` (2x2 averages; odd sizes drop the last row or column)."""
    return gradient_levels(channel_pyramid(image, levels, colour), blur)


def bilinear(img, uv):
    """Bilinear samples of ``img`` (H, W, C) at ``uv`` (..., 2); 0 outside the image."""
    h, w = img.shape[:2]
    u, v = uv[..., 0], uv[..., 1]
    inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    u = jnp.clip(u, 0, w - 1.001)
    v = jnp.clip(v, 0, h - 1.001)
    u0 = jnp.floor(u).astype(jnp.int32)
    v0 = jnp.floor(v).astype(jnp.int32)
    fu = (u - u0)[..., None]
    fv = (v - v0)[..., None]
    flat = img.reshape(h * w, -1)
    i = v0 * w + u0

    def at(j):
        return jnp.take(flat, j, axis=0, mode="clip")

    val = (1 - fv) * ((1 - fu) * at(i) + fu * at(i + 1)) + fv * (
        (1 - fu) * at(i + w) + fu * at(i + w + 1)
    )
    return jnp.where(inside[..., None], val, 0.0)
