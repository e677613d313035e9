"""The edge refinement's entry points: :func:`refine` (a pose refined on an image by the part's
edges, from one or several starts) and :func:`keypoints` (the refined pose's keypoints and
covariances, for the EKF)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs._checks import as_float
from jaxvs.estimation import ekf
from jaxvs.estimation.edges.config import RefineConfig
from jaxvs.estimation.edges.paths import _best, _prepare
from jaxvs.estimation.edges.search import _check_image
from jaxvs.lie import se3, so3
from jaxvs.sensing.edge_image import channel_pyramid, gradient_levels
from jaxvs.sensing.edge_model import EdgeModel


def _jittered(T_co, em: EdgeModel, K, cfg: RefineConfig):
    """``cfg.jitter`` starts (J, 4, 4) about ``T_co``: the part turned about its centre (camera
    axes x, y, z) and moved (x, y, z), each signed, by about ``jitter_px`` at the part's depth
    (out-of-plane turns first, the moves that edges recover worst)."""
    dtype = T_co.dtype
    C, t = se3.to_rt(T_co)
    centre = C @ em.centre + t
    z = jnp.maximum(centre[2], 1e-3)
    f = 0.5 * (K[0, 0] + K[1, 1])
    r = jnp.maximum(em.radius, 1e-4)
    ang = cfg.jitter_px * z / (f * r)  # rad: the part's rim moves jitter_px
    lat = cfg.jitter_px * z / f  # m, in the image plane
    dep = lat * z / r  # m, along the optical axis: the part's size changes by jitter_px
    eye = jnp.eye(3, dtype=dtype)
    order = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]  # (turn / move, axis)
    out = []
    for i in range(cfg.jitter):
        kind, axis = order[(i // 2) % 6]
        sign = 1.0 if i % 2 == 0 else -1.0
        if kind == 0:
            R = so3.exp(sign * ang * eye[axis])
            C_j, t_j = R @ C, R @ (t - centre) + centre
        else:
            step = jnp.where(axis == 2, dep, lat)
            C_j, t_j = C, t + sign * step * eye[axis]
        out.append(se3.from_rt(C_j, t_j))
    return jnp.stack(out)


def _all_starts(T_co, em: EdgeModel, K, cfg: RefineConfig, starts):
    """The starts (S, 4, 4): ``T_co``, then the ``cfg.jitter`` ones about it, then ``starts``."""
    dtype = T_co.dtype
    all_T = T_co[None]
    if cfg.jitter:
        all_T = jnp.concatenate([all_T, _jittered(T_co, em, K, cfg)])
    if starts is not None:
        starts = as_float(starts, "starts", ("S", 4, 4)).astype(dtype)
        all_T = jnp.concatenate([all_T, starts])
    return all_T


@xb.full_precision
def refine(
    image,
    T_co,
    edge_model: EdgeModel,
    K,
    cfg: RefineConfig = RefineConfig(),  # noqa: B008 (frozen, hashable)
    starts=None,
):
    """Refine a pose on an image by the part's edges; returns ``(T_co (4, 4), RefineInfo)``.

    Args:
      image: (H, W) grey or (H, W, 3) RGB, uint8.
      T_co: (4, 4) the predicted pose (the first start).
      edge_model: the part's :class:`EdgeModel` (:func:`model`).
      K: (3, 3) intrinsics of ``image``'s size.
      cfg: :class:`RefineConfig` (static).
      starts: optional (S, 4, 4) more starting poses (e.g. PnP on the network's keypoints and
        on subsets of them); each is refined and the lowest final ``score`` wins.

    Jittable and vmappable (over images and poses). When the refinement is not trusted
    (:attr:`RefineInfo.ok` False: no edges, a part without creases, too few edges found, a large
    residual, a pose behind the camera), the pose returned is ``T_co`` unchanged; never NaN.

    Raises:
      ValueError: ``image`` not (H, W) or (H, W, 3) uint8, or (for a concrete ``K``) its size
        does not match ``K``'s principal point; a pose or ``K`` of the wrong shape;
        ``cfg`` not a :class:`RefineConfig`.
    """
    if not isinstance(cfg, RefineConfig):
        raise ValueError(f"cfg must be a RefineConfig, got {type(cfg).__name__}")
    image = jnp.asarray(image)
    _check_image(image, K)
    T_co = as_float(T_co, "T_co", (4, 4))
    dtype = T_co.dtype
    K = as_float(K, "K", (3, 3)).astype(dtype)
    em = jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                      edge_model)  # fmt: skip
    all_T = _all_starts(T_co, em, K, cfg, starts)
    size = (image.shape[1], image.shape[0])
    # The finest level's gradient first; the coarser ones only where a coarse path runs.
    fine_pyr = gradient_levels(channel_pyramid(image, 1, cfg.colour), cfg.blur)
    return _best(_prepare(T_co, all_T, em, K, cfg, size), image, fine_pyr)


@xb.full_precision
def keypoints(T_co, cov, X_o, K, *, inflate=None, floor_px: float = 0.1):
    """Model keypoints projected at a refined pose, with covariances from the pose's.

    Args:
      T_co: (4, 4) the refined pose; ``cov`` (6, 6) its covariance over ``[dt, dphi]``
        (:attr:`RefineInfo.cov`).
      X_o: (N, 3) model keypoints, m; ``K`` (3, 3).
      inflate: factor on each keypoint's covariance (default ``N / 3``): the N keypoints share
        one pose error of rank 6, and a filter that takes them as independent would count the
        pose's information about ``N / 3`` times (the sum of N rank-2 projections in 6
        dimensions); inflated, the information it receives matches ``cov``.
      floor_px: a standard deviation added in quadrature to each axis, px.

    Returns ``(z (N, 2), Q (N, 2, 2))``: ``z_i = proj(C X_i + t)``, ``Q_i = inflate H_i cov
    H_i^T + floor_px^2 I``.
    """
    T_co = as_float(T_co, "T_co", (4, 4))
    dtype = T_co.dtype
    cov = as_float(cov, "cov", (6, 6)).astype(dtype)
    X_o = as_float(X_o, "X_o", ("N", 3)).astype(dtype)
    K = as_float(K, "K", (3, 3)).astype(dtype)
    C, t = se3.to_rt(T_co)
    uv, _, H = ekf.measurement_jacobian(t, C, X_o, K)
    f = X_o.shape[0] / 3.0 if inflate is None else inflate
    Q = f * jnp.einsum("nij,jk,nlk->nil", H, cov, H)
    Q = xb.symmetrize(Q) + floor_px**2 * jnp.eye(2, dtype=dtype)
    return uv, Q
