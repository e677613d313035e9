"""Uncertainty-weighted PnP (PVNet's "uncertainty-driven PnP"), jittable with fixed shapes.

Minimises the sum of (robustified) Mahalanobis reprojection errors

    E(T) = sum_i rho( (z_i - project(K, C X_i + t))^T Q_i^-1 (z_i - project(K, C X_i + t)) )

over ``T = (t, C)`` by Levenberg-Marquardt on SE(3) with the same left-perturbation error state
as the EKF (``t + dt``, ``exp(dphi^) C``), so the returned covariance (the inverse Gauss-Newton
Hessian ``(sum_i w_i H_i^T Q_i^-1 H_i)^-1`` at the solution) can initialise the filter directly.

Initialisation when ``init`` is None: a normalised DLT (closed form, from the smallest eigenvector
of the 12x12 DLT normal matrix, projected onto SO(3)), a planar homography start (exact for
coplanar keypoints, where the DLT is rank-deficient) plus four canonical starts (identity and
the three half-turns, at the depth implied by the image spread). LM runs from every start (vmapped)
and the lowest cost wins, so 4 and 5 points (where the DLT is under-determined) still work.
With ``init`` given (e.g. the previous frame's pose), it is one more start.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs._checks import as_float, bool_mask, choice, finite_positive, int_at_least, same_dim
from jaxvs.estimation import ekf
from jaxvs.lie import se3, so3
from jaxvs.sensing import camera

__all__ = ["PnPInfo", "solve", "dlt", "homography_start", "reprojection_cost", "ROBUST_KERNELS"]

Robust = Literal["none", "huber", "cauchy"]
ROBUST_KERNELS = ("none", "huber", "cauchy")
"""The values of ``robust`` (:data:`Robust`)."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PnPInfo:
    """Result details (a pytree).

    Attributes:
      ok: a pose was found: at least 4 valid keypoints, a well-posed fit (the Gauss-Newton
        Hessian numerically positive definite, see :func:`solve`), finite result, all used
        points in front.
      n_valid: keypoints used (mask, finite pixel and covariance, SPD covariance).
      cost: final robust cost ``sum rho(d_i^2)`` (unitless, Mahalanobis).
      rmse_px: root-mean-square reprojection error over the valid keypoints, pixels.
      cov: (6, 6) pose covariance over ``[dt, dphi]`` (inverse Gauss-Newton Hessian).
      weights: (N,) final robust weights (0 for invalid keypoints).
      n_inliers: valid keypoints with a final robust weight >= 1/2 (within about the kernel's
        scale; every valid keypoint for ``robust="none"``).
      rmse_inliers_px: ``rmse_px`` over those inliers only, pixels (``inf`` with none).
    """

    ok: jax.Array
    n_valid: jax.Array
    cost: jax.Array
    rmse_px: jax.Array
    cov: jax.Array
    weights: jax.Array
    n_inliers: jax.Array
    rmse_inliers_px: jax.Array


def _robust_weight(d2, robust: str, scale):
    """IRLS weight ``rho'(d2)`` and cost ``rho(d2)`` for squared Mahalanobis distances ``d2``."""
    if robust == "none":
        return jnp.ones_like(d2), d2
    k2 = scale * scale
    if robust == "huber":
        d = jnp.sqrt(jnp.maximum(d2, 1e-30))
        inlier = d2 <= k2
        w = jnp.where(inlier, 1.0, scale / d)
        rho = jnp.where(inlier, d2, 2.0 * scale * d - k2)
        return w, rho
    # Cauchy
    w = 1.0 / (1.0 + d2 / k2)
    return w, k2 * jnp.log1p(d2 / k2)


