"""A PVNet-style network in Flax: residual encoder, skip decoder, mask logits and vector fields.

PVNet (Peng et al. 2019) regresses, per pixel, an object-mask logit and for each of the ``K``
keypoints a unit vector pointing from the pixel at the keypoint; RANSAC voting
(:mod:`keypoint_net.voting`) turns those into keypoints. The structure here is PVNet's, slimmed
for the device budget and CPU inference: a residual encoder down to stride 16 (the last stage
dilated for a wide receptive field), a decoder that upsamples by 2 four times, concatenating the
encoder features of the same stride (skip connections) back to the input resolution, and a 1x1
head with ``1 + 2K`` channels. GroupNorm (no batch statistics), so ``apply`` is one pure function
``(params, image) -> outputs``.

Images are (H, W, 3) or (B, H, W, 3), uint8 (0-255) or float32 in [0, 1], with H and W multiples
of 16. The network is fully convolutional: any such size works with the same parameters.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _checks

__all__ = ["ModelConfig", "Outputs", "KeypointNet", "init", "apply", "check_image"]

STRIDE = 16
DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Static network settings.

    Attributes:
      n_keypoints: ``K``, keypoints per part (9: 8 FPS points and the bounding-box centre).
      widths: channels at strides 1, 2, 4, 8, 16.
      context: dilations of the residual blocks after the stride-16 down-sampling block; each
        widens the receptive field (a pixel must see far enough to point at its keypoints).
        ``(2,)`` is the first shipped network's; ``(2, 4)`` reaches about 500 px.
      dtype: compute dtype (``"float32"`` or ``"bfloat16"``); parameters stay float32.
    """

    n_keypoints: int = 9
    widths: tuple[int, ...] = (16, 32, 48, 96, 192)
    context: tuple[int, ...] = (2, 4)
    dtype: str = "float32"

    def __post_init__(self):
        _checks.integer(self.n_keypoints, "n_keypoints", 1)
        if not isinstance(self.widths, tuple) or len(self.widths) != 5:
            raise ValueError(
                f"widths must be a tuple of 5 channel counts (strides 1-16), got {self.widths!r}"
            )
        for i, c in enumerate(self.widths):
            _checks.integer(c, f"widths[{i}]", 1)
        if not isinstance(self.context, tuple):
            raise ValueError(f"context must be a tuple of dilations, got {self.context!r}")
        for i, d in enumerate(self.context):
            _checks.integer(d, f"context[{i}]", 1)
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {DTYPES}, got {self.dtype!r}")


DEFAULT = ModelConfig()


class Outputs(NamedTuple):
    """Network outputs.

    Attributes:
      seg: (B, H, W) mask logits (object if > 0).
      vectors: (B, H, W, K, 2) vector fields ``(du, dv)``, not normalised.
    """

    seg: jax.Array
    vectors: jax.Array


