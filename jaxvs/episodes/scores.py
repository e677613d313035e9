"""How an episode is scored (paper Section VI-C; CONVENTIONS.md, "Evaluation protocol").

Pose metrics take object poses in camera frames, ``T_co`` (..., 4, 4), and broadcast over leading
batch dimensions; lengths are in metres, angles in radians, velocities in m/s and rad/s.

- ``ADD = mean_i |T_est X_i - T_gt X_i|`` and ``ADD-S = mean_i min_j |T_est X_i - T_gt X_j|``
  (Hinterstoisser et al. 2012; BOP) over model points ``X`` (N, 3), ``N >= 1``.
- ``T_cdc = T_cdo T_co^-1`` (current camera to desired camera): ``TE = |t_cdc|``,
  ``RE = |log(C_cdc)|``.
- ``LR`` = camera-centre path length over the straight-line distance from start to desired
  (the camera-centre path of the geodesic PBVS law of CONVENTIONS.md is that straight line).
- ``SR``: a trial succeeds when its final velocity is near zero and
  ``ADD(T_co_final, T_cdo) < add_frac * diameter``. :func:`camera_success` is a rule on the
  camera pose alone beside it: ``TE <= te_max`` and ``RE <= re_max_deg``.

Everything is jittable and returns no NaN for finite inputs; a non-finite pose or point gives a
non-finite metric (NaN or inf, never a silent 0) and a failed :func:`success` and
:func:`camera_success`. The statistics over many episodes are :mod:`jaxvs.evaluation.statistics`;
``jaxvs.metrics`` (:mod:`jaxvs.evaluation.metrics`) offers both.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs._checks import as_float, bool_mask, concrete_values
from jaxvs.lie import se3, so3

__all__ = [
    "add",
    "add_s",
    "translation_error",
    "rotation_error",
    "camera_centre",
    "path_length",
    "length_ratio",
    "success",
    "camera_success",
    "V_TOL_LIN",
    "V_TOL_ANG",
]

V_TOL_LIN = 5e-3
"""Default final translational speed below which a trial counts as stopped, m/s."""
V_TOL_ANG = 2e-2
"""Default final angular speed below which a trial counts as stopped, rad/s (about 1.1 deg/s)."""


def _safe_sqrt(sq):
    """``sqrt`` of a non-negative array with a zero (not NaN) gradient at 0; NaN stays NaN."""
    zero = sq == 0
    return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, sq)))


def _norm(x, axis=-1):
    """Euclidean norm with a zero (not NaN) gradient at the origin."""
    return _safe_sqrt(jnp.sum(x * x, axis=axis))


def _model_points(T_est, T_gt, points):
    T_est = as_float(T_est, "T_est", (4, 4), batch=True)
    T_gt = as_float(T_gt, "T_gt", (4, 4), batch=True)
    points = as_float(points, "points", ("N", 3))
    if points.shape[0] == 0:
        raise ValueError("points must have at least one row (N >= 1), got shape (0, 3)")
    dtype = jnp.result_type(T_est, T_gt, points)
    points = points.astype(dtype)
    p_est = se3.transform(T_est.astype(dtype)[..., None, :, :], points)  # (..., N, 3)
    p_gt = se3.transform(T_gt.astype(dtype)[..., None, :, :], points)
    return p_est, p_gt


@xb.full_precision
def add(T_est, T_gt, points):
    """ADD (...,), m: ``mean_i |T_est X_i - T_gt X_i|`` over model points ``points`` (N, 3),
    ``N >= 1``."""
    p_est, p_gt = _model_points(T_est, T_gt, points)
    return jnp.mean(_norm(p_est - p_gt), axis=-1)


@xb.full_precision
def add_s(T_est, T_gt, points):
    """ADD-S (...,), m: ``mean_i min_j |T_est X_i - T_gt X_j|`` (symmetric objects).

    O(N^2) memory and time (all pairwise distances); subsample dense meshes beforehand.
    """
    p_est, p_gt = _model_points(T_est, T_gt, points)
    d2 = jnp.sum(jnp.square(p_est[..., :, None, :] - p_gt[..., None, :, :]), axis=-1)
    return jnp.mean(_safe_sqrt(jnp.min(d2, axis=-1)), axis=-1)


def _T_cdc(T_co, T_cdo):
    T_co = as_float(T_co, "T_co", (4, 4), batch=True)
    T_cdo = as_float(T_cdo, "T_cdo", (4, 4), batch=True)
    dtype = jnp.result_type(T_co, T_cdo)
    return T_cdo.astype(dtype) @ se3.inverse(T_co.astype(dtype))


@xb.full_precision
def translation_error(T_co, T_cdo):
    """TE (...,), m: ``|t_cdc|`` with ``T_cdc = T_cdo T_co^-1``."""
    return _norm(_T_cdc(T_co, T_cdo)[..., :3, 3])


@xb.full_precision
def rotation_error(T_co, T_cdo):
    """RE (...,), rad in ``[0, pi]``: ``|log(C_cdc)|`` (so3.log) with ``T_cdc = T_cdo T_co^-1``."""
    return _norm(so3.log(_T_cdc(T_co, T_cdo)[..., :3, :3]))


@xb.full_precision
def camera_centre(T_co):
    """Camera centre in the object frame, ``-C_co^T t_co`` (..., 3), m (translation of T_oc)."""
    return se3.inverse(as_float(T_co, "T_co", (4, 4), batch=True))[..., :3, 3]


@xb.full_precision
def path_length(positions, mask=None):
    """Length (scalar), m, of the polyline through ``positions`` (T, 3).

    ``sum_k |p_{k+1} - p_k|``. With ``mask`` (T,) bool, only the samples where it is True are
    joined, in order (a masked sample is skipped, not a break: the polyline goes from the last
    valid sample to the next one), so padded, frozen or non-finite steps after an episode ended
    add nothing. Fewer than two valid samples give 0.
    """
    positions = as_float(positions, "positions", ("T", 3))
    T = positions.shape[0]
    mask = bool_mask(mask, T)
    if T < 2:
        return jnp.zeros((), positions.dtype)
    p = jnp.where(mask[:, None], positions, 0.0)
    idx = jnp.where(mask, jnp.arange(T), -1)
    last = jax.lax.cummax(idx)  # index of the latest valid sample at or before k
    prev = last[:-1]  # latest valid sample strictly before k + 1
    seg = _norm(p[1:] - p[jnp.maximum(prev, 0)])
    use = mask[1:] & (prev >= 0)
    return jnp.sum(jnp.where(use, seg, 0.0))


@xb.full_precision
def length_ratio(positions, p_start, p_desired, mask=None, *, eps=1e-9):
    """LR (scalar): :func:`path_length` over ``max(|p_desired - p_start|, eps)``.

    ``positions`` (T, 3) camera centres in a fixed frame (e.g. :func:`camera_centre`),
    ``p_start``, ``p_desired`` (3,) in the same frame. The denominator is clamped at ``eps``
    (1e-9 m) so that the value is finite: a pure rotation (start and desired centres equal) gives
    a huge ratio for any translation and 0 for none, which callers should treat as undefined.
    A non-finite ``p_start``, ``p_desired`` or path gives NaN.
    """
    p_start = as_float(p_start, "p_start", (3,))
    p_desired = as_float(p_desired, "p_desired", (3,))
    length = path_length(positions, mask)
    straight = jnp.maximum(_norm(p_desired - p_start), eps)
    finite = jnp.isfinite(length) & jnp.isfinite(straight)
    ratio = length / jnp.where(finite, straight, 1.0)
    return jnp.where(finite, ratio, jnp.nan).astype(length.dtype)


@xb.full_precision
def success(
    v_final,
    T_co_final,
    T_cdo,
    points,
    diameter,
    v_tol_lin=V_TOL_LIN,
    v_tol_ang=V_TOL_ANG,
    add_frac=0.1,
):
    """Servo success (...,) bool: stopped and accurate (paper Section VI-C).

    ``|v_final[:3]| < v_tol_lin`` (m/s) and ``|v_final[3:]| < v_tol_ang`` (rad/s) and
    ``ADD(T_co_final, T_cdo) < add_frac * diameter`` (m). The ADD compares where the model
    points appear in the final camera with where they appear in the desired camera, i.e. the
    final camera pose against the desired one. Non-finite inputs give False.

    The defaults (5 mm/s, 0.02 rad/s) correspond, for gains of 0.5-1 1/s, to residual errors of
    5-10 mm and 1-2 degrees, the scale of the 10 % ADD gate for objects of 5-10 cm.
    """
    v_final = as_float(v_final, "v_final", (6,), batch=True)
    add_err = add(T_co_final, T_cdo, points)
    lin = _norm(v_final[..., :3])
    ang = _norm(v_final[..., 3:])
    return (lin < v_tol_lin) & (ang < v_tol_ang) & (add_err < add_frac * diameter)


def _camera_limits(te_max, re_max_deg):
    """Check the thresholds of :func:`camera_success` where they are concrete: ``te_max`` finite
    and > 0 (m), ``re_max_deg`` in ``(0, 180]`` (degrees), or a ValueError naming the argument.
    Traced values pass unchecked."""
    te = concrete_values(te_max, "te_max")
    if te is not None and not np.all(np.isfinite(te) & (te > 0.0)):
        raise ValueError(f"te_max must be a finite number > 0 (m), got {te_max!r}")
    re = concrete_values(re_max_deg, "re_max_deg")
    if re is not None and not np.all((re > 0.0) & (re <= 180.0)):
        raise ValueError(f"re_max_deg must be in (0, 180] (degrees), got {re_max_deg!r}")


@xb.full_precision
def camera_success(T_co_final, T_cdo, te_max=0.010, re_max_deg=5.0):
    """Camera-pose success (...,) bool: the final camera is within ``te_max`` and ``re_max_deg``
    of the desired camera.

    ``TE <= te_max`` (m) and ``RE <= re_max_deg`` (degrees), with TE and RE of
    ``T_cdc = T_cdo T_co_final^-1`` (:func:`translation_error`, :func:`rotation_error`).
    ``T_co_final`` and ``T_cdo`` (..., 4, 4) broadcast against each other. Unlike
    :func:`success` it asks nothing of the velocity and does not depend on the object's size.
    A non-finite entry anywhere in either pose gives False.

    Raises:
      ValueError: a concrete ``te_max`` that is not finite and > 0, or ``re_max_deg`` outside
        ``(0, 180]`` (traced thresholds are not checked).
    """
    _camera_limits(te_max, re_max_deg)
    te = translation_error(T_co_final, T_cdo)
    re = rotation_error(T_co_final, T_cdo)
    finite = jnp.all(jnp.isfinite(jnp.asarray(T_co_final)), axis=(-2, -1)) & jnp.all(
        jnp.isfinite(jnp.asarray(T_cdo)), axis=(-2, -1)
    )
    return finite & (te <= te_max) & (re <= re_max_deg * (math.pi / 180.0))