@xb.full_precision
def reprojection_cost(t, C, z, W, X_o, K, valid, robust: str = "none", scale=2.0, min_depth=1e-3):
    """Robust cost, residuals and Jacobians of a pose; points behind the camera cost ``inf``.

    ``t`` (3,), ``C`` (3, 3), pixels ``z`` (N, 2), information matrices ``W`` (N, 2, 2) (inverse
    pixel covariances), model points ``X_o`` (N, 3), ``K`` (3, 3), ``valid`` (N,) bool (None: all).
    Returns ``(cost, e (N, 2), H (N, 2, 6), w (N,))``.
    """
    t = as_float(t, "t", (3,))
    C = as_float(C, "C", (3, 3))
    z = as_float(z, "z", ("N", 2))
    W = as_float(W, "W", ("N", 2, 2))
    X_o = as_float(X_o, "X_o", ("N", 3))
    K = as_float(K, "K", (3, 3))
    n = z.shape[0]
    same_dim("z", n, "W", W.shape[0])
    same_dim("z", n, "X_o", X_o.shape[0])
    valid = bool_mask(valid, n, "valid")
    choice(robust, "robust", ROBUST_KERNELS)
    uv, p_c, H = ekf.measurement_jacobian(t, C, X_o, K)
    e = jnp.where(valid[:, None], z - uv, 0.0)
    d2 = (e[:, :, None] * W * e[:, None, :]).sum((1, 2))
    w, rho = _robust_weight(d2, robust, scale)
    w = jnp.where(valid, w, 0.0)
    behind = jnp.any(valid & (p_c[:, 2] <= min_depth))
    cost = jnp.where(behind, jnp.inf, jnp.sum(jnp.where(valid, rho, 0.0)))
    return cost, e, H, w


def _check_points(xy, X_o, valid):
    """``(xy (N, 2), X_o (N, 3), valid (N,) bool)`` checked, for the closed-form starts."""
    xy = as_float(xy, "xy", ("N", 2))
    X_o = as_float(X_o, "X_o", ("N", 3))
    same_dim("xy", xy.shape[0], "X_o", X_o.shape[0])
    return xy, X_o, bool_mask(valid, xy.shape[0], "valid")


@xb.full_precision
def dlt(xy, X_o, valid):
    """Closed-form pose from normalised image points ``xy`` (N, 2) and model points ``X_o`` (N, 3).

    Normalised DLT (Hartley): centre and scale the model points, take the smallest eigenvector of
    ``A^T A`` (12x12, rows of invalid points zeroed), fix the sign so the points lie in front,
    project the 3x3 block onto SO(3) by SVD. Needs >= 6 valid non-coplanar points to be exact.
    ``valid`` (N,) bool (None: all). Returns ``(t (3,), C (3, 3))``.
    """
    xy, X_o, valid = _check_points(xy, X_o, valid)
    dtype = X_o.dtype
    wv = valid.astype(dtype)
    nv = jnp.maximum(wv.sum(), 1.0)
    c = (X_o * wv[:, None]).sum(0) / nv
    sigma = jnp.sqrt((jnp.sum((X_o - c) ** 2, -1) * wv).sum() / nv) + 1e-12
    Xn = (X_o - c) / sigma
    Xh = jnp.concatenate([Xn, jnp.ones_like(Xn[:, :1])], -1)  # (N, 4)
    zero = jnp.zeros_like(Xh)
    x, y = xy[:, 0:1], xy[:, 1:2]
    r1 = jnp.concatenate([Xh, zero, -x * Xh], -1)
    r2 = jnp.concatenate([zero, Xh, -y * Xh], -1)
    A = jnp.concatenate([r1, r2], 0) * jnp.concatenate([wv, wv])[:, None]  # (2N, 12)
    _, vecs = xb.eigh(A.T @ A)
    Pm = vecs[:, 0].reshape(3, 4)
    depth = Pm[2] @ Xh.T  # (N,)
    Pm = jnp.where(jnp.sum(depth * wv) < 0, -Pm, Pm)
    U, S, Vt = xb.svd(Pm[:, :3])
    D = jnp.diag(jnp.array([1.0, 1.0, 1.0], dtype).at[2].set(jnp.sign(xb.det3(U @ Vt))))
    R = U @ D @ Vt
    s = jnp.mean(S) + 1e-30
    t = Pm[:, 3] * sigma / s - R @ c
    ok = jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t))
    return jnp.where(ok, t, jnp.array([0, 0, 1.0], dtype)), jnp.where(
        ok, R, jnp.eye(3, dtype=dtype)
    )


