"""The two cameras of the rendered loop and the map between them.

The network works at its weights' image size (the render camera ``K_r``, e.g. 320 x 240). The
scene is rendered, and the controllers and the edge refinement run, in the image ``SCALE`` times
larger with the same field of view (:func:`image_config`), whose intrinsics are
:func:`controller_K`: ``u = s u_r + (s - 1) / 2`` (pixel centres), covariances times ``s^2``.
MuJoCo's principal point is ``((W - 1) / 2, (H - 1) / 2)`` at either size, which is that map
exactly. The network sees the controller image's ``s`` x ``s`` box average (:func:`network_view`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from keypoint_net import render

__all__ = ["SCALE", "controller_K", "image_config", "network_view"]

SCALE = 2
"""Controller pixels per network pixel (640 x 480 controller image and renders, 320 x 240 network
input)."""


def controller_K(K_render, scale: int = SCALE) -> np.ndarray:
    """(3, 3) intrinsics of the ``scale`` x larger image with the same optics."""
    K = np.array(K_render, np.float64)
    out = K.copy()
    out[:2, :2] *= scale
    out[:2, 2] = scale * K[:2, 2] + (scale - 1) / 2
    return out


def image_config(render_cfg: render.RenderConfig, width: int, height: int) -> render.RenderConfig:
    """``render_cfg`` (the network's input) at ``width`` x ``height``, the same field of view:
    the camera of the controller image, whose intrinsics are :func:`controller_K` of the
    network's.

    Raises:
      ValueError: ``width`` x ``height`` is not one integer multiple of the render's size, or
        (a check of the camera model) the intrinsics differ from :func:`controller_K` by more
        than 1e-6.
    """
    H, W = render_cfg.height, render_cfg.width
    s = int(width) // W
    if s < 1 or s * W != width or s * H != height:
        raise ValueError(
            f"width, height = {width}, {height} must be one integer multiple of the render's "
            f"{W} x {H}"
        )
    cfg = dataclasses.replace(render_cfg, width=int(width), height=int(height))
    # MuJoCo puts the principal point at ((W - 1) / 2, (H - 1) / 2) at any size, which is
    # controller_K's (s - 1) / 2 shift of the pixel centres.
    want = controller_K(render.camera_matrix(render_cfg), s)
    if not np.allclose(render.camera_matrix(cfg), want, rtol=0.0, atol=1e-6):
        raise ValueError(
            f"the {width} x {height} render's camera {render.camera_matrix(cfg).tolist()} is not "
            f"controller_K of the network's, {want.tolist()}"
        )
    return cfg


def network_view(image, scale: int) -> jax.Array:
    """The network's input from a controller-size image: ``image`` (..., H, W, 3) uint8
    averaged over ``scale`` x ``scale`` boxes, (..., H / scale, W / scale, 3) float32 in [0, 1]
    (grey levels / 255, not rounded). Box ``(i, j)`` covers rows ``s i .. s i + s - 1`` and
    columns ``s j .. s j + s - 1``: its centre is the full image's pixel ``s j + (s - 1) / 2``,
    as :func:`keypoint_net.voting.upscale` maps it back."""
    x = jnp.asarray(image).astype(jnp.float32)
    *lead, H, W, C = x.shape
    s = int(scale)
    if H % s or W % s:
        raise ValueError(f"image of {W} x {H} px is not a multiple of scale {s}")
    x = x.reshape(*lead, H // s, s, W // s, s, C).mean(axis=(-4, -2))
    return x / 255.0
