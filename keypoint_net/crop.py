"""Crop geometry for a second-stage keypoint network: a fixed-size zoom-in window on the part.

The second stage (as PVNet's, CosyPose's and GDR-Net's) sees a ``size`` x ``size`` crop of the
camera image around the part, scaled so that the part's image diameter ``2 r`` (``r`` =
``radius_px``) covers the share ``fill`` of the crop's side. The crop is a similarity of the
image plane, ``A = [L | t]`` (2, 3):

    [u, v] = L [u_c, v_c] + t,   L = s R(angle),   s = (2 r / fill) / size,   t = centre - L m,

with ``R(angle) = [[cos, -sin], [sin, cos]]`` (the crop's u axis points along ``(cos angle,
sin angle)`` in the image) and ``m = ((size - 1) / 2, (size - 1) / 2)`` the crop's centre pixel,
which lands on ``centre``. ``s`` is a crop pixel's side in image pixels. Pixel ``(u, v)`` is the
centre of column ``u``, row ``v`` in both images (OpenCV's convention), so the crop's area
``[-0.5, size - 0.5]^2`` covers the image square of side ``s size = 2 r / fill`` about ``centre``.

Windows come from a centre and radius (:func:`window`), a pose (:func:`from_pose`, ``r = 0.5 (fx +
fy) radius_o / z``) or detected keypoints (:func:`from_keypoints`); :func:`jitter` perturbs one.
:func:`sample` is bilinear at level ``l = clip(floor(log2 s), 0, levels - 1)`` of a pyramid of 2x2
box averages (level ``l``'s pixel ``u_l`` centred at ``2^l u_l + (2^l - 1) / 2`` of level 0): the
coarsest level with pixels no larger than a crop pixel, so a shrinking crop does not alias.
:func:`to_crop` and :func:`to_image` move keypoints, and covariances (``L cov L^T``), between them.

Everything is pure, jittable and vmappable (over crops, and images), with fixed shapes, in the
floating dtype of the inputs (float32 or float64; integers compute in float32). An unusable window
(a non-finite centre, radius or angle, a radius <= 0, a part behind the camera, fewer than three
keypoints) has ``ok`` False and a finite stand-in ``A`` (centre (0, 0), radius ``min_radius_px``,
angle 0): never NaN. A usable radius is clipped below at ``min_radius_px``.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxvs import _checks
from keypoint_net.model import STRIDE

__all__ = ["CropConfig", "Crop", "window", "from_pose", "from_keypoints", "jitter", "sample"]
__all__ += ["sample_mask", "to_crop", "to_image"]

_MIN_DEPTH = 1e-3  # m: a part centre nearer than this (or behind the camera) gives ok False


@dataclasses.dataclass(frozen=True)
class CropConfig:
    """Static crop settings (see the module docstring).

    Attributes:
      size: crop side, px; a multiple of 16 (the network's stride), >= 16.
      fill: share of the crop's side, in (0, 1], covered by the part's image diameter.
      levels: image pyramid levels (>= 1) for :func:`sample`; fewer are used on images too small
        for them (each level at least 2 x 2 pixels).
      min_radius_px: lower bound (> 0) of a window's image radius, px.
    """

    size: int = 128
    fill: float = 0.75
    levels: int = 3
    min_radius_px: float = 4.0

    def __post_init__(self):
        _checks.integer(self.size, "size", STRIDE)
        if self.size % STRIDE:
            raise ValueError(f"size must be a multiple of {STRIDE} (the stride), got {self.size}")
        _checks.real(self.fill, "fill", 0.0, 1.0, lo_open=True)
        _checks.integer(self.levels, "levels", 1)
        _checks.real(self.min_radius_px, "min_radius_px", 0.0, lo_open=True)


class Crop(NamedTuple):
    """A crop window (leading batch axes under vmap).

    Attributes:
      A: (2, 3) crop pixel -> image pixel: ``[u, v] = A[:, :2] @ [u_c, v_c] + A[:, 2]``.
      ok: () bool, a usable window (finite, radius > 0, in front of the camera where from a pose).
    """

    A: jax.Array
    ok: jax.Array


def _real(x, name: str, shape: tuple[int, ...]) -> jax.Array:
    """``x`` as a real (integer or floating, not bool) array of ``shape``, or a ValueError."""
    a = jnp.asarray(x)
    if a.dtype == bool or not jnp.issubdtype(a.dtype, jnp.number) or jnp.iscomplexobj(a):
        raise ValueError(f"{name} must be a real array, got dtype {a.dtype}")
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    return a


def _float(*arrays) -> jnp.dtype:
    """The floating dtype to compute in: the inputs' (integers promote to float32)."""
    return jnp.result_type(*arrays, jnp.float32)


def _check_crop(crop: Crop) -> Crop:
    A = jnp.asarray(crop.A)
    if A.shape != (2, 3) or not jnp.issubdtype(A.dtype, jnp.floating):
        raise ValueError(f"crop.A must be a (2, 3) float array, got {A.shape} {A.dtype}")
    return Crop(A, jnp.asarray(crop.ok))


def _rot(angle):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def _scale(A):
    """``s = sqrt(|det A[:, :2]|)``, a crop pixel's side in image pixels."""
    return jnp.sqrt(jnp.abs(A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]))