@xb.full_precision
def homography_start(xy, X_o, valid):
    """Closed-form pose from the plane that best fits the valid model points (planar DLT).

    Fits the plane through ``X_o`` (centroid ``c``, in-plane axes ``u1, u2`` and normal ``n`` from
    the eigenvectors of the scatter matrix), estimates the homography ``H ~ [r1 r2 t]`` from
    in-plane coordinates to normalised image points (smallest eigenvector of the 9x9 normal
    matrix), and decomposes it: ``r1, r2`` scaled to unit length, ``r3 = r1 x r2``, projected onto
    SO(3), sign chosen so the points lie in front. Exact for >= 4 coplanar points, where the
    12-parameter DLT is rank-deficient; a rough start otherwise. ``xy`` (N, 2), ``X_o`` (N, 3) and
    ``valid`` (N,) bool (None: all) as in :func:`dlt`. Returns ``(t (3,), C (3, 3))``.
    """
    xy, X_o, valid = _check_points(xy, X_o, valid)
    dtype = X_o.dtype
    wv = valid.astype(dtype)
    nv = jnp.maximum(wv.sum(), 1.0)
    c = (X_o * wv[:, None]).sum(0) / nv
    d = (X_o - c) * wv[:, None]
    _, B = xb.eigh(d.T @ d)  # ascending: B[:, 0] is the normal
    B = jnp.stack([B[:, 2], B[:, 1], jnp.cross(B[:, 2], B[:, 1])], axis=-1)  # [u1 u2 n], det +1
    p = d @ B  # (N, 3) plane coordinates
    sigma = jnp.sqrt(jnp.sum(p[:, :2] ** 2) / nv) + 1e-12
    a, b = p[:, 0:1] / sigma, p[:, 1:2] / sigma
    one, zero = jnp.ones_like(a), jnp.zeros_like(a)
    x, y = xy[:, 0:1], xy[:, 1:2]
    r1 = jnp.concatenate([a, b, one, zero, zero, zero, -x * a, -x * b, -x], -1)
    r2 = jnp.concatenate([zero, zero, zero, a, b, one, -y * a, -y * b, -y], -1)
    A = jnp.concatenate([r1, r2], 0) * jnp.concatenate([wv, wv])[:, None]  # (2N, 9)
    _, vecs = xb.eigh(A.T @ A)
    Hm = vecs[:, 0].reshape(3, 3)
    lam = 2.0 / (jnp.linalg.norm(Hm[:, 0]) + jnp.linalg.norm(Hm[:, 1]) + 1e-30)
    Hm = jnp.where(Hm[2, 2] < 0, -Hm, Hm) * lam  # plane origin in front: t_z > 0
    h1, h2 = Hm[:, 0], Hm[:, 1]
    M = jnp.stack([h1, h2, jnp.cross(h1, h2)], axis=-1)
    U, _, Vt = xb.svd(M)
    D = jnp.diag(jnp.array([1.0, 1.0, 1.0], dtype).at[2].set(jnp.sign(xb.det3(U @ Vt))))
    C_cp = U @ D @ Vt
    C = C_cp @ B.T
    # H ~ [r1 r2 t_cp / sigma] since (a, b) = p / sigma; t_cp is the plane origin c in the camera.
    t = Hm[:, 2] * sigma - C @ c
    ok = jnp.all(jnp.isfinite(C)) & jnp.all(jnp.isfinite(t))
    return jnp.where(ok, t, jnp.array([0, 0, 1.0], dtype)), jnp.where(
        ok, C, jnp.eye(3, dtype=dtype)
    )


