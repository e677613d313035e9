"""Model-based edge refinement of a pose: ViSP's moving edges, in JAX, for any CAD part.

A textureless part has sharp edges whose 3D position is known exactly. Given a predicted pose
``T_co`` (an EKF's prior, or PnP on a network's keypoints), :func:`refine` projects the part's
edge points, searches along each projected edge normal for the image edge (ViSP's moving edges,
``vpMe``), and solves the pose by robust iteratively reweighted Gauss-Newton on SE(3), coarse to
fine over an image pyramid, from one or several starts.

The edge model (:func:`model`, :mod:`jaxvs.edge_model`; host side, once per part) samples
points along

- **crease edges**: mesh edges whose dihedral angle (between the two faces' normals) exceeds
  ``crease_deg``; visible when at least one of the two faces turns towards the camera;
- **silhouette candidates**: smoother edges (a tessellated cylinder's facets), visible only where
  one face turns towards the camera and the other away (the occluding contour),

with their tangents and both face normals. Self-occlusion (a concave part hiding its own edges)
is precomputed by ray casting from ``n_views`` directions around the part at ``ref_distance``;
at run time the table row of the nearest direction applies.

Refinement, per pyramid level ``l`` (image scale ``2^-l``, coarsest first), ``iterations``
times:

1. project the visible edge points ``x_i`` and the unit normal ``n_i`` of each projected edge;
2. sample the image gradient (per colour channel, averaged along the edge) along ``x_i + k
   n_i``, ``k = -R..R`` level pixels (``R = search_px``), and keep the nearest strong local
   maximum whose direction is within 45 degrees of ``n_i`` (a sub-pixel peak by a parabola
   through the neighbours): the signed distance ``e_i`` from ``x_i`` to the edge, in
   full-resolution pixels. The coarser levels use only the occluding contour, or every
   visible edge (:attr:`RefineConfig.coarse`);
3. one Gauss-Newton step on ``sum_i w_i (e_i - n_i^T H_i dx)^2`` (``H_i = dx_i/d[dt, dphi]``,
   :func:`jaxvs.ekf.measurement_jacobian`) with Tukey or Cauchy weights ``w_i`` at a scale from
   the residuals' median absolute deviation, injected as the filter's error state:
   ``t + dt``, ``exp(dphi^) C``.

A search range of ``R`` level pixels is ``R 2^l`` full-resolution pixels: three levels and
``R = 6`` reach 24 px. Each start (given, or ``jitter`` ones about ``T_co``) is refined along
several paths: coarse to fine on the contour alone (the wider basin), coarse to fine on every
edge (the more precise from a near start), at the finest level alone (a start already in
its basin keeps it) and, with ``wide_path`` (:data:`WIDE`), on the contour from one more,
coarser level (the widest basin); the pose with the lowest final robust residual wins. The
finest-level path runs first: where it is trusted and has hardly moved its start (a tracked
pose), the coarse paths are skipped (:attr:`RefineConfig.early_accept_px`), and with them the coarser
levels' gradients.

``info.cov`` is ``s^2 (sum_i w_i a_i^T a_i)^-1 n_used / n_ind`` (``a_i = n_i^T H_i``, ``s^2`` the
weighted residual variance): neighbouring edge points share their errors (blur, the model's
tessellation, shading), so the points are counted as ``n_ind`` independent ones
(:attr:`RefineConfig.independent_points`, calibrated on held-out renders, BENCHMARKS.md).
:func:`keypoints` turns the refined pose into keypoints and covariances for the EKF.

Images are ``(H, W)`` grey or ``(H, W, 3)`` RGB ``uint8``; pixel ``(u, v)`` is the centre of
column ``u``, row ``v`` (OpenCV's convention, :mod:`jaxvs.camera`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs._checks import as_float, choice, finite_positive, int_at_least
from jaxvs.estimation import ekf
from jaxvs.lie import se3, so3
from jaxvs.sensing.edge_image import bilinear, channel_pyramid, gradient_levels, prepare
from jaxvs.sensing.edge_model import EdgeModel, model

model = xb.full_precision(model)  # re-exported, at full precision like the module's own
prepare = xb.full_precision(prepare)

__all__ = [
    "EdgeModel",
    "RefineConfig",
    "RefineInfo",
    "SINGLE_PATH",
    "TRACKING",
    "WIDE",
    "PATHS",
    "model",
    "refine",
    "keypoints",
    "prepare",
    "KERNELS",
]

SELECT = ("nearest", "strongest")
"""How the moving-edge search picks among the edges on a search line (:class:`RefineConfig`)."""
COARSE = ("contour", "all", "both")
"""Which edge points the coarser pyramid levels use (:class:`RefineConfig`)."""
KERNELS = ("tukey", "cauchy")
"""The robust kernels of :class:`RefineConfig`."""

_TUKEY_C = 4.685  # 95 % efficiency at the Gaussian
_CAUCHY_C = 2.385
_MAD = 1.4826  # median absolute deviation -> standard deviation at the Gaussian
_COARSE_SHARE = 2  # the coarse levels search the model's highest-priority 1 / _COARSE_SHARE


# --------------------------------------------------------------------------------------------
# Configuration and result


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Static settings of :func:`refine` (hashable; validated when made).

    The defaults are what measured best on held-out domain-randomised renders of the five
    built-in parts (``benchmarks/bench_edges.py``, BENCHMARKS.md); a user's part starts from them.

    Attributes:
      levels: image pyramid levels (1: full resolution only).
      search_px: ``R``, the search half-range along each edge normal, in pixels of each level.
      iterations: search + Gauss-Newton iterations per level, coarsest first (one entry per
        level, or one int for all).
      kernel: ``"tukey"`` or ``"cauchy"`` weights.
      min_scale_px, max_scale_px: bounds of the robust scale (from the residuals' median
        absolute deviation), full-resolution px at level 0, ``2^l`` times that at level ``l``.
      min_contrast: smallest gradient along the normal taken for an edge, grey levels per pixel.
      relative_contrast: of the local maxima on a search line, only those at least this share
        of the line's strongest count as edges.
      select: ``"nearest"`` (the nearest such edge, as an ICP match; the default) or
        ``"strongest"`` (the strongest, mildly preferring the near ones).
      blur: standard deviation of the Gaussian applied at every level before the gradient, px.
      colour: search the gradient of each of R, G and B (the strongest per sample) rather than
        of the grey level: a part can differ from its background in hue alone.
      mask_px: the gradient is averaged over ``2 mask_px + 1`` samples along the projected
        edge (ViSP's oriented masks do the same), which damps noise and texture.
      coarse: ``"contour"``: the coarser levels use only the occluding contour (edges where
        one face turns away), which blurs less into its neighbours than inner creases do (the
        wider basin); ``"all"``: every visible edge at every level (the more precise from a
        near start); ``"both"``: each start refined both ways, the lower final score wins.
      fine_path: each start is also refined at the finest level alone (a start already in
        that level's basin keeps it where the coarse levels' merged edges would move it out),
        the lowest final score winning among all paths.
      wide_path: each start is also refined coarse to fine on the contour from one more,
        coarser level (``levels + 1``, its iterations those of the coarsest level): a wider
        basin, the lowest final score winning among all paths.
      early_accept_px: with ``fine_path``, the finest level alone is tried first; where it
        ends ``ok`` having moved its best start by at most this (the part's rim, px), the
        coarse paths are skipped: a start already at that level's minimum (a tracked pose)
        keeps it. Outside ``vmap`` the skipped work is not done (a CPU caller's gain); under
        ``vmap`` both branches run. 0 disables it.
      n_active: edge points searched per iteration (the visible ones of highest priority).
      margin_px: edge points closer than this to the border are not used, px.
      jitter: extra starts about ``T_co`` (0-12; :func:`refine`), each ``jitter_px`` away.
      min_points: fewest edge points with an accepted edge for ``ok``.
      max_rms_px: largest weighted RMS residual for ``ok``, px. Converged fits on sharp
        renders end at 0.2-0.5 px and wrong local minima at 0.4-0.8 px; a blurrier or noisier
        camera needs a larger bound (and ``min_scale_px``, ``max_scale_px`` to match).
      max_score: largest final score (the share of the visible points left unexplained, a
        Tukey-weighted count) for ``ok``: an occluder hides a share of the part's edges, so
        this bound is loose and ``max_rms_px`` tells the right pose from a wrong one.
      independent_points: the edge points' errors are correlated along each edge (blur, the
        mesh's tessellation, shading), so the covariance is computed as if they carried the
        information of this many independent points (calibrated on held-out renders).
      cov_scale: a further factor on the covariance.
    """

    levels: int = 3
    search_px: int = 6
    iterations: tuple[int, ...] | int = (4, 4, 8)
    kernel: str = "tukey"
    min_scale_px: float = 0.5
    max_scale_px: float = 0.6
    min_contrast: float = 4.0
    blur: float = 0.5
    min_points: int = 20
    max_rms_px: float = 0.6
    cov_scale: float = 1.0
    independent_points: float = 15.0
    margin_px: float = 4.0
    select: str = "nearest"
    relative_contrast: float = 0.3
    n_active: int = 512
    colour: bool = True
    mask_px: int = 1
    coarse: str = "both"
    jitter: int = 0
    jitter_px: float = 6.0
    max_score: float = 0.55
    fine_path: bool = True
    wide_path: bool = False
    early_accept_px: float = 0.5

    def __post_init__(self):
        int_at_least(self.levels, "levels", 1)
        int_at_least(self.search_px, "search_px", 1)
        its = self.iterations
        its = (its,) * self.levels if isinstance(its, int | np.integer) else tuple(its)
        if len(its) != self.levels:
            raise ValueError(
                f"iterations must be one int or one per level ({self.levels}), got "
                f"{self.iterations!r}"
            )
        for i in its:
            int_at_least(i, "iterations", 0)
        object.__setattr__(self, "iterations", tuple(int(i) for i in its))
        choice(self.kernel, "kernel", KERNELS)
        choice(self.select, "select", SELECT)
        choice(self.coarse, "coarse", COARSE)
        int_at_least(self.jitter, "jitter", 0)
        if self.jitter > 12:
            raise ValueError(
                f"jitter must be at most 12 (the +-axes of a twist), got {self.jitter}"
            )
        finite_positive(self.jitter_px, "jitter_px")
        finite_positive(self.max_score, "max_score")
        if not (math.isfinite(self.early_accept_px) and self.early_accept_px >= 0):
            raise ValueError(
                f"early_accept_px must be a finite number >= 0, got {self.early_accept_px!r}"
            )
        for name in ("min_scale_px", "min_contrast", "max_rms_px", "cov_scale",
                     "independent_points"):  # fmt: skip
            finite_positive(getattr(self, name), name)
        int_at_least(self.min_points, "min_points", 7)
        int_at_least(self.n_active, "n_active", self.min_points)
        int_at_least(self.mask_px, "mask_px", 0)
        if not (math.isfinite(self.blur) and self.blur >= 0):
            raise ValueError(f"blur must be a finite number >= 0, got {self.blur!r}")
        for name in ("colour", "fine_path", "wide_path"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not (math.isfinite(self.margin_px) and self.margin_px >= 0):
            raise ValueError(f"margin_px must be a finite number >= 0, got {self.margin_px!r}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RefineInfo:
    """What :func:`refine` found (a pytree).

    Attributes:
      ok: the refined pose is trusted: enough edge points found their edge, the fit is well
        posed and its weighted RMS residual is below ``max_rms_px``, the part is in front.
      cov: (6, 6) pose covariance over ``[dt, dphi]`` (identity when not ``ok``).
      rms_px: weighted RMS of the final point-to-edge distances, px (inf when none).
      n_used: edge points with an accepted edge and a robust weight >= 1/2 at the end.
      n_visible: edge points visible at the refined pose.
      score: the final robust residual (lower is better) that chose among the starts.
      start: index of the start that won (0: the ``T_co`` argument, then the jittered ones,
        then ``starts``).
    """

    ok: jax.Array
    cov: jax.Array
    rms_px: jax.Array
    n_used: jax.Array
    n_visible: jax.Array
    score: jax.Array
    start: jax.Array


SINGLE_PATH = RefineConfig(coarse="contour", fine_path=False, iterations=(4, 4, 5))
"""One path per start (coarse to fine on the contour): from a start a few pixels off, two to
three times faster than the defaults on a CPU, and converges less often (BENCHMARKS.md, "Edge
refinement"); from a tracked pose the defaults often need their finest-level path alone."""

TRACKING = RefineConfig(early_accept_px=6.0)
"""The defaults, with the finest-level path accepted where it ends trusted within 6 px (the
part's rim) of its start: from a tracking filter's prior (1-3 px off) mostly the finest level
alone runs, about three times faster on a CPU than the defaults, which accept it only within
0.5 px; the three paths still decide from starts farther off. Measured to converge slightly
less often than the defaults (BENCHMARKS.md, "Edge refinement")."""

WIDE = RefineConfig(wide_path=True)
"""The defaults with a fourth path per start, coarse to fine on the contour from one more,
coarser pyramid level (a reach of 48 px at ``search_px=6``), for starts without a filter's
prior (PnP on a network's keypoints): from starts 6-20 px off it converges markedly more often
than the defaults, and about as often from a prior 1-8 px off, for one more path's time
(BENCHMARKS.md, "Edge refinement")."""

PATHS = {"three": RefineConfig(), "one": SINGLE_PATH, "tracking": TRACKING, "wide": WIDE}
"""The settings by the name a command line gives them (``--refine-paths``): the defaults' three
paths per start, :data:`SINGLE_PATH`, :data:`TRACKING` and :data:`WIDE`."""


# --------------------------------------------------------------------------------------------
# Images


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


# --------------------------------------------------------------------------------------------
# Refinement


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


def _masked_median(x, mask):
    n = jnp.sum(mask)
    srt = jnp.sort(jnp.where(mask, x, jnp.inf))
    return jnp.where(n > 0, srt[jnp.maximum(n - 1, 0) // 2], 0.0)


def _weights(e, found, scale, kernel: str):
    u = e / scale
    if kernel == "tukey":
        c = _TUKEY_C
        w = jnp.where(jnp.abs(u) < c, (1.0 - (u / c) ** 2) ** 2, 0.0)
    else:
        c = _CAUCHY_C
        w = 1.0 / (1.0 + (u / c) ** 2)
    return jnp.where(found, w, 0.0)


def _normal_equations(e, found, nrm, H, w):
    a = jnp.einsum("mi,mij->mj", nrm, H)  # (M, 6)
    w = jnp.where(found, w, 0.0)
    A = jnp.einsum("m,mi,mj->ij", w, a, a)
    b = jnp.einsum("m,mi,m->i", w, a, e)
    return A, b


def _solve(A, b, lam=1e-3):
    """The damped Gauss-Newton step ``(A + lam diag(A))^-1 b``, at most 0.2 rad and 2 cm."""
    dtype = A.dtype
    d = jnp.diagonal(A)
    reg = A + jnp.diag(lam * d + 1e-9 * (jnp.max(d) + 1.0))
    low = xb.cholesky(reg)
    good = jnp.all(jnp.isfinite(low)) & jnp.all(jnp.diagonal(low) > 0)
    li = xb.tril_inverse(jnp.where(good, low, jnp.eye(6, dtype=dtype)))
    dx = li.T @ (li @ b)
    dx = jnp.where(good & jnp.all(jnp.isfinite(dx)), dx, 0.0)
    # At most 0.2 rad and 2 cm a step.
    dx = dx.at[3:].multiply(jnp.minimum(1.0, 0.2 / jnp.maximum(jnp.linalg.norm(dx[3:]), 1e-12)))
    return dx.at[:3].multiply(jnp.minimum(1.0, 0.02 / jnp.maximum(jnp.linalg.norm(dx[:3]), 1e-12)))


def _residuals(pyr, t, C, em, K, level, cfg, size, contour=False):
    width, height = size
    contour_only = contour and level > 0
    vis, uv, nrm, H = _visibility(
        t, C, em, K, width, height, cfg.margin_px, min(cfg.n_active, em.size), contour_only
    )
    e, found = _search(pyr[level], uv, nrm, vis, level, cfg)
    return vis, e, found, nrm, H


def _scale(e, found, level, cfg):
    floor = cfg.min_scale_px * 2.0**level
    ceil = cfg.max_scale_px * 2.0**level
    return jnp.clip(_MAD * _masked_median(jnp.abs(e), found), floor, ceil)


def _coarse_modes(cfg: RefineConfig) -> tuple[str, ...]:
    """The coarse-level modes each start is refined with (``cfg.coarse``)."""
    if cfg.levels == 1:
        return ("all",)
    return ("contour", "all") if cfg.coarse == "both" else (cfg.coarse,)


def _refine_from(pyr, t, C, em, coarse_em, K, cfg: RefineConfig, size, top=None, contour=False):
    """Coarse-to-fine refinement from one start: the final ``(t, C)``. The coarser levels
    search ``coarse_em`` (a uniform subset of the model), the finest the points of ``em``
    visible at its start (:func:`_active`). ``top``: the coarsest level used (default the
    pyramid's coarsest)."""
    top = cfg.levels - 1 if top is None else top
    for level in reversed(range(top + 1)):
        # The coarse levels re-select their points at every iteration: the contour moves as
        # a face turns edge-on (measured: selecting once per level loses a tube's outline).
        active = coarse_em if level else _active(t, C, em, K, size, cfg)

        def body(_, tc, level=level, active=active):
            t, C = tc
            vis, e, found, nrm, H = _residuals(pyr, t, C, active, K, level, cfg, size, contour)
            w = _weights(e, found, _scale(e, found, level, cfg), cfg.kernel)
            A, b = _normal_equations(e, found, nrm, H, w)
            dx = jnp.where(jnp.sum(found) >= 7, _solve(A, b), 0.0)
            return t + dx[:3], so3.exp(dx[3:]) @ C

        t, C = jax.lax.fori_loop(0, cfg.iterations[cfg.levels - 1 - level], body, (t, C))
    return t, C


def _assess(pyr, t, C, em, K, cfg: RefineConfig, size):
    """Score, covariance and diagnostics of a pose from a full-resolution search."""
    dtype = t.dtype
    vis, e, found, nrm, H = _residuals(pyr, t, C, em, K, 0, cfg, size)
    scale = _scale(e, found, 0, cfg)
    w = _weights(e, found, scale, cfg.kernel)
    A, _ = _normal_equations(e, found, nrm, H, w)
    sw = jnp.sum(w)
    rms = jnp.sqrt(jnp.sum(w * e * e) / jnp.maximum(sw, 1e-12))
    n_used = jnp.sum(found & (w >= 0.5))
    n_vis = jnp.sum(vis)
    # The score: a normalised Tukey cost at a fixed 3 px, 1 for a visible point without an
    # edge, averaged over the visible points.
    u = jnp.clip(e / 3.0, -1.0, 1.0)
    rho = jnp.where(found, 1.0 - (1.0 - u * u) ** 3, 1.0)
    score = jnp.where(
        n_vis >= cfg.min_points, jnp.sum(jnp.where(vis, rho, 0.0)) / jnp.maximum(n_vis, 1), 2.0
    )
    dof = jnp.maximum(sw - 6.0, 1.0)
    s2 = jnp.sum(w * e * e) / dof
    scaled = A / jnp.maximum(jnp.trace(A), 1e-30)  # the pivot test on a unit-trace matrix
    low = xb.cholesky(scaled + 1e-12 * jnp.eye(6, dtype=dtype))
    well = jnp.all(jnp.isfinite(low)) & (jnp.min(jnp.diagonal(low)) > 1e-4)
    li = xb.tril_inverse(jnp.where(well, low, jnp.eye(6, dtype=dtype)))
    # Correlated along the edges, the points carry the information of about
    # cfg.independent_points independent ones, not of n_used.
    n_eff = jnp.maximum(n_used, 1) / cfg.independent_points
    cov = (li.T @ li) / jnp.maximum(jnp.trace(A), 1e-30) * s2 * n_eff * cfg.cov_scale
    ok = (
        well
        & (n_used >= cfg.min_points)
        & (rms <= cfg.max_rms_px)
        & (score <= cfg.max_score)
        & jnp.all(jnp.isfinite(cov))
        & jnp.all(jnp.isfinite(t))
        & jnp.all(jnp.isfinite(C))
        & (t[2] > 0)
    )
    return ok, cov, rms, n_used, n_vis, score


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


def _moved_px(T_a, T_b, em: EdgeModel, K):
    """How far the part's rim moves between two poses, px: its centre's image displacement,
    the change of its image radius (a move in depth) and the turn's angle times that radius
    (at ``T_b``)."""
    C_a, t_a = se3.to_rt(T_a)
    C_b, t_b = se3.to_rt(T_b)
    c_a, c_b = C_a @ em.centre + t_a, C_b @ em.centre + t_b
    z = jnp.maximum(c_b[2], 1e-3)
    f = 0.5 * (K[0, 0] + K[1, 1])
    shift = f * jnp.linalg.norm(c_a[:2] / jnp.maximum(c_a[2], 1e-3) - c_b[:2] / z)
    grow = f * em.radius * jnp.abs(1.0 / jnp.maximum(c_a[2], 1e-3) - 1.0 / z)
    turn = jnp.linalg.norm(so3.log(C_b @ C_a.T)) * f * em.radius / z
    return shift + grow + turn


@xb.full_precision
def refine(image, T_co, edge_model: EdgeModel, K, cfg: RefineConfig = RefineConfig(), starts=None):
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
    all_T = T_co[None]
    if cfg.jitter:
        all_T = jnp.concatenate([all_T, _jittered(T_co, em, K, cfg)])
    if starts is not None:
        starts = as_float(starts, "starts", ("S", 4, 4)).astype(dtype)
        all_T = jnp.concatenate([all_T, starts])
    size = (image.shape[1], image.shape[0])
    # The finest level's gradient first; the coarser ones only where a coarse path runs.
    fine_pyr = gradient_levels(channel_pyramid(image, 1, cfg.colour), cfg.blur)

    n_levels = cfg.levels + 1 if cfg.wide_path else cfg.levels

    def full_pyr():
        if n_levels == 1:
            return fine_pyr
        coarse = channel_pyramid(image, n_levels, cfg.colour)[1:]
        return fine_pyr + gradient_levels(coarse, cfg.blur)

    # A start that is not a finite pose in front of the camera is not refined.
    C0, t0 = se3.to_rt(all_T)
    usable = jnp.all(jnp.isfinite(all_T), (-1, -2)) & (t0[:, 2] > 0)
    t0 = jnp.where(usable[:, None], t0, jnp.array([0.0, 0.0, 1.0], dtype))
    C0 = jnp.where(usable[:, None, None], C0, jnp.eye(3, dtype=dtype))

    # The coarse levels search among a uniform half of the model (its highest priorities):
    # they use at most n_active points of the contour, and the visibility test of every
    # point at every iteration is most of their cost.
    n_coarse = min(em.size, max(cfg.n_active, em.size // _COARSE_SHARE))
    coarse_em = _take(em, jax.lax.top_k(em.priority, n_coarse)[1]) if cfg.levels > 1 else em

    wide_cfg = (
        dataclasses.replace(cfg, levels=n_levels, iterations=cfg.iterations[:1] + cfg.iterations,
                            wide_path=False)
        if cfg.wide_path
        else None
    )  # fmt: skip

    def one(pyr, t, C, top=None, contour=False, wide=False):
        c = wide_cfg if wide else cfg
        t, C = _refine_from(pyr, t, C, em, coarse_em, K, c, size, top, contour)
        C = so3.exp(so3.log(C))  # re-orthonormalise
        return (t, C), _assess(pyr, t, C, em, K, cfg, size)

    n_starts = t0.shape[0]

    def each(pyr, top=None, contour=False, wide=False):
        if n_starts == 1:  # one start: no batch axis to carry through the loops
            return jax.tree.map(lambda x: x[None], one(pyr, t0[0], C0[0], top, contour, wide))
        return jax.vmap(lambda t, C: one(pyr, t, C, top, contour, wide))(t0, C0)

    def pick(paths):
        """The lowest final score among ``paths`` (each over every start)."""
        (ts, Cs), res = jax.tree.map(lambda *a: jnp.concatenate(a), *paths)
        use = jnp.concatenate([usable] * len(paths))
        oks, covs, rmss, nus, nvs, scores = res
        scores = jnp.where(use & jnp.isfinite(scores), scores, jnp.inf)
        best = jnp.argmin(scores)
        # A part without sharp edges (a ball, a smooth blob) is not trusted whatever its
        # outline says: the outline alone leaves turns of such a part unobserved.
        ok = oks[best] & use[best] & jnp.any(em.crease & em.valid)
        T_new = se3.from_rt(Cs[best], ts[best])
        return jnp.where(ok, T_new, T_co), RefineInfo(
            ok=ok,
            cov=jnp.where(ok, covs[best], jnp.eye(6, dtype=dtype)),
            rms_px=jnp.where(nus[best] > 0, rmss[best], jnp.inf),
            n_used=nus[best],
            n_visible=nvs[best],
            score=scores[best],
            start=best % n_starts,
        )

    def coarse_paths():
        pyr = full_pyr()
        paths = [each(pyr[: cfg.levels], contour=mode == "contour") for mode in _coarse_modes(cfg)]
        return paths + ([each(pyr, contour=True, wide=True)] if cfg.wide_path else [])

    if not (cfg.fine_path and cfg.levels > 1):
        return pick(coarse_paths())
    # Each start also refined at the finest level alone: a start already in the finest
    # level's basin keeps it, where the coarse levels' merged edges could move it out. It
    # runs first; a trusted result that hardly moved its start skips the coarse paths.
    fine = each(fine_pyr, top=0)
    if cfg.early_accept_px <= 0:
        return pick(coarse_paths() + [fine])
    fast = pick([fine])
    accept = fast[1].ok & (_moved_px(all_T[fast[1].start], fast[0], em, K) <= cfg.early_accept_px)
    return jax.lax.cond(accept, lambda: fast, lambda: pick(coarse_paths() + [fine]))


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