def _norm(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(num_groups=min(8, c))


class _Res(nn.Module):
    c: int
    stride: int = 1
    dilation: int = 1
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        conv = lambda c, k, s=1, d=1: nn.Conv(  # noqa: E731
            c, (k, k), (s, s), padding="SAME", kernel_dilation=(d, d), dtype=self.dtype
        )
        y = nn.relu(_norm(self.c)(conv(self.c, 3, self.stride, self.dilation)(x)))
        y = _norm(self.c)(conv(self.c, 3, 1, self.dilation)(y))
        if self.stride != 1 or x.shape[-1] != self.c:
            x = _norm(self.c)(conv(self.c, 1, self.stride)(x))
        return nn.relu(x + y)


class KeypointNet(nn.Module):
    """The network; ``KeypointNet(cfg).apply({"params": p}, x)`` with x (B, H, W, 3) float."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x) -> Outputs:
        w, dt = self.cfg.widths, self.cfg.dtype
        x = ((x - 0.5) / 0.25).astype(dt)
        f0 = nn.relu(_norm(w[0])(nn.Conv(w[0], (3, 3), dtype=dt)(x)))  # stride 1
        f1 = _Res(w[1], 2, dtype=dt)(f0)  # 2
        f2 = _Res(w[2], dtype=dt)(_Res(w[2], 2, dtype=dt)(f1))  # 4
        f3 = _Res(w[3], dtype=dt)(_Res(w[3], 2, dtype=dt)(f2))  # 8
        # Context blocks are constructed before the down-sampling block they follow, so that
        # Flax's automatic names (``_Res_5`` ...) match the first network's for ``(2,)``.
        ctx = [_Res(w[4], dilation=d, dtype=dt) for d in self.cfg.context]
        f4 = _Res(w[4], 2, dtype=dt)(f3)  # 16
        for block in ctx:
            f4 = block(f4)
        y = f4
        for skip in (f3, f2, f1, f0):
            b, h, ww, _ = skip.shape
            y = jax.image.resize(y, (b, h, ww, y.shape[-1]), "bilinear").astype(dt)
            y = jnp.concatenate([y, skip], axis=-1)
            c = skip.shape[-1]
            y = nn.relu(_norm(c)(nn.Conv(c, (3, 3), dtype=dt)(y)))
        k = self.cfg.n_keypoints
        out = nn.Conv(1 + 2 * k, (1, 1), dtype=jnp.float32)(y.astype(jnp.float32))
        b, h, ww, _ = out.shape
        return Outputs(out[..., 0], out[..., 1:].reshape(b, h, ww, k, 2))


def check_image(image, what: str = "image") -> tuple[np.dtype, tuple[int, ...]]:
    """Validate an image batch's shape and dtype outside jit; raise a ``ValueError`` naming it.

    Accepts (H, W, 3) or (B, H, W, 3), uint8 or floating, H and W positive multiples of 16.
    """
    shape = tuple(getattr(image, "shape", ()))
    dtype = getattr(image, "dtype", None)
    if len(shape) not in (3, 4) or shape[-1] != 3:
        raise ValueError(f"{what} must have shape (H, W, 3) or (B, H, W, 3) (RGB), got {shape}")
    h, w = shape[-3], shape[-2]
    if h < STRIDE or w < STRIDE or h % STRIDE or w % STRIDE:
        raise ValueError(f"{what} height and width must be multiples of {STRIDE}, got {h}x{w}")
    if dtype is None or not (dtype == np.uint8 or jnp.issubdtype(dtype, jnp.floating)):
        raise ValueError(f"{what} must be uint8 (0-255) or float (0-1), got dtype {dtype}")
    return dtype, shape


def _to_float(image) -> jax.Array:
    image = jnp.asarray(image)
    if image.dtype == jnp.uint8:
        return image.astype(jnp.float32) / 255.0
    return image.astype(jnp.float32)


def init(key: jax.Array, cfg: ModelConfig = ModelConfig(), size: tuple[int, int] = (64, 64)):
    """Random parameters (a pytree) for ``cfg``; ``size`` is any valid (H, W)."""
    x = jnp.zeros((1, *size, 3), jnp.float32)
    return jax.jit(KeypointNet(cfg).init)(key, x)["params"]  # jitted: eager init is slow


def apply(params, image, cfg: ModelConfig = ModelConfig()) -> Outputs:
    """Network outputs for ``image`` (H, W, 3) or (B, H, W, 3), uint8 or float in [0, 1].

    Pure and jittable (``cfg`` static). An unbatched image gives unbatched outputs: ``seg``
    (H, W), ``vectors`` (H, W, K, 2).

    Raises:
      ValueError: wrong image shape or dtype (checked on the static shape, also under jit).
    """
    check_image(image)
    x = _to_float(image)
    batched = x.ndim == 4
    out = KeypointNet(cfg).apply({"params": params}, x if batched else x[None])
    if batched:
        return out
    return Outputs(out.seg[0], out.vectors[0])


def n_params(params) -> int:
    """Number of scalars in ``params``."""
    return int(sum(np.prod(p.shape) for p in jax.tree_util.tree_leaves(params)))
