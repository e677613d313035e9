"""ViSP's moving edges at one pose: which edge points are used (visible, in the image, of
highest priority) and the search along each projected edge normal for the image edge."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs.estimation import ekf
from jaxvs.estimation.edges.config import RefineConfig
from jaxvs.sensing.edge_image import bilinear
from jaxvs.sensing.edge_model import EdgeModel


def _check_image(image, K):
    shape = tuple(image.shape)
    if image.dtype != jnp.uint8 or not (len(shape) == 2 or (len(shape) == 3 and shape[2] == 3)):
        raise ValueError(
            f"image must be (H, W) grey or (H, W, 3) RGB uint8, got {image.dtype} {shape}"
        )
    h, w = shape[:2]
    if not isinstance(K, jax.core.Tracer):
        Kn = np.asarray(K, np.float64)
        cx, cy = Kn[0, 2], Kn[1, 2]
        if not (0.25 * w <= cx <= 0.75 * w and 0.25 * h <= cy <= 0.75 * h):
            raise ValueError(
                f"image of {w} x {h} px does not match K's principal point ({cx:g}, {cy:g}): "
                "K must be the intrinsics of this image's size"
            )


def _visibility(t, C, em: EdgeModel, K, width, height, margin, n_active, contour_only=False):
    """The edge points used at a pose: ``(vis (A,), uv (A, 2), normal (A, 2), H (A, 2, 6))``
    for ``A = n_active`` points, ``vis`` False for the unused rows."""
    uv, p_c, H = ekf.measurement_jacobian(t, C, em.points, K)
    dtype = t.dtype
    to_cam = -p_c  # point -> camera, camera frame
    n_c = jnp.einsum("ij,mkj->mki", C, em.normals)  # (M, 2, 3)
    facing = jnp.einsum("mki,mi->mk", n_c, to_cam) > 0
    contour = facing[:, 0] != facing[:, 1]  # the occluding contour: one face turns away
    front = contour if contour_only else (em.crease & (facing[:, 0] | facing[:, 1])) | contour
    cam_o = -C.T @ t  # camera centre, object frame
    d = cam_o - em.centre
    d = d / jnp.maximum(jnp.linalg.norm(d), 1e-12)
    row = jnp.argmax(em.view_dirs @ d)
    unocc = em.unoccluded[row]
    # Projected tangent -> image normal.
    J = H[:, :, :3]  # d uv / d p_c
    tan_img = jnp.einsum("mij,mj->mi", J, em.tangents @ C.T)
    tn = jnp.linalg.norm(tan_img, axis=-1)
    nrm = jnp.stack([-tan_img[:, 1], tan_img[:, 0]], -1) / jnp.maximum(tn, 1e-12)[:, None]
    inside = (
        (uv[:, 0] >= margin)
        & (uv[:, 0] <= width - 1 - margin)
        & (uv[:, 1] >= margin)
        & (uv[:, 1] <= height - 1 - margin)
    )
    vis = (
        em.valid
        & front
        & unocc
        & (p_c[:, 2] > 1e-3)
        & inside
        & (tn > 1e-6)
        & jnp.all(jnp.isfinite(uv), -1)
    )
    if n_active < em.size:  # the n_active visible points of highest priority, then the others
        _, idx = jax.lax.top_k(jnp.where(vis, em.priority, em.priority - 2.0), n_active)
        vis, uv, nrm, H = vis[idx], uv[idx], nrm[idx], H[idx]
    uv = jnp.where(vis[:, None], uv, 0.0).astype(dtype)
    return vis, uv, nrm.astype(dtype), H


def _take(em: EdgeModel, idx) -> EdgeModel:
    """The edge points ``idx`` of a model (the same views and self-occlusion table)."""
    return dataclasses.replace(
        em,
        points=em.points[idx],
        tangents=em.tangents[idx],
        normals=em.normals[idx],
        crease=em.crease[idx],
        valid=em.valid[idx],
        unoccluded=em.unoccluded[:, idx],
        priority=em.priority[idx],
    )


def _active(t, C, em: EdgeModel, K, size, cfg: RefineConfig) -> EdgeModel:
    """The ``n_active`` edge points visible at a pose, as an edge model of that many points
    (the invisible rows marked not ``valid``, self-occlusion fixed at this pose's view): the
    finest level's iterations search these alone, as ViSP's tracker decides visibility once
    per image, and re-test facing and the image border at each iteration. (A crease stays
    visible while either face turns towards the camera, so small moves do not change the set;
    the contour-only coarse levels, whose set does change as a face turns edge-on, re-select
    at every iteration.)"""
    n = min(cfg.n_active, em.size)
    width, height = size
    vis, _, _, _ = _visibility(t, C, em, K, width, height, cfg.margin_px, em.size)
    _, idx = jax.lax.top_k(jnp.where(vis, em.priority, em.priority - 2.0), n)
    sub = _take(em, idx)
    return dataclasses.replace(
        sub, valid=vis[idx], view_dirs=em.view_dirs[:1], unoccluded=jnp.ones((1, n), bool)
    )


def _search(grad, uv, nrm, vis, level: int, cfg: RefineConfig):
    """Moving-edge search at one level: signed distance (M,) full-res px and ``found`` (M,)."""
    s = 0.5**level
    R = cfg.search_px
    k = jnp.arange(-R, R + 1, dtype=jnp.float32)
    uv_l = (uv.astype(jnp.float32) + 0.5) * s - 0.5
    n32 = nrm.astype(jnp.float32)
    pos = uv_l[:, None, :] + k[None, :, None] * n32[:, None, :]  # (A, 2R+1, 2)
    if cfg.mask_px:  # average along the edge, as vpMe's oriented masks do
        tau = jnp.stack([n32[:, 1], -n32[:, 0]], -1)  # (A, 2) the projected edge direction
        j = jnp.arange(-cfg.mask_px, cfg.mask_px + 1, dtype=jnp.float32)
        pos = pos[:, :, None, :] + j[None, None, :, None] * tau[:, None, None, :]
        g = bilinear(grad, pos).mean(axis=2)  # (A, 2R+1, 2C)
    else:
        g = bilinear(grad, pos)  # (A, 2R+1, 2C)
    c = g.shape[-1] // 2
    gu, gv = g[..., :c], g[..., c:]
    gn_c = gu * n32[:, None, 0:1] + gv * n32[:, None, 1:2]  # (A, 2R+1, C) along the normal
    aligned_c = gn_c * gn_c >= 0.5 * (gu * gu + gv * gv)  # within 45 degrees of the normal
    # Per sample the channel with the strongest aligned gradient.
    gn_abs = jnp.max(jnp.where(aligned_c, jnp.abs(gn_c), 0.0), axis=-1)
    gn = gn_abs
    aligned = gn_abs > 0
    strength = jnp.where(aligned, jnp.abs(gn), 0.0)
    if cfg.select == "strongest":
        best = jnp.argmax(strength * (1.0 - 0.25 * (k / R) ** 2), axis=-1)
    else:  # the nearest local maximum among the strong ones
        left = jnp.pad(strength[:, :-1], ((0, 0), (1, 0)))
        right = jnp.pad(strength[:, 1:], ((0, 0), (0, 1)))
        top = jnp.max(strength, axis=-1, keepdims=True)
        cand = (
            (strength >= left)
            & (strength >= right)
            & (strength >= jnp.maximum(cfg.min_contrast, cfg.relative_contrast * top))
        )
        best = jnp.argmin(jnp.where(cand, jnp.abs(k), jnp.inf) + 1e-3 * k, axis=-1)
    peak = jnp.take_along_axis(jnp.abs(gn), best[:, None], -1)[:, 0]
    a = jnp.take_along_axis(jnp.abs(gn), jnp.maximum(best - 1, 0)[:, None], -1)[:, 0]
    c = jnp.take_along_axis(jnp.abs(gn), jnp.minimum(best + 1, 2 * R)[:, None], -1)[:, 0]
    den = a - 2.0 * peak + c
    delta = jnp.where(den < -1e-6, 0.5 * (a - c) / jnp.where(den < -1e-6, den, -1.0), 0.0)
    delta = jnp.clip(delta, -0.5, 0.5)
    found = (
        vis
        & (jnp.take_along_axis(strength, best[:, None], -1)[:, 0] > 0)
        & (peak >= cfg.min_contrast)
        & (best > 0)
        & (best < 2 * R)
    )
    r = (best.astype(jnp.float32) - R + delta) / s
    return jnp.where(found, r, 0.0).astype(uv.dtype), found


def _residuals(pyr, t, C, em, K, level, cfg, size, contour=False):
    width, height = size
    contour_only = contour and level > 0
    vis, uv, nrm, H = _visibility(
        t, C, em, K, width, height, cfg.margin_px, min(cfg.n_active, em.size), contour_only
    )
    e, found = _search(pyr[level], uv, nrm, vis, level, cfg)
    return vis, e, found, nrm, H