def _make(centre, radius, angle, valid, cfg: CropConfig) -> Crop:
    """The similarity of the module docstring; the stand-in window where not ``valid``."""
    valid = valid & jnp.all(jnp.isfinite(centre)) & jnp.isfinite(radius) & jnp.isfinite(angle)
    valid = valid & (radius > 0)
    dt = centre.dtype
    centre = jnp.where(valid, centre, jnp.zeros((2,), dt))
    radius = jnp.where(valid, jnp.maximum(radius, cfg.min_radius_px), cfg.min_radius_px)
    angle = jnp.where(valid, angle, 0.0)
    L = ((2.0 * radius / cfg.fill) / cfg.size) * _rot(angle)
    m = jnp.full((2,), 0.5 * (cfg.size - 1), dt)
    return Crop(jnp.concatenate([L, (centre - L @ m)[:, None]], axis=1).astype(dt), valid)


def window(centre, radius_px, cfg: CropConfig = CropConfig(), angle=0.0) -> Crop:
    """The window of image radius ``radius_px`` (), px, about ``centre`` (2,), px, its axes
    turned by ``angle`` (), rad, in the image.

    Raises:
      ValueError: ``centre`` is not (2,), or ``radius_px`` or ``angle`` not a real scalar.
    """
    c = _real(centre, "centre", (2,))
    r = _real(radius_px, "radius_px", ())
    a = _real(angle, "angle", ())
    dt = _float(c, r, a)
    return _make(c.astype(dt), r.astype(dt), a.astype(dt), jnp.bool_(True), cfg)


def from_pose(T_co, centre_o, radius_o, K, cfg: CropConfig = CropConfig()) -> Crop:
    """The window of a part at pose ``T_co`` (4, 4): the projection of its centre ``centre_o``
    (3,), object frame, m, and ``radius_px = 0.5 (fx + fy) radius_o / z`` for the sphere of
    radius ``radius_o`` (), m, about it, ``z`` the centre's depth. ``K`` (3, 3) as OpenCV's
    (a skew ``K[0, 1]`` enters as in :func:`jaxvs.camera.project`). ``ok`` is False where
    ``z <= 1e-3`` m or anything is non-finite.

    Raises:
      ValueError: a wrong shape or a non-real dtype (naming the argument).
    """
    T = _real(T_co, "T_co", (4, 4))
    X = _real(centre_o, "centre_o", (3,))
    r = _real(radius_o, "radius_o", ())
    Km = _real(K, "K", (3, 3))
    dt = _float(T, X, r, Km)
    T, X, r, Km = (x.astype(dt) for x in (T, X, r, Km))
    p = T[:3, :3] @ X + T[:3, 3]
    valid = (p[2] > _MIN_DEPTH) & jnp.all(jnp.isfinite(p)) & jnp.all(jnp.isfinite(Km))
    z = jnp.where(valid, p[2], 1.0)  # a safe depth: the stand-in window replaces the result
    x, y = p[0] / z, p[1] / z
    uv = jnp.stack([Km[0, 0] * x + Km[0, 1] * y + Km[0, 2], Km[1, 1] * y + Km[1, 2]])
    rad = 0.5 * (Km[0, 0] + Km[1, 1]) * r / z
    return _make(uv, rad, jnp.zeros((), dt), valid, cfg)


