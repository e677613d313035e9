"""Image-based visual servoing with point features (ViSP's ``vpServo`` + ``vpFeaturePoint``).

Eye-in-hand, velocities in the camera frame ordered ``(vx, vy, vz, wx, wy, wz)`` (m/s, rad/s).
For a point with normalised coordinates ``s = (x, y) = (X/Z, Y/Z)`` and depth ``Z`` (m), a camera
twist ``v_c`` moves the point as ``dp/dt = -v_p - w x p`` and its image as ``ds/dt = L(s, Z) v_c``
with ViSP's interaction matrix::

    L(x, y, Z) = [[-1/Z,    0, x/Z,     x y, -(1 + x^2),  y],
                  [   0, -1/Z, y/Z, 1 + y^2,       -x y, -x]].

The control law drives ``e = s - s*`` to zero exponentially, ``v_c = -lambda L^+ e``, with ``L``
stacked over the N points (rows ``2i, 2i+1`` for point ``i``; ``e`` flattened in the same order)
and chosen as ViSP's ``vpServo::CURRENT`` ``L(s, Z)``, ``DESIRED`` ``L(s*, Z*)`` or ``MEAN``
``(L(s, Z) + L(s*, Z*)) / 2``. ``L^+`` is the SVD pseudo-inverse of ``vpMatrix::pseudoInverse``:
singular values ``sigma_i <= rcond * sigma_max`` are zeroed (``rcond = 1e-6`` as in ViSP).

Inside ``jit`` nothing raises on values: unusable points (masked, non-finite, at or behind the
camera) are excluded by zeroing their rows, and with fewer than ``min_points`` usable points or a
non-finite result the velocity is zero and ``info.ok`` is False. Shapes are fixed by N.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs._checks import as_float, bool_mask, choice, same_dim
from jaxvs.lie import se3
from jaxvs.sensing import camera

__all__ = [
    "IBVSInfo",
    "interaction_matrix",
    "interaction_matrices",
    "pinv",
    "velocity",
    "velocity_pixels",
    "desired_features",
    "desired_pixels",
    "depths",
]

Mode = Literal["current", "desired", "mean"]
MODES = ("current", "desired", "mean")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class IBVSInfo:
    """What a control step did (a pytree).

    Attributes:
      ok: the velocity was computed (False: fewer than ``min_points`` usable points or a
        non-finite result; the velocity is then zero).
      n_used: points that entered the law.
      n_masked: points excluded by the caller's ``mask``.
      n_invalid: unmasked points excluded for a non-finite coordinate or a depth the mode uses
        that is non-finite or ``<= min_depth``.
      used: (N,) bool, which points entered the law.
      rank: numerical rank of the stacked ``L`` (singular values above ``rcond * sigma_max``).
      cond: ``sigma_1 / sigma_6`` of the stacked ``L`` (its conditioning for the 6 dof);
        ``inf`` when ``L`` has rank below 6 (in particular with fewer than 3 points).
      error_norm: ``|s - s*|`` over the used points (normalised units).
    """

    ok: jax.Array
    n_used: jax.Array
    n_masked: jax.Array
    n_invalid: jax.Array
    used: jax.Array
    rank: jax.Array
    cond: jax.Array
    error_norm: jax.Array


@xb.full_precision
def interaction_matrix(x, y, Z):
    """ViSP's interaction matrix (..., 2, 6) of a normalised point ``(x, y)`` at depth ``Z`` (m).

    ``[[-1/Z, 0, x/Z, x y, -(1+x^2), y], [0, -1/Z, y/Z, 1+y^2, -x y, -x]]``; ``x``, ``y``, ``Z``
    are scalars or broadcastable arrays (...,). ``ds/dt = L v_c`` for a camera twist ``v_c``.
    """
    x = as_float(x, "x", (), batch=True)
    y = as_float(y, "y", (), batch=True)
    Z = as_float(Z, "Z", (), batch=True)
    x, y, Z = jnp.broadcast_arrays(x, y, Z)
    iz = 1.0 / Z
    zero = jnp.zeros_like(x)
    row_x = jnp.stack([-iz, zero, x * iz, x * y, -(1.0 + x * x), y], axis=-1)
    row_y = jnp.stack([zero, -iz, y * iz, 1.0 + y * y, -x * y, -x], axis=-1)
    return jnp.stack([row_x, row_y], axis=-2)


@xb.full_precision
def interaction_matrices(s, Z):
    """Stacked interaction matrix (2N, 6) of N points ``s`` (N, 2) at depths ``Z`` (N,).

    Rows ``2i`` and ``2i + 1`` belong to point ``i``, matching ``(s - s*).reshape(-1)``.
    """
    s = as_float(s, "s", ("N", 2))
    Z = as_float(Z, "Z", ("N",))
    same_dim("s", s.shape[0], "Z", Z.shape[0])
    L = interaction_matrix(s[:, 0], s[:, 1], Z)
    return L.reshape(2 * s.shape[0], 6)


def _svd_pinv_parts(L, rcond):
    """``(U, 1/sigma, V^T, sigma, keep)`` of ``L = U diag(sigma) V^T``, 1/sigma 0 where dropped."""
    U, sig, Vt = xb.svd(L, full_matrices=False)
    keep = sig > rcond * sig[0]
    inv = jnp.where(keep, 1.0 / jnp.where(keep, sig, jnp.ones_like(sig)), jnp.zeros_like(sig))
    return U, inv, Vt, sig, keep


def _pinv_of_parts(U, inv, Vt):
    return (Vt.T * inv[None, :]) @ U.T


# The pseudo-inverse's derivatives in closed form (Golub & Pereyra 1973, for a locally constant
# rank; the rank is the rcond cut's):
#   dA+ = -A+ dA A+ + A+ A+^T dA^T (I - A A+) + (I - A+ A) dA^T A+^T A+,
# instead of differentiating the SVD, whose derivative divides by sigma_i^2 - sigma_j^2 and is
# NaN wherever singular values repeat (a centred square of four points, ViSP's textbook target,
# has two such pairs). As ``jnp.linalg.pinv`` does.


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _pinv(L, rcond):
    U, inv, Vt, _, _ = _svd_pinv_parts(L, rcond)
    return _pinv_of_parts(U, inv, Vt)


@_pinv.defjvp
def _pinv_jvp(rcond, primals, tangents):
    (L,), (dL,) = primals, tangents
    Ap = _pinv(L, rcond)  # (n, m)
    m, n = L.shape
    term1 = -Ap @ dL @ Ap
    term2 = Ap @ Ap.T @ dL.T @ (jnp.eye(m, dtype=L.dtype) - L @ Ap)
    term3 = (jnp.eye(n, dtype=L.dtype) - Ap @ L) @ dL.T @ Ap.T @ Ap
    return Ap, term1 + term2 + term3


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _pinv_apply(L, e, rcond):
    """``(L^+ e, sigma, keep)`` from one SVD of ``L`` (m, n), ``e`` (m,)."""
    U, inv, Vt, sig, keep = _svd_pinv_parts(L, rcond)
    return Vt.T @ (inv * (U.T @ e)), sig, keep


@_pinv_apply.defjvp
def _pinv_apply_jvp(rcond, primals, tangents):
    (L, e), (dL, de) = primals, tangents
    U, inv, Vt, sig, keep = _svd_pinv_parts(L, rcond)
    Ap = _pinv_of_parts(U, inv, Vt)  # (n, m)
    y = Ap @ e
    w = Ap.T @ y  # A+^T A+ e
    r = e - L @ y  # (I - A A+) e
    dy = -Ap @ (dL @ y) + Ap @ (Ap.T @ (dL.T @ r)) + dL.T @ w - Ap @ (L @ (dL.T @ w)) + Ap @ de
    dsig = jnp.sum(U * (dL @ Vt.T), axis=0)  # u_i^T dL v_i
    return (y, sig, keep), (dy, dsig, np.zeros(keep.shape, jax.dtypes.float0))


@xb.full_precision
def pinv(L, rcond=1e-6):
    """Moore-Penrose pseudo-inverse (n, m) of ``L`` (m, n) by SVD, as ``vpMatrix::pseudoInverse``.

    ``L^+ = V diag(1/sigma_i if sigma_i > rcond * sigma_max else 0) U^T``; a zero matrix gives
    a zero pseudo-inverse. Differentiable in both modes through the closed-form derivative of
    the pseudo-inverse (constant rank), so also where singular values repeat.
    """
    L = as_float(L, "L", (None, None))
    return _pinv(L, rcond)


@xb.full_precision
def velocity(
    s,
    s_star,
    Z,
    Z_star,
    gain,
    mode: Mode = "current",
    mask=None,
    *,
    rcond: float = 1e-6,
    min_depth: float = 1e-6,
    min_points: int = 3,
) -> tuple[jax.Array, IBVSInfo]:
    """IBVS camera twist ``v_c = -gain L^+ (s - s*)`` (6,) and an :class:`IBVSInfo`.

    Args:
      s: current normalised point coordinates (N, 2), ``N >= 1``.
      s_star: desired normalised coordinates (N, 2).
      Z: current depths (N,), m (from the true scene, or from a pose estimate: :func:`depths`).
      Z_star: desired depths (N,), m.
      gain: ``lambda``, 1/s (a scalar; may be traced, e.g. an adaptive gain computed outside).
      mode: ``"current"`` ``L(s, Z)``, ``"desired"`` ``L(s*, Z*)`` or ``"mean"``
        ``(L(s, Z) + L(s*, Z*)) / 2`` (ViSP's CURRENT, DESIRED, MEAN).
      mask: (N,) bool, False for points to leave out (default: all present).
      rcond: relative singular-value threshold of the pseudo-inverse (ViSP's 1e-6).
      min_depth: depths used by the mode must exceed this (m).
      min_points: fewer usable points give zero velocity and ``ok=False`` (3 for 6 dof).

    Returns:
      ``(v_c, info)``: ``v_c`` in the dtype of the inputs, zero when ``info.ok`` is False; a
      point is used when it is unmasked, ``s`` and ``s*`` are finite and the depths the mode
      uses are finite and ``> min_depth`` (``"desired"`` never reads ``Z``).
    """
    s, s_star, Z, Z_star, mask, gain = _velocity_inputs(s, s_star, Z, Z_star, gain, mode, mask)
    dtype = s.dtype
    valid, used, L, e = _stacked(s, s_star, Z, Z_star, mask, mode, min_depth)

    y, sig, keep = _pinv_apply(L, e, rcond)
    v = -gain * y

    n_used = jnp.sum(used)
    ok = (n_used >= min_points) & jnp.all(jnp.isfinite(v))
    v = jnp.where(ok, v, jnp.zeros_like(v))
    if sig.shape[0] >= 6:
        full = keep[5]  # rank 6: the same rcond test as ``rank``
        cond = jnp.where(full, sig[0] / jnp.where(full, sig[5], 1.0), jnp.inf)
    else:
        cond = jnp.asarray(jnp.inf, dtype)
    info = IBVSInfo(
        ok=ok,
        n_used=n_used,
        n_masked=jnp.sum(~mask),
        n_invalid=jnp.sum(mask & ~valid),
        used=used,
        rank=jnp.sum(keep),
        cond=cond.astype(dtype),
        error_norm=jnp.sqrt(jnp.sum(e * e)),
    )
    return v, info


def _velocity_inputs(s, s_star, Z, Z_star, gain, mode, mask):
    """:func:`velocity`'s arguments checked, in one dtype: ``(s, s_star, Z, Z_star, mask,
    gain)``."""
    choice(mode, "mode", MODES)
    s = as_float(s, "s", ("N", 2))
    s_star = as_float(s_star, "s_star", ("N", 2))
    Z = as_float(Z, "Z", ("N",))
    Z_star = as_float(Z_star, "Z_star", ("N",))
    n = s.shape[0]
    if n == 0:
        raise ValueError("s must have at least one row (N >= 1), got shape (0, 2)")
    same_dim("s", n, "s_star", s_star.shape[0])
    same_dim("s", n, "Z", Z.shape[0])
    same_dim("s", n, "Z_star", Z_star.shape[0])
    mask = bool_mask(mask, n)
    dtype = jnp.result_type(s, s_star, Z, Z_star)
    s, s_star, Z, Z_star = (a.astype(dtype) for a in (s, s_star, Z, Z_star))
    gain = jnp.asarray(gain, dtype)
    if gain.shape != ():
        raise ValueError(f"gain must be a scalar, got shape {tuple(gain.shape)}")
    return s, s_star, Z, Z_star, mask, gain


def _stacked(s, s_star, Z, Z_star, mask, mode, min_depth):
    """The points the law uses and its stacked system: ``(valid (N,), used (N,), L (2N, 6), e
    (2N,))``, the rows of the unused points zero."""

    def depth_ok(d):
        return jnp.isfinite(d) & (d > min_depth)

    valid = jnp.all(jnp.isfinite(s), -1) & jnp.all(jnp.isfinite(s_star), -1)
    if mode in ("current", "mean"):
        valid = valid & depth_ok(Z)
    if mode in ("desired", "mean"):
        valid = valid & depth_ok(Z_star)
    used = mask & valid

    # Double-where: unused points get harmless values before any division.
    col = used[:, None]
    s_u = jnp.where(col, s, 0.0)
    ss_u = jnp.where(col, s_star, 0.0)
    Z_u = jnp.where(used, Z, 1.0)
    Zs_u = jnp.where(used, Z_star, 1.0)
    if mode == "current":
        L = interaction_matrices(s_u, Z_u)
    elif mode == "desired":
        L = interaction_matrices(ss_u, Zs_u)
    else:
        L = 0.5 * (interaction_matrices(s_u, Z_u) + interaction_matrices(ss_u, Zs_u))
    rows = jnp.repeat(used, 2)
    L = jnp.where(rows[:, None], L, 0.0)
    e = jnp.where(col, s_u - ss_u, 0.0).reshape(-1)
    return valid, used, L, e


@xb.full_precision
def velocity_pixels(
    uv,
    uv_star,
    Z,
    Z_star,
    K,
    gain,
    mode: Mode = "current",
    mask=None,
    **kwargs,
) -> tuple[jax.Array, IBVSInfo]:
    """:func:`velocity` from pixel keypoints ``uv``, ``uv_star`` (N, 2) and intrinsics ``K`` (3, 3).

    Both sets are normalised with :func:`jaxvs.camera.normalize` (``x = (u - cx - s y) / fx``,
    ``y = (v - cy) / fy``); ``kwargs`` are passed on (``rcond``, ``min_depth``, ``min_points``).
    The error is therefore in normalised units, exactly as ViSP's ``vpFeaturePoint``.
    """
    uv = as_float(uv, "uv", ("N", 2))
    if uv.shape[0] == 0:
        raise ValueError("uv must have at least one row (N >= 1), got shape (0, 2)")
    uv_star = as_float(uv_star, "uv_star", ("N", 2))
    same_dim("uv", uv.shape[0], "uv_star", uv_star.shape[0])
    K = as_float(K, "K", (3, 3))
    s = camera.normalize(K.astype(uv.dtype), uv)
    s_star = camera.normalize(K.astype(uv_star.dtype), uv_star)
    return velocity(s, s_star, Z, Z_star, gain, mode, mask, **kwargs)


def _points_in_camera(T, X_o, name):
    T = as_float(T, name, (4, 4))
    X_o = as_float(X_o, "X_o", ("N", 3))
    dtype = jnp.result_type(T, X_o)
    return se3.transform(T.astype(dtype), X_o.astype(dtype))


@xb.full_precision
def depths(T_co, X_o):
    """Depths ``Z_i = (C_co X_i + t_co)_z`` (N,), m, of model points ``X_o`` (N, 3) under ``T_co``.

    The IBVS baseline takes the current depths from the per-frame (PnP) pose estimate.
    """
    return _points_in_camera(T_co, X_o, "T_co")[:, 2]


@xb.full_precision
def desired_features(T_cdo, X_o):
    """Desired features ``(s*, Z*)``: normalised projections (N, 2) and depths (N,) of ``X_o``.

    ``p = C_cdo X_i + t_cdo``, ``s*_i = (p_x / p_z, p_y / p_z)``, ``Z*_i = p_z`` (the paper's
    IBVS baseline projects the model keypoints with the target pose ``T_cdo``). Works for any pose
    (``T_co`` gives the current features of a simulated scene). A point with ``|p_z| <= 1e-12``
    gets ``s* = (p_x, p_y)`` (a unit depth replaces the division by zero) so that nothing is
    NaN; its ``Z*`` (like that of any point behind the camera) is ``<= min_depth``, and
    :func:`velocity` excludes it.
    """
    p = _points_in_camera(T_cdo, X_o, "T_cdo")
    z = p[:, 2]
    z_safe = jnp.where(jnp.abs(z) > 1e-12, z, jnp.ones_like(z))
    return p[:, :2] / z_safe[:, None], z


@xb.full_precision
def desired_pixels(T_cdo, X_o, K):
    """Desired pixel keypoints ``uv*`` (N, 2) and depths ``Z*`` (N,) for :func:`velocity_pixels`.

    ``uv* = denormalize(K, s*)`` with ``(s*, Z*) = desired_features(T_cdo, X_o)``.
    """
    s_star, Z_star = desired_features(T_cdo, X_o)
    K = as_float(K, "K", (3, 3))
    return camera.denormalize(K.astype(s_star.dtype), s_star), Z_star
