"""PVNet's loss and the batches it is computed on (whole images, random crops, zoom-in crops).

Loss (PVNet): per pixel of the true visible mask, smooth-L1 (beta 1) between the predicted
vectors and the unit vectors to the true keypoints, averaged over mask pixels and the 2K
channels; plus the binary cross-entropy of the mask logits over all pixels.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from keypoint_net import crop as _crop
from keypoint_net import model as _model
from keypoint_net.train.config import Zoom

__all__ = ["target_vectors", "loss_fn", "random_crop", "zoom_crops"]


def target_vectors(kp, h: int, w: int):
    """Unit vectors (B, H, W, K, 2) from each pixel ``(u, v) = (col, row)`` to keypoints (B, K, 2)."""
    yy, xx = jnp.mgrid[0:h, 0:w]
    p = jnp.stack([xx, yy], -1).astype(jnp.float32)  # (H, W, 2)
    v = kp[:, None, None, :, :] - p[None, :, :, None, :]
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-6)


def loss_fn(
    params, rgb, mask, kp, model_cfg: _model.ModelConfig, seg_weight: float = 1.0,
    seg_balance: bool = True,
):  # fmt: skip
    """PVNet loss of a batch: rgb (B, H, W, 3) uint8, mask (B, H, W) bool, kp (B, K, 2).

    ``seg_balance``: average the cross-entropy over the part's pixels and over the background
    separately and add the halves (the part covers a few % of an image; plain averaging, as
    PVNet does, learns "all background" first and needs many more steps).
    Returns ``(loss, (seg_loss, vec_loss))``.
    """
    out = _model.apply(params, rgb, model_cfg)
    m = mask.astype(jnp.float32)
    ce = optax.sigmoid_binary_cross_entropy(out.seg, m)
    if seg_balance:
        fg = jnp.sum(ce * m) / jnp.maximum(jnp.sum(m), 1.0)
        bg = jnp.sum(ce * (1 - m)) / jnp.maximum(jnp.sum(1 - m), 1.0)
        seg_loss = 0.5 * (fg + bg)
    else:
        seg_loss = jnp.mean(ce)
    b, h, w = mask.shape
    tgt = target_vectors(kp, h, w)
    err = optax.huber_loss(out.vectors, tgt, delta=1.0)  # smooth-L1 with beta 1
    k = kp.shape[1]
    vec_loss = jnp.sum(err * m[..., None, None]) / (jnp.maximum(jnp.sum(m), 1.0) * 2 * k)
    return vec_loss + seg_weight * seg_loss, (seg_loss, vec_loss)


def random_crop(key, rgb, mask, kp, size):
    """Random (h, w) crops of a batch, each containing its last keypoint (the part's centre)
    where the image allows; keypoints are shifted into the crop's pixels."""
    h, w = size
    H, W = rgb.shape[1:3]
    if h > H or w > W:
        raise ValueError(f"crop {size} is larger than the images ({H}, {W})")
    centre = kp[:, -1, :]  # (B, 2) = (u, v)
    u = jax.random.uniform(key, (rgb.shape[0], 2), minval=0.15, maxval=0.85)
    x0 = jnp.clip(jnp.round(centre[:, 0] - u[:, 0] * w), 0, W - w).astype(jnp.int32)
    y0 = jnp.clip(jnp.round(centre[:, 1] - u[:, 1] * h), 0, H - h).astype(jnp.int32)

    def one(img, msk, k, x, y):
        img = jax.lax.dynamic_slice(img, (y, x, jnp.zeros_like(x)), (h, w, 3))
        msk = jax.lax.dynamic_slice(msk, (y, x), (h, w))
        return img, msk, k - jnp.stack([x, y]).astype(k.dtype)

    return jax.vmap(one)(rgb, mask, kp, x0, y0)


def zoom_crops(key, rgb, mask, kp, centre, radius, zoom: Zoom):
    """Jittered zoom-in crops of a batch: ``rgb`` (B, H, W, 3) uint8, ``mask`` (B, H, W) bool,
    ``kp`` (B, K, 2) px, the true windows ``centre`` (B, 2) px and ``radius`` (B,) px; returns
    ``(rgb (B, S, S, 3), mask (B, S, S), kp (B, K, 2))`` in crop pixels (``S = zoom.crop.size``)."""
    cfg = zoom.crop

    def one(k, img, msk, kpi, c, r):
        win = _crop.window(c, r, cfg)
        win = _crop.jitter(k, win, zoom.sigma_centre, zoom.sigma_scale, cfg=cfg)
        return (
            _crop.sample(img, win, cfg),
            _crop.sample_mask(msk, win, cfg),
            _crop.to_crop(kpi, win).astype(kpi.dtype),
        )

    keys = jax.random.split(key, rgb.shape[0])
    return jax.vmap(one)(keys, rgb, mask, kp, centre, radius)