def _canonical_starts(xy, X_o, valid):
    """Identity and three half-turns, placed at the depth implied by the image spread."""
    dtype = X_o.dtype
    wv = valid.astype(dtype)
    nv = jnp.maximum(wv.sum(), 1.0)
    c3 = (X_o * wv[:, None]).sum(0) / nv
    c2 = (xy * wv[:, None]).sum(0) / nv
    r3 = jnp.sqrt((jnp.sum((X_o - c3) ** 2, -1) * wv).sum() / nv)
    r2 = jnp.sqrt((jnp.sum((xy - c2) ** 2, -1) * wv).sum() / nv)
    Z = jnp.clip(r3 / jnp.maximum(r2, 1e-6) * jnp.sqrt(2.0 / 3.0), 0.05, 10.0)
    centre = Z * jnp.concatenate([c2, jnp.ones((1,), dtype)])
    Cs = jnp.stack(
        [
            jnp.eye(3, dtype=dtype),
            jnp.diag(jnp.array([1.0, -1.0, -1.0], dtype)),
            jnp.diag(jnp.array([-1.0, 1.0, -1.0], dtype)),
            jnp.diag(jnp.array([-1.0, -1.0, 1.0], dtype)),
        ]
    )
    ts = centre[None] - xb.matvec(Cs, c3[None])
    return ts, Cs


def _lm(t, C, z, W, X_o, K, valid, robust, scale, iterations, min_depth):
    """Levenberg-Marquardt with IRLS weights, fixed iteration count."""
    dtype = t.dtype
    eye6 = jnp.eye(6, dtype=dtype)

    def normal(t, C):
        cost, e, H, w = reprojection_cost(t, C, z, W, X_o, K, valid, robust, scale, min_depth)
        WH = xb.matmul(W, H) * w[:, None, None]
        A = (H[:, :, :, None] * WH[:, :, None, :]).sum((0, 1))
        b = (WH * e[:, :, None]).sum((0, 1))
        return cost, A, b

    def body(_, carry):
        t, C, mu, cost, A, b = carry
        damp = A + mu * (jnp.diag(jnp.diagonal(A)) + 1e-9 * eye6)
        step = xb.matvec(xb.spd_inverse(damp), b)
        step = jnp.where(jnp.all(jnp.isfinite(step)), step, 0.0)
        t_n, C_n = ekf.retract(t, C, step)
        cost_n, A_n, b_n = normal(t_n, C_n)
        better = cost_n < cost
        pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
        return (
            pick(t_n, t),
            pick(C_n, C),
            jnp.where(better, mu * 0.3, mu * 10.0),
            pick(cost_n, cost),
            pick(A_n, A),
            pick(b_n, b),
        )

    cost, A, b = normal(t, C)
    carry = (t, C, jnp.asarray(1e-3, dtype), cost, A, b)
    t, C, _, cost, A, _ = jax.lax.fori_loop(0, iterations, body, carry)
    return t, C, cost, A


def _is_well_posed(A, low):
    """Whether the Gauss-Newton Hessian ``A`` (6, 6) is numerically positive definite.

    ``low`` is the Cholesky factor of ``A + 1e-12 I``. The test is on the Jacobi-scaled matrix
    ``D^-1/2 A D^-1/2`` (``D = diag(A)``), so it does not depend on units (metres against
    radians, the pixel covariances): every pivot ``low_jj^2`` (the part of column ``j`` of ``A``
    not explained by the columns before it) must exceed ``sqrt(eps) A_jj``, and every ``A_jj``
    must exceed ``eps^1.5 max(diag(A))`` (a column of ``H`` that is zero but for rounding, e.g.
    the rotation about the optical axis when all keypoints lie on it, has ``A_jj ~ eps^2 max``
    and a pivot set by the ``1e-12`` alone). A NaN pivot (not positive definite) fails.

    ``sqrt(eps)`` (1.5e-8 in float64, 3.5e-4 in float32) is the usual numerical-rank cut (the
    variances ``(A^-1)_jj`` keep at least half their digits) and lies well apart from both
    sides measured on synthetic scenes: for exactly collinear keypoints, noiseless or with 1 px
    noise, the rounding leaves scaled pivots up to 2.5e-11 (float64) and 6.7e-6 (float32), often
    NaN; for the shipped objects' keypoints (4-9 visible, 0.5-5 px noise, 12-45 cm, tilts up to
    105 deg) the smallest was 3.7e-3 (4 keypoints of ``pipe``) and the smallest ``A_jj / max``
    7.6e-6. (A threshold on ``max(diag(A))`` instead would mix units: the same scenes have
    pivots down to 7e-7 of the largest diagonal.)
    """
    eps = jnp.finfo(A.dtype).eps
    diag = jnp.diagonal(A)
    pivots = jnp.square(jnp.diagonal(low))
    return jnp.all(pivots > jnp.sqrt(eps) * diag) & jnp.all(diag > eps**1.5 * jnp.max(diag))


