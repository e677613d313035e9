"""Keypoint measurements: the ``Measurement`` pytree and a synthetic detector.

A detector turns what the camera sees into N keypoints with 2x2 covariances, as PVNet's voting
does. The synthetic detector here stands in for the network in large batches: it projects the
true keypoints and corrupts them the way a voting network fails (Gaussian noise, gross outliers
reported with an over-confident covariance, dropouts), all as a pure function of a PRNG key.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxvs import camera, se3
from jaxvs._checks import as_float

__all__ = ["Measurement", "SyntheticNoise", "synthetic", "project_model"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Measurement:
    """N keypoints of one frame: ``z`` (N, 2) px, ``Q`` (N, 2, 2) px^2, ``mask`` (N,) bool.

    ``mask`` is False for keypoints the detector did not report; ``z`` and ``Q`` there are
    arbitrary finite values (consumers ignore them). ``frame_ok`` is False for a dropped frame
    (no keypoint at all).
    """

    z: jax.Array
    Q: jax.Array
    mask: jax.Array
    frame_ok: jax.Array

    @staticmethod
    def create(z, Q, mask=None):
        """Validated constructor: ``z`` (N, 2), ``Q`` (N, 2, 2), optional ``mask`` (N,)."""
        z = as_float(z, "z", ("N", 2))
        Q = as_float(Q, "Q", ("N", 2, 2)).astype(z.dtype)
        if Q.shape[0] != z.shape[0]:
            raise ValueError(f"z and Q must agree on N: got {z.shape[0]} and {Q.shape[0]}")
        n = z.shape[0]
        mask = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
        if mask.shape != (n,):
            raise ValueError(f"mask must have shape ({n},), got {tuple(mask.shape)}")
        return Measurement(z=z, Q=Q, mask=mask, frame_ok=jnp.any(mask))


@dataclasses.dataclass(frozen=True)
class SyntheticNoise:
    """Rates of the synthetic detector (defaults: a well-working detector, normal conditions).

    Attributes:
      sigma_px: standard deviation of the pixel noise, px (isotropic).
      p_outlier: probability that a keypoint is a gross outlier (uniform in the image) reported
        with the nominal covariance (over-confident, as a confused voting field is).
      p_dropout: probability that a keypoint is missing.
      p_frame_drop: probability that the whole frame is dropped.
      width, height: image size, px; keypoints projecting outside are not reported.
      min_depth: keypoints closer than this (m) are not reported.
    """

    sigma_px: float = 1.0
    p_outlier: float = 0.0
    p_dropout: float = 0.0
    p_frame_drop: float = 0.0
    width: int = 640
    height: int = 480
    min_depth: float = 0.02


def project_model(T_co, X_o, K):
    """True pixels (N, 2) and depths (N,) of model keypoints ``X_o`` (N, 3) at pose ``T_co``."""
    p_c = se3.transform(T_co[None], X_o)
    return camera.project(K, p_c), p_c[:, 2]


def synthetic(key, T_co, X_o, K, noise: SyntheticNoise = SyntheticNoise()) -> Measurement:
    """Synthetic keypoints of the true pose ``T_co`` (4, 4): projection + noise + failures."""
    dtype = X_o.dtype
    k_noise, k_out, k_pos, k_drop, k_frame = jax.random.split(key, 5)
    uv, depth = project_model(T_co, X_o, K)
    n = X_o.shape[0]
    z = uv + noise.sigma_px * jax.random.normal(k_noise, uv.shape, dtype)
    outlier = jax.random.uniform(k_out, (n,)) < noise.p_outlier
    size = jnp.array([noise.width, noise.height], dtype)
    z = jnp.where(outlier[:, None], jax.random.uniform(k_pos, (n, 2), dtype) * size, z)
    seen = (depth > noise.min_depth) & camera.in_image(
        jnp.where(depth[:, None] > 0, uv, -1.0), noise.width, noise.height
    )
    present = seen & (jax.random.uniform(k_drop, (n,)) >= noise.p_dropout)
    frame_ok = jax.random.uniform(k_frame, ()) >= noise.p_frame_drop
    mask = present & frame_ok
    z = jnp.where(mask[:, None], z, 0.0)
    Q = jnp.broadcast_to(jnp.eye(2, dtype=dtype) * noise.sigma_px**2, (n, 2, 2))
    return Measurement(z=z, Q=Q, mask=mask, frame_ok=frame_ok & jnp.any(mask))