def _masked_median(x, m):
    """Median of ``x`` (N,) over ``m`` (N,) bool; 0 where ``m`` is all False."""
    n = jnp.sum(m)
    srt = jnp.sort(jnp.where(m, x, jnp.inf))
    lo, hi = srt[jnp.maximum(n - 1, 0) // 2], srt[n // 2]
    return jnp.where(n > 0, 0.5 * (lo + hi), 0.0).astype(x.dtype)


def from_keypoints(z, mask, cfg: CropConfig = CropConfig()) -> Crop:
    """The window of detected keypoints ``z`` (N, 2), px, ``mask`` (N,) bool (N >= 3), the last
    keypoint being the part's bounding-box centre.

    The centre is that last keypoint where detected, else the per-axis median of the detected
    ones. ``radius_px = 1.25 median_i |z_i - centre|`` over the other detected keypoints: they
    spread over the part's surface, and points spread evenly over a disc of radius ``R`` have a
    median distance of ``0.71 R`` from its centre, over a sphere's surface seen from afar
    ``0.87 R``; 1.25 times that is about ``R`` (0.9-1.1 R), and the median ignores a far-off
    outlier. A keypoint with a non-finite coordinate counts as not detected. ``ok`` is False with
    fewer than 3 detected keypoints (the centre one included).

    Raises:
      ValueError: ``z`` not (N, 2) with N >= 3, or ``mask`` not (N,) bool.
    """
    zz = jnp.asarray(z)
    if zz.ndim != 2 or zz.shape[0] < 3:
        raise ValueError(f"z must have shape (N, 2) with N >= 3, got {zz.shape}")
    zz, m = _real(zz, "z", (zz.shape[0], 2)), jnp.asarray(mask)
    if m.shape != zz.shape[:1] or m.dtype != bool:
        raise ValueError(f"mask must be ({zz.shape[0]},) bool, got {m.shape} {m.dtype}")
    zz = zz.astype(_float(zz))
    m = m & jnp.all(jnp.isfinite(zz), axis=-1)
    zs = jnp.where(m[:, None], zz, 0.0)  # no non-finite value enters the arithmetic
    med = jnp.stack([_masked_median(zs[:, i], m) for i in (0, 1)])
    centre = jnp.where(m[-1], zs[-1], med)
    dist = jnp.sqrt(jnp.sum((zs[:-1] - centre) ** 2, axis=-1))
    radius = 1.25 * _masked_median(dist, m[:-1])
    return _make(centre, radius, jnp.zeros((), zz.dtype), jnp.sum(m) >= 3, cfg)


def jitter(key, crop: Crop, sigma_centre=0.1, sigma_scale=0.15, max_angle=0.0, cfg=CropConfig()):
    """A randomly perturbed ``crop`` (training augmentation; ``ok`` is kept).

    The centre moves by ``N(0, (sigma_centre r)^2)`` per image axis, ``r = s fill size / 2`` the
    part's image radius recovered from ``A`` (``s = sqrt(det A[:, :2])``) and ``cfg`` (the
    configuration ``crop`` was made with), then the window scales by ``exp(N(0, sigma_scale^2))``
    and turns by ``U(-max_angle, max_angle)`` rad about its new centre. Zero sigmas and
    ``max_angle`` return ``crop`` unchanged; the same ``key`` gives the same crop.

    Raises:
      ValueError: ``crop.A`` not (2, 3) float, or a concrete sigma or ``max_angle`` negative or
        non-finite.
    """
    A, ok = _check_crop(crop)
    spreads = {"sigma_centre": sigma_centre, "sigma_scale": sigma_scale, "max_angle": max_angle}
    for name, x in spreads.items():
        if isinstance(x, numbers.Real):  # concrete; traced values pass
            _checks.real(x, name, 0.0)
    dt, L = A.dtype, A[:, :2]
    k_c, k_s, k_a = jax.random.split(key, 3)
    shift = (sigma_centre * _scale(A) * cfg.fill * cfg.size / 2) * jax.random.normal(k_c, (2,), dt)
    g = jnp.exp(sigma_scale * jax.random.normal(k_s, (), dt))
    L2 = (g * _rot(max_angle * jax.random.uniform(k_a, (), dt, -1.0, 1.0))) @ L
    m = jnp.full((2,), 0.5 * (cfg.size - 1), dt)
    t2 = A[:, 2] + shift + (L - L2) @ m  # keeps L m + t (the centre) up to the shift
    return Crop(jnp.concatenate([L2, t2[:, None]], axis=1).astype(dt), ok)


def _grid(A, size: int, h: int, w: int):
    """Image positions (size, size, 2) of the crop's pixel centres (non-finite ones zeroed) and
    (size, size) bool, within the image's area ``[-0.5, w - 0.5) x [-0.5, h - 0.5)``."""
    vc, uc = jnp.mgrid[0:size, 0:size]
    p = jnp.stack([uc, vc], axis=-1).astype(A.dtype) @ A[:, :2].T + A[:, 2]
    u, v = p[..., 0], p[..., 1]
    inside = (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)  # False for NaN
    return jnp.where(jnp.isfinite(p), p, 0.0), inside


def sample(image, crop: Crop, cfg: CropConfig = CropConfig()) -> jax.Array:
    """The crop (size, size, C) uint8 of ``image`` (H, W, C) uint8, C = 1 or 3, H, W >= 2.

    Bilinear at the image positions of the crop's pixel centres, from pyramid level ``l =
    clip(floor(log2 s), 0, levels' - 1)`` (module docstring; ``levels'`` is ``cfg.levels`` or
    fewer, so that each level has at least 2 x 2 pixels), values rounded. A position within the
    image's area but beyond its outermost pixel centres takes the nearest edge value; one outside
    the area gives 0. ``crop.ok`` is not looked at.

    Raises:
      ValueError: ``image`` not (H, W, 1 or 3) uint8 with H, W >= 2, or ``crop.A`` not (2, 3).
    """
    img = jnp.asarray(image)
    if img.ndim != 3 or img.shape[2] not in (1, 3) or min(img.shape[:2]) < 2:
        raise ValueError(f"image must have shape (H, W, 1 or 3) with H, W >= 2, got {img.shape}")
    if img.dtype != jnp.uint8:
        raise ValueError(f"image must be uint8, got dtype {img.dtype}")
    A, _ = _check_crop(crop)
    h, w = img.shape[:2]
    n_levels = 1
    while n_levels < cfg.levels and min(h, w) >> n_levels >= 2:
        n_levels += 1
    p, inside = _grid(A, cfg.size, h, w)
    s = _scale(A)
    level = sum((s >= 2.0**k).astype(jnp.int32) for k in range(1, n_levels))  # NaN -> 0
    g = img.astype(jnp.float32)
    out = jnp.zeros((cfg.size, cfg.size, img.shape[2]), jnp.float32)
    for lv in range(n_levels):
        if lv:  # 2x2 box average of the previous level (an odd last row or column dropped)
            hh, ww = (g.shape[0] // 2) * 2, (g.shape[1] // 2) * 2
            g = g[:hh, :ww].reshape(hh // 2, 2, ww // 2, 2, -1).mean((1, 3))
        f = 2.0**lv
        q = (p - 0.5 * (f - 1.0)) / f  # level coordinates
        hl, wl = g.shape[:2]
        u, v = jnp.clip(q[..., 0], 0.0, wl - 1.0), jnp.clip(q[..., 1], 0.0, hl - 1.0)
        u0 = jnp.clip(jnp.floor(u), 0, wl - 2).astype(jnp.int32)
        v0 = jnp.clip(jnp.floor(v), 0, hl - 2).astype(jnp.int32)
        fu, fv = ((x - x0).astype(jnp.float32)[..., None] for x, x0 in ((u, u0), (v, v0)))
        top = (1 - fu) * g[v0, u0] + fu * g[v0, u0 + 1]
        bottom = (1 - fu) * g[v0 + 1, u0] + fu * g[v0 + 1, u0 + 1]
        out = jnp.where(level == lv, (1 - fv) * top + fv * bottom, out)
    out = jnp.where(inside[..., None], out, 0.0)
    return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)


def sample_mask(mask, crop: Crop, cfg: CropConfig = CropConfig()) -> jax.Array:
    """The crop (size, size) bool of ``mask`` (H, W) bool: the pixel nearest each crop pixel's
    centre (level 0, no pyramid), False outside the image's area.

    Raises:
      ValueError: ``mask`` not (H, W) bool, or ``crop.A`` not (2, 3).
    """
    mk = jnp.asarray(mask)
    if mk.ndim != 2 or mk.dtype != bool or 0 in mk.shape:
        raise ValueError(f"mask must be (H, W) bool, got {mk.shape} {mk.dtype}")
    A, _ = _check_crop(crop)
    h, w = mk.shape
    p, inside = _grid(A, cfg.size, h, w)
    iu = jnp.clip(jnp.floor(p[..., 0] + 0.5), 0, w - 1).astype(jnp.int32)
    iv = jnp.clip(jnp.floor(p[..., 1] + 0.5), 0, h - 1).astype(jnp.int32)
    return inside & mk[iv, iu]


def _points(uv, A):
    x = jnp.asarray(uv)
    if x.ndim < 1 or x.shape[-1] != 2:
        raise ValueError(f"uv must have shape (..., 2), got {x.shape}")
    x = _real(x, "uv", x.shape)
    return x.astype(_float(x, A))


def to_crop(uv, crop: Crop) -> jax.Array:
    """Image pixels ``uv`` (..., 2) in crop pixels (..., 2): ``L^-1 (uv - t)`` by the 2x2
    adjugate (``det L = s^2 > 0`` for a window).

    Raises:
      ValueError: ``uv`` not (..., 2) real, or ``crop.A`` not (2, 3).
    """
    A, _ = _check_crop(crop)
    x = _points(uv, A)
    A = A.astype(x.dtype)
    a, b, c, d = A[0, 0], A[0, 1], A[1, 0], A[1, 1]
    det = a * d - b * c
    det = jnp.where(det != 0, det, 1.0)  # a singular A (no window's) still gives finite values
    r = x - A[:, 2]
    return jnp.stack([d * r[..., 0] - b * r[..., 1], a * r[..., 1] - c * r[..., 0]], -1) / det


def to_image(uv, cov, crop: Crop) -> tuple[jax.Array, jax.Array]:
    """Crop pixels ``uv`` (..., 2) and covariances ``cov`` (..., 2, 2), crop px^2, in the image:
    ``(L uv + t, L cov L^T)``, px and px^2, ``L = A[:, :2]``.

    Raises:
      ValueError: ``uv`` not (..., 2), ``cov`` not ``uv.shape + (2,)``, or ``crop.A`` not (2, 3).
    """
    A, _ = _check_crop(crop)
    x = _points(uv, A)
    P = jnp.asarray(cov)
    if P.shape != x.shape + (2,):
        raise ValueError(f"cov must have shape {x.shape + (2,)} (uv's and (2, 2)), got {P.shape}")
    P = _real(P, "cov", P.shape)
    dt = _float(x, P)
    L = A[:, :2].astype(dt)
    out = x.astype(dt) @ L.T + A[:, 2].astype(dt)
    return out, L @ P.astype(dt) @ L.T