@xb.full_precision
def solve(
    z,
    Q,
    X_o,
    K,
    init=None,
    mask=None,
    *,
    robust: Robust = "none",
    robust_scale: float = 2.0,
    iterations: int = 15,
    min_depth: float = 1e-3,
    canonical_starts: bool = True,
):
    """Pose ``T_co`` (4, 4) from keypoints; returns ``(T_co, PnPInfo)``.

    Args:
      z: measured pixels (N, 2).
      Q: pixel covariances (N, 2, 2), px^2 (use ``sigma^2 I`` for an unweighted PnP).
      X_o: model keypoints (N, 3), m.
      K: intrinsics (3, 3).
      init: optional initial pose (4, 4) (e.g. the previous frame's), an extra LM start.
      mask: (N,) bool, False for missing keypoints.
      robust: ``"none"``, ``"huber"`` or ``"cauchy"`` on the Mahalanobis distance.
      robust_scale: the kernel's scale in Mahalanobis units (2.0 ~ a 2-sigma inlier band);
        finite and > 0 (checked when it is a Python or NumPy number and a kernel is used).
      iterations: LM iterations per start, an int >= 0 (static).
      min_depth: a start whose valid points fall at ``Z <= min_depth`` (m) is rejected.
      canonical_starts: also start from the identity and three half-turns (needed for 4-5
        points without ``init``); a tracker with a good ``init`` may turn them off (static).

    With fewer than 4 valid keypoints or a failed solve, ``info.ok`` is False and the pose is
    ``init`` if given, else the identity: never NaN. A fit that leaves some direction of the pose
    unobservable (e.g. collinear keypoints: the rotation about their line) fails too: ``ok``
    requires the Gauss-Newton Hessian ``A`` to be numerically positive definite (every Cholesky
    pivot of the Jacobi-scaled ``A`` above ``sqrt(eps)`` of the dtype), and ``info.cov`` is
    ``A^-1`` from that factor.
    """
    z = as_float(z, "z", ("N", 2))
    dtype = z.dtype
    Q = as_float(Q, "Q", ("N", 2, 2)).astype(dtype)
    X_o = as_float(X_o, "X_o", ("N", 3)).astype(dtype)
    K = as_float(K, "K", (3, 3)).astype(dtype)
    n = z.shape[0]
    same_dim("z", n, "Q", Q.shape[0])
    same_dim("z", n, "X_o", X_o.shape[0])
    choice(robust, "robust", ROBUST_KERNELS)
    if robust != "none":
        finite_positive(robust_scale, "robust_scale", f" (with robust={robust!r})")
    iterations = int_at_least(iterations, "iterations", 0)
    mask = bool_mask(mask, n)
    if init is not None:
        init = as_float(init, "init", (4, 4)).astype(dtype)

    valid = mask & jnp.all(jnp.isfinite(z), -1) & xb.is_covariance2(Q)
    z = jnp.where(valid[:, None], z, 0.0)
    Q = jnp.where(valid[:, None, None], Q, jnp.eye(2, dtype=dtype))
    W, _ = xb.inv2(Q)
    xy = jnp.where(valid[:, None], camera.normalize(K, z), 0.0)

    ts, Cs = _starts(xy, X_o, valid, init, canonical_starts)

    run = lambda t, C: _lm(  # noqa: E731
        t, C, z, W, X_o, K, valid, robust, robust_scale, iterations, min_depth
    )
    t_all, C_all, cost_all, A_all = jax.vmap(run)(ts, Cs)
    cost_all = jnp.where(jnp.isfinite(cost_all), cost_all, jnp.inf)
    best = jnp.argmin(cost_all)
    t, C, cost, A = t_all[best], C_all[best], cost_all[best], A_all[best]
    # Re-orthonormalise (LM composes many small rotations).
    C = so3.exp(so3.log(C))
    return _result(t, C, cost, A, z, W, X_o, K, valid, init, robust, robust_scale, min_depth)


