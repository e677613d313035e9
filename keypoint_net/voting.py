"""RANSAC voting with fixed shapes: keypoints, their 2x2 covariances and a detection flag.

PVNet's voting (Peng et al. 2019, the fast mode of its CUDA implementation), jittable:

1. Foreground: pixels with mask logit > ``seg_threshold``. A fixed subsample of ``n_pixels`` of
   them is drawn without replacement (uniform random scores, ``top_k``); with fewer foreground
   pixels the subsample holds them all and the rest are flagged invalid.
2. Per keypoint, ``n_hypotheses`` hypotheses, each the intersection of the lines through two
   random foreground pixels along their predicted unit vectors (pairs of near-parallel lines
   are discarded).
3. A pixel votes for a hypothesis when the cosine between its predicted vector and the direction
   to the hypothesis exceeds ``cos_threshold`` (0.99).
4. The best hypothesis's inliers are refitted by least squares: the point nearest, in the sum of
   squared distances, to all their lines.
5. Uncertainty (PVNet's): the mean and covariance of the hypotheses weighted by their inlier
   counts. Only hypotheses with at least ``min_vote_ratio`` of the best count enter, so a handful
   of far-off intersections of nearly parallel lines cannot dominate. The returned covariance is
   ``cov_scale * cov + min_var * I`` (px^2); ``cov_scale`` is the per-object calibration
   (:mod:`keypoint_net.calibrate`) and ``min_var`` a floor so that a perfect field still gives an
   SPD matrix.

Fewer than ``min_pixels`` foreground pixels: ``detected`` is False, ``uv`` is zero and ``cov``
``1e6 I``: never NaN. :func:`vote` handles one image and vmaps over keypoints; :func:`vote_batch`
vmaps over images; :func:`detect` runs network and voting.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _checks, xla_options
from keypoint_net import model as _model

__all__ = ["VotingConfig", "Keypoints", "vote", "vote_batch", "detect"]

_BIG_VAR = 1e6


@dataclasses.dataclass(frozen=True)
class VotingConfig:
    """Static voting settings (see the module docstring)."""

    n_pixels: int = 512
    n_hypotheses: int = 128
    cos_threshold: float = 0.99
    min_pixels: int = 30
    seg_threshold: float = 0.0
    min_vote_ratio: float = 0.5
    min_var: float = 0.25

    def __post_init__(self):
        _checks.integer(self.n_pixels, "n_pixels", 2)  # a hypothesis needs two pixels
        _checks.integer(self.n_hypotheses, "n_hypotheses", 1)
        _checks.real(self.cos_threshold, "cos_threshold", -1.0, 1.0, lo_open=True, hi_open=True)
        _checks.integer(self.min_pixels, "min_pixels", 0)
        _checks.real(self.seg_threshold, "seg_threshold")
        _checks.real(self.min_vote_ratio, "min_vote_ratio", 0.0, 1.0)
        # The covariance floor keeps every reported covariance positive definite.
        _checks.real(self.min_var, "min_var", 0.0, lo_open=True)


DEFAULT = VotingConfig()


class Keypoints(NamedTuple):
    """Voting result for one image (leading batch axes with :func:`vote_batch`).

    Attributes:
      uv: (K, 2) keypoints, pixels (zero where not ``ok``).
      cov: (K, 2, 2) covariances, px^2 (``1e6 I`` where not ``ok``).
      ok: (K,) bool, a usable keypoint (detected, at least 3 inliers, finite).
      detected: () bool, the mask has at least ``min_pixels`` pixels.
      n_foreground: () int32, mask pixels.
      inlier_ratio: (K,) fraction of the subsampled pixels voting for the best hypothesis.
    """

    uv: jax.Array
    cov: jax.Array
    ok: jax.Array
    detected: jax.Array
    n_foreground: jax.Array
    inlier_ratio: jax.Array


def _inv2_solve(A, b):
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    safe = jnp.where(jnp.abs(det) > 1e-9, det, 1.0)
    x = jnp.stack([A[1, 1] * b[0] - A[0, 1] * b[1], A[0, 0] * b[1] - A[1, 0] * b[0]]) / safe
    return x, jnp.abs(det) > 1e-9


@xla_options.full_precision  # the refit's products: a GPU's default (TF32) is too coarse
def _vote_one(key, p, d, valid, n_valid, cfg: VotingConfig):
    """One keypoint: p (P, 2) pixels, d (P, 2) unit vectors, valid (P,) -> uv, cov, ok, ratio."""
    P, Hn = p.shape[0], cfg.n_hypotheses
    ka, kb = jax.random.split(key)
    nv = jnp.maximum(n_valid, 1).astype(jnp.float32)
    ia = jnp.clip(jnp.floor(jax.random.uniform(ka, (Hn,)) * nv).astype(jnp.int32), 0, P - 1)
    ib = jnp.clip(jnp.floor(jax.random.uniform(kb, (Hn,)) * nv).astype(jnp.int32), 0, P - 1)
    p1, d1, p2, d2 = p[ia], d[ia], p[ib], d[ib]
    det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    r = p2 - p1
    hyp_ok = (jnp.abs(det) > 1e-3) & (ia != ib)
    t1 = (r[:, 0] * d2[:, 1] - r[:, 1] * d2[:, 0]) / jnp.where(hyp_ok, det, 1.0)
    h = p1 + t1[:, None] * d1  # (Hn, 2)
    h = jnp.where(hyp_ok[:, None], h, 0.0)

    def inliers(x):  # x (2,) -> (P,) bool
        v = x[None, :] - p
        n = jnp.sqrt(jnp.sum(v * v, -1))
        cos = jnp.sum(v * d, -1) / jnp.maximum(n, 1e-6)
        return valid & ((cos > cfg.cos_threshold) | (n < 1e-3))

    votes = jax.vmap(inliers)(h)  # (Hn, P)
    count = jnp.where(hyp_ok, jnp.sum(votes, -1), 0)
    best = jnp.argmax(count)
    w_in = votes[best].astype(jnp.float32)
    # Least-squares point nearest the inliers' lines: sum (I - d d^T) (x - p) = 0.
    proj = jnp.eye(2)[None] - d[:, :, None] * d[:, None, :]  # (P, 2, 2)
    A = jnp.einsum("p,pij->ij", w_in, proj)
    b = jnp.einsum("p,pij,pj->i", w_in, proj, p)
    x_ls, solvable = _inv2_solve(A, b)
    uv = jnp.where(solvable & (count[best] >= 2), x_ls, h[best])
    # Inlier-weighted hypothesis spread (PVNet's uncertainty).
    keep = hyp_ok & (count >= cfg.min_vote_ratio * count[best])
    w = jnp.where(keep, count, 0).astype(jnp.float32)
    sw = jnp.maximum(jnp.sum(w), 1e-6)
    mean = jnp.sum(w[:, None] * h, 0) / sw
    e = h - mean
    cov = jnp.einsum("h,hi,hj->ij", w, e, e) / sw
    ratio = count[best] / nv
    finite = jnp.all(jnp.isfinite(uv)) & jnp.all(jnp.isfinite(cov))
    ok = (count[best] >= 3) & finite
    return uv, cov, ok, ratio


def _check_cov_scale(cov_scale, K: int) -> None:
    if jnp.shape(cov_scale) not in ((), (K,)):
        raise ValueError(
            f"cov_scale must be a scalar or ({K},) (one per keypoint), got shape "
            f"{jnp.shape(cov_scale)}"
        )
    if isinstance(cov_scale, jax.core.Tracer):
        return  # traced: its values are not known here
    c = np.asarray(cov_scale, np.float64)
    if not np.all(np.isfinite(c) & (c > 0)):
        raise ValueError(f"cov_scale must be finite and > 0, got {cov_scale!r}")


def vote(
    key: jax.Array,
    seg,
    vectors,
    cfg: VotingConfig = VotingConfig(),
    cov_scale=1.0,
) -> Keypoints:
    """Keypoints of one image from its mask logits ``seg`` (H, W) and ``vectors`` (H, W, K, 2).

    ``cov_scale`` multiplies the raw covariances (scalar or (K,), > 0); ``cfg`` is static.
    Pixel ``(row i, col j)`` is at ``(u, v) = (j, i)``.

    Raises:
      ValueError: ``seg`` is not (H, W), ``vectors`` not (H, W, K, 2), or ``cov_scale`` neither
        a scalar nor (K,), or (where concrete) not finite and positive.
    """
    if jnp.ndim(seg) != 2:
        raise ValueError(f"seg must have shape (H, W), got {jnp.shape(seg)}")
    H, W = seg.shape
    K = vectors.shape[-2]
    if vectors.shape != (H, W, K, 2):
        raise ValueError(f"vectors must have shape ({H}, {W}, K, 2), got {vectors.shape}")
    _check_cov_scale(cov_scale, K)
    P = min(cfg.n_pixels, H * W)
    k_pix, k_hyp = jax.random.split(key)
    fg = (seg > cfg.seg_threshold).reshape(-1)
    n_fg = jnp.sum(fg).astype(jnp.int32)
    scores = jnp.where(fg, jax.random.uniform(k_pix, (H * W,)), -1.0)
    _, idx = jax.lax.top_k(scores, P)
    valid = fg[idx]
    n_valid = jnp.sum(valid)
    rows, cols = idx // W, idx % W
    p = jnp.stack([cols, rows], -1).astype(jnp.float32)
    d = vectors.reshape(H * W, K, 2)[idx].astype(jnp.float32)  # (P, K, 2)
    d = d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-6)
    keys = jax.random.split(k_hyp, K)
    uv, cov, ok, ratio = jax.vmap(lambda k, dk: _vote_one(k, p, dk, valid, n_valid, cfg))(
        keys, jnp.swapaxes(d, 0, 1)
    )
    detected = n_fg >= cfg.min_pixels
    ok = ok & detected
    scale = jnp.broadcast_to(jnp.asarray(cov_scale, jnp.float32), (K,))
    eye = jnp.eye(2, dtype=jnp.float32)
    cov = scale[:, None, None] * cov + cfg.min_var * eye
    uv = jnp.where(ok[:, None], uv, 0.0)
    cov = jnp.where(ok[:, None, None], cov, _BIG_VAR * eye)
    ratio = jnp.where(ok, ratio, 0.0)
    return Keypoints(uv, cov, ok, detected, n_fg, ratio)


def vote_batch(key, seg, vectors, cfg: VotingConfig = VotingConfig(), cov_scale=1.0):
    """:func:`vote` over a batch: ``seg`` (B, H, W), ``vectors`` (B, H, W, K, 2)."""
    keys = jax.random.split(key, seg.shape[0])
    return jax.vmap(lambda k, s, v: vote(k, s, v, cfg, cov_scale))(keys, seg, vectors)


def detect(
    params,
    image,
    key: jax.Array,
    model_cfg: _model.ModelConfig = _model.DEFAULT,
    cfg: VotingConfig = VotingConfig(),
    cov_scale=1.0,
) -> Keypoints:
    """Network and voting: :class:`Keypoints` of ``image`` (H, W, 3) or (B, H, W, 3).

    Pure and jittable with the configs static; an unbatched image gives unbatched keypoints.

    Raises:
      ValueError: wrong image shape or dtype (see :func:`keypoint_net.model.check_image`).
    """
    out = _model.apply(params, image, model_cfg)
    if out.seg.ndim == 2:
        return vote(key, out.seg, out.vectors, cfg, cov_scale)
    return vote_batch(key, out.seg, out.vectors, cfg, cov_scale)


def upscale(uv, cov, scale):
    """Keypoints ``uv`` (..., 2) px and covariances ``cov`` (..., 2, 2) px^2 of an image
    down-sampled ``scale`` times, in the pixels of the full image: ``u = s u_r + (s - 1) / 2``
    (pixel centres), ``cov * s^2``."""
    return scale * uv + 0.5 * (scale - 1.0), (scale * scale) * cov