def _starts(xy, X_o, valid, init, canonical_starts: bool):
    """The LM starts ``(ts (S, 3), Cs (S, 3, 3))``: ``init`` (if given), the DLT, the planar
    homography, then (with ``canonical_starts``, or without ``init``) the four canonical ones."""
    t0, C0 = dlt(xy, X_o, valid)
    th, Ch = homography_start(xb.after(xy, C0), xb.after(X_o, C0), valid)
    ts, Cs = jnp.stack([t0, th]), jnp.stack([C0, Ch])
    if canonical_starts or init is None:
        tc, Cc = _canonical_starts(xy, X_o, valid)
        ts = jnp.concatenate([ts, tc])
        Cs = jnp.concatenate([Cs, Cc])
    if init is not None:
        Ci, ti = se3.to_rt(init)
        ts = jnp.concatenate([ti[None], ts])
        Cs = jnp.concatenate([Ci[None], Cs])
    return ts, Cs


def _result(t, C, cost, A, z, W, X_o, K, valid, init, robust, robust_scale, min_depth):
    """The chosen pose ``(t, C)`` (cost ``cost``, Gauss-Newton Hessian ``A``) checked and
    assessed: ``(T_co, PnPInfo)``, ``T_co`` the fallback (``init`` or the identity) unless ok."""
    dtype = t.dtype
    low = xb.cholesky(A + 1e-12 * jnp.eye(6, dtype=dtype))
    li = xb.tril_inverse(low)
    cov = xb.matmul(jnp.swapaxes(li, -1, -2), li)  # xb.spd_inverse, keeping the factor
    n_valid = jnp.sum(valid)
    _, e, _, w = reprojection_cost(t, C, z, W, X_o, K, valid, robust, robust_scale, min_depth)
    rmse = jnp.sqrt(jnp.sum(e * e) / jnp.maximum(n_valid, 1))
    inlier = valid & (w >= 0.5)
    n_inliers = jnp.sum(inlier)
    rmse_in = jnp.sqrt(jnp.sum(jnp.where(inlier[:, None], e * e, 0.0)) / jnp.maximum(n_inliers, 1))
    ok = (
        (n_valid >= 4)
        & _is_well_posed(A, low)
        & jnp.isfinite(cost)
        & jnp.all(jnp.isfinite(t))
        & jnp.all(jnp.isfinite(C))
        & jnp.all(jnp.isfinite(cov))
    )
    fallback = init if init is not None else jnp.eye(4, dtype=dtype)
    T = jnp.where(ok, se3.from_rt(C, t), fallback)
    info = PnPInfo(
        ok=ok,
        n_valid=n_valid,
        cost=jnp.where(ok, cost, jnp.inf),
        rmse_px=jnp.where(ok, rmse, jnp.inf),
        cov=jnp.where(ok, cov, jnp.eye(6, dtype=dtype)),
        weights=w,
        n_inliers=n_inliers,
        rmse_inliers_px=jnp.where(ok & (n_inliers > 0), rmse_in, jnp.inf),
    )
    return T, info
