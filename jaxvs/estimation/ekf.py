"""Keypoint EKF on SE(3) (paper Section IV, with the corrections of CONVENTIONS.md).

State: the object pose in the camera frame, ``t = t_co`` (3,), ``C = C_co`` (3, 3), and the
covariance ``P`` (6, 6) of the error state ``dx = [dt, dphi]`` (translation first) injected as a
left perturbation::

    t = t_check + dt,    C = exp(dphi^) C_check.

Motion model (the camera moves with the commanded twist ``v_c = [v_p, w]``, camera frame, m/s and
rad/s, for ``dt`` seconds; the object is static)::

    R = exp(-w^ dt),    t' = R t - v_p dt,    C' = R C.

Measurement: ``u_i = project(K, C X_i + t)`` for model keypoints ``X_i`` (N, 3) in metres, each
measured with a 2x2 pixel covariance ``Q_i``; ``H_i = d u_i / d dx`` (the standard sign: the
paper's ``-dh/d dx`` moves the estimate away from the measurement).

Two propagations are offered:

- ``"consistent"`` (default): ``F = blockdiag(R, R)``, the exact Jacobian of the motion model for
  the left-perturbation error state, and the velocity noise ``n = [n_v, n_w]`` (standard
  deviations ``sigma_v`` m/s, ``sigma_w`` rad/s, held over the step) entering through
  ``G = d x' / d n = [[-dt I, (R t)^ J_l(-w dt) dt], [0, -J_l(-w dt) dt]]``, so that
  ``P' = F P F^T + G diag(sigma_v^2 I, sigma_w^2 I) G^T``.
- ``"paper"``: the paper's literal Eqs. (7)-(11): ``F = blockdiag(R, J_r^-1(log(R C)))`` and
  ``P' = F P F^T + diag(sigma_v^2 I, sigma_w^2 I) dt`` (``G = I``; the sigmas squared, as
  CONVENTIONS.md says, and the noise scaled by ``dt`` as the paper writes it).

The update is computed in square-root information form: ``P+ = (P^-1 + H^T W H)^-1`` with
``W = Q^-1`` block-diagonal, evaluated as ``B B^T`` from Cholesky factors (see :func:`update`).
Algebraically it is the Joseph-form posterior for independent keypoints; it is symmetric
positive semi-definite by construction and costs 6x6 instead of (2N)x(2N) factorisations.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs._checks import (
    as_float,
    bool_mask,
    choice,
    concrete_values,
    int_at_least,
    real_scalar,
    same_dim,
)
from jaxvs.lie import se3, so3
from jaxvs.sensing import camera

__all__ = [
    "EKFState",
    "init",
    "predict",
    "update",
    "pose",
    "retract",
    "motion_model",
    "transition_jacobians",
    "measurement_jacobian",
    "error",
    "nees",
    "chi2_2dof",
]

Propagation = Literal["consistent", "paper"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EKFState:
    """Filter state (a pytree): ``t`` (3,) m, ``C`` (3, 3), ``P`` (6, 6) over ``[dt, dphi]``."""

    t: jax.Array
    C: jax.Array
    P: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class UpdateInfo:
    """What an update did (a pytree).

    Attributes:
      nis: normalised innovation squared ``eps^T S^-1 eps`` over the used keypoints, at the prior
        (``chi^2`` with ``2 n_used`` dof when the filter is consistent); 0 if none was used.
      n_used: keypoints that entered the update.
      n_masked: keypoints excluded by the caller's ``mask``.
      n_invalid: keypoints excluded for a non-finite pixel or covariance, a covariance that is not
        symmetric positive definite (``jaxvs.xb.is_covariance2``: symmetric to 1e-5 of its
        trace), or a predicted point at or behind the camera (``Z <= min_depth``).
      n_gated: valid keypoints rejected by the Mahalanobis gate.
      used: (N,) bool, which keypoints entered the update.
      mahalanobis: (N,) squared Mahalanobis distance of each innovation under ``S_i`` (0 where invalid).
      applied: the posterior was applied (False: predict-only, no keypoint or a failed factorisation).
    """

    nis: jax.Array
    n_used: jax.Array
    n_masked: jax.Array
    n_invalid: jax.Array
    n_gated: jax.Array
    used: jax.Array
    mahalanobis: jax.Array
    applied: jax.Array


@xb.full_precision
def chi2_2dof(probability: float) -> float:
    """Quantile of the chi-square distribution with 2 dof: ``-2 ln(1 - p)`` (p=0.99 -> 9.21)."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"gate probability must be in (0, 1), got {probability}")
    import math

    return -2.0 * math.log1p(-probability)


def _check_state(state: EKFState) -> EKFState:
    if not isinstance(state, EKFState):
        raise ValueError(f"state must be an EKFState, got {type(state).__name__}")
    t = as_float(state.t, "state.t", (3,))
    C = as_float(state.C, "state.C", (3, 3))
    P = as_float(state.P, "state.P", (6, 6))
    return EKFState(t=t, C=C.astype(t.dtype), P=P.astype(t.dtype))


def _is_positive_definite(P) -> bool:
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True


def _check_tC(t, C):
    return as_float(t, "t", (3,)), as_float(C, "C", (3, 3))


@xb.full_precision
def init(T_co, P0) -> EKFState:
    """Filter state from an initial pose ``T_co`` (4, 4) and covariance ``P0`` (6, 6) or its diagonal (6,)."""
    T_co = as_float(T_co, "T_co", (4, 4))
    P0 = jnp.asarray(P0)
    if P0.ndim == 1:
        P0 = jnp.diag(as_float(P0, "P0", (6,)))
    P0 = as_float(P0, "P0", (6, 6)).astype(T_co.dtype)
    P_np = concrete_values(P0, "P0")
    if P_np is not None and not (
        np.all(np.isfinite(P_np)) and _is_positive_definite(0.5 * (P_np + P_np.T))
    ):
        raise ValueError(
            "P0 must be symmetric positive definite (the update factors P with a Cholesky; "
            f"a zero or negative variance never lets a keypoint in), got diagonal {np.diag(P_np)}"
        )
    C, t = se3.to_rt(T_co)
    return EKFState(t=t, C=C, P=xb.symmetrize(P0))


@xb.full_precision
def pose(state: EKFState):
    """The estimate ``T_co`` (4, 4) (or (..., 4, 4) of a batched state)."""
    if not isinstance(state, EKFState):
        raise ValueError(f"state must be an EKFState, got {type(state).__name__}")
    return se3.from_rt(state.C, state.t)


@xb.full_precision
def retract(t, C, dx):
    """Inject an error state ``dx`` (6,): ``(t + dx[:3], exp(dx[3:]^) C)``."""
    t, C = _check_tC(t, C)
    dx = as_float(dx, "dx", (6,))
    return t + dx[:3], so3.exp(dx[3:]) @ C


@xb.full_precision
def error(T_true, state: EKFState):
    """Error state ``[t_true - t, log(C_true C^T)]`` (6,) of the estimate against the truth."""
    T_true = as_float(T_true, "T_true", (4, 4))
    state = _check_state(state)
    C_true, t_true = se3.to_rt(T_true)
    return jnp.concatenate([t_true - state.t, so3.log(C_true @ state.C.T)])


@xb.full_precision
def nees(T_true, state: EKFState):
    """Normalised estimation error squared ``e^T P^-1 e`` (chi-square, 6 dof, when consistent)."""
    e = error(T_true, state)
    return e @ xb.matvec(xb.spd_inverse(state.P), e)


@xb.full_precision
def motion_model(t, C, v_c, dt, noise=None):
    """Constant-velocity motion of the object pose seen from a moving camera.

    ``t' = exp(-(w+n_w)^ dt) t - (v_p+n_v) dt``, ``C' = exp(-(w+n_w)^ dt) C`` with
    ``v_c = [v_p, w]`` (6,) and an optional velocity noise ``noise`` (6,) (m/s, rad/s).
    """
    t, C = _check_tC(t, C)
    v_c = as_float(v_c, "v_c", (6,))
    dt = real_scalar(dt, "dt", t.dtype)
    if noise is not None:
        v_c = v_c + as_float(noise, "noise", (6,))
    R = so3.exp(-v_c[3:] * dt)
    return R @ t - v_c[:3] * dt, R @ C


@xb.full_precision
def transition_jacobians(t, C, v_c, dt, propagation: Propagation = "consistent"):
    """``(F, G)`` (6, 6) each: error-state transition and velocity-noise Jacobians.

    ``"consistent"``: ``F = blockdiag(R, R)``,
    ``G = [[-dt I, (R t)^ J_l(-w dt) dt], [0, -J_l(-w dt) dt]]`` (exact for the left perturbation).
    ``"paper"``: ``F = blockdiag(R, J_r^-1(log(R C)))``, ``G = I`` (Eqs. 7-11 taken literally).
    """
    choice(propagation, "propagation", ("consistent", "paper"))
    t, C = _check_tC(t, C)
    v_c = as_float(v_c, "v_c", (6,))
    dtype = t.dtype
    dt = real_scalar(dt, "dt", dtype)
    wdt = -v_c[3:] * dt
    R = so3.exp(wdt)
    Z = jnp.zeros((3, 3), dtype)
    eye = jnp.eye(3, dtype=dtype)
    if propagation == "consistent":
        F = jnp.block([[R, Z], [Z, R]])
        Jl = so3.left_jacobian(wdt)
        G = jnp.block([[-dt * eye, dt * so3.hat(R @ t) @ Jl], [Z, -dt * Jl]])
    else:
        F = jnp.block([[R, Z], [Z, so3.right_jacobian_inv(so3.log(R @ C))]])
        G = jnp.eye(6, dtype=dtype)
    return F, G


def _noise_sigma(sigma, name, dtype):
    sigma = jnp.asarray(sigma)
    if sigma.shape not in ((), (3,)):
        raise ValueError(f"{name} must be a scalar or have shape (3,), got {tuple(sigma.shape)}")
    return sigma.astype(dtype)


@xb.full_precision
def predict(
    state: EKFState,
    v_c,
    dt,
    sigma_v,
    sigma_w,
    propagation: Propagation = "consistent",
) -> EKFState:
    """Propagate the state with the commanded camera twist ``v_c`` (6,) over ``dt`` seconds.

    Args:
      state: current estimate.
      v_c: camera twist ``[v_p, w]`` (6,), m/s and rad/s, camera frame (the last command).
      dt: step length, s.
      sigma_v: standard deviation of the translational velocity noise, m/s (squared here): a
        scalar, or (3,) per camera axis.
      sigma_w: standard deviation of the angular velocity noise, rad/s (squared here): a scalar,
        or (3,) per camera axis.
      propagation: ``"consistent"`` (exact Jacobians, default) or ``"paper"`` (Eqs. 7-11).

    The predicted ``C`` is pulled back onto SO(3) (:func:`jaxvs.so3.renormalize`), as is the
    corrected one in :func:`update`: a filter that runs without end keeps an orthonormal ``C``.
    """
    state = _check_state(state)
    dtype = state.t.dtype
    v_c = as_float(v_c, "v_c", (6,)).astype(dtype)
    dt = real_scalar(dt, "dt", dtype)
    sv2 = jnp.square(_noise_sigma(sigma_v, "sigma_v", dtype))
    sw2 = jnp.square(_noise_sigma(sigma_w, "sigma_w", dtype))
    F, G = transition_jacobians(state.t, state.C, v_c, dt, propagation)
    t, C = motion_model(state.t, state.C, v_c, dt)
    C = so3.renormalize(C)
    noise_var = jnp.concatenate([jnp.full((3,), sv2, dtype), jnp.full((3,), sw2, dtype)])
    if propagation == "consistent":
        Qd = xb.matmul(G * noise_var[None, :], G.T)
    else:
        Qd = jnp.diag(noise_var * dt)
    P = xb.sandwich(F, state.P) + xb.symmetrize(Qd)
    return EKFState(t=t, C=C, P=P)


@xb.full_precision
def measurement_jacobian(t, C, X_o, K):
    """Predicted pixels ``(N, 2)``, camera-frame points ``(N, 3)`` and ``H = du/d dx`` ``(N, 2, 6)``.

    ``H_i = J_proj(p_i) [I, -(C X_i)^]`` with ``p_i = C X_i + t``: a left perturbation moves
    ``p_i`` by ``dt + dphi x (C X_i)``.
    """
    t, C = _check_tC(t, C)
    X_o = as_float(X_o, "X_o", ("N", 3))
    K = as_float(K, "K", (3, 3))
    CX = xb.matvec(C[None], X_o)  # (N, 3)
    p_c = CX + t
    uv = camera.project(K, p_c)
    J = camera.project_jacobian(K, p_c)  # (N, 2, 3)
    H = jnp.concatenate([J, -xb.matmul(J, so3.hat(CX))], axis=-1)
    return uv, p_c, H


def _quad(M, e):
    """``e_i^T M_i e_i`` for (N, 2, 2) matrices and (N, 2) vectors."""
    return xb.small_sum(e[:, :, None] * M * e[:, None, :], (1, 2))


def _valid_keypoints(z, Q, p_c, mask, min_depth):
    """Keypoints that may enter an update, and why the others may not."""
    measured = xb.small_all(jnp.isfinite(z), -1) & xb.is_covariance2(Q)
    in_front = p_c[:, 2] > min_depth
    valid = measured & in_front & xb.small_all(jnp.isfinite(p_c), -1)
    return mask & valid, xb.small_sum(~mask), xb.small_sum(mask & ~valid)


def _prior_residual_jacobian(e_rot):
    """(6, 6) ``d e / d dx`` of the prior residual ``e = [t - t_prior, log(C C_prior^T)]``
    under the left perturbation ``t + dt, exp(dphi^) C``: ``diag(I, J_l^-1(e_rot))``."""
    eye, zero = jnp.eye(3, dtype=e_rot.dtype), jnp.zeros((3, 3), e_rot.dtype)
    return jnp.block([[eye, zero], [zero, so3.left_jacobian_inv(e_rot)]])


@xb.full_precision
def update(
    state: EKFState,
    z,
    Q,
    X_o,
    K,
    mask=None,
    *,
    gate: float | None = None,
    iterations: int = 1,
    min_depth: float = 1e-3,
) -> tuple[EKFState, UpdateInfo]:
    """Correct the state with N measured keypoints.

    Args:
      state: predicted state.
      z: measured pixels ``(N, 2)``.
      Q: pixel covariances ``(N, 2, 2)``, px^2.
      X_o: model keypoints ``(N, 3)``, object frame, m.
      K: intrinsics ``(3, 3)``.
      mask: ``(N,)`` bool, False for missing keypoints (default: all present).
      gate: if set, a chi-square probability (e.g. 0.99): keypoints whose innovation has a squared
        Mahalanobis distance ``eps_i^T (H_i P H_i^T + Q_i)^-1 eps_i`` above the 2-dof quantile are
        rejected (occlusions, mis-detections). ``None`` (the paper): every valid keypoint is used.
      iterations: 1 is the EKF; more is the iterated EKF (Gauss-Newton on the MAP cost,
        relinearised at each iterate; static count).
      min_depth: predicted points with ``Z <= min_depth`` (m) are excluded.

    Returns:
      ``(state, info)``; with no usable keypoint the state is returned unchanged (predict-only)
      and ``info.applied`` is False. Non-finite inputs never reach the state. The corrected
      ``C`` is pulled back onto SO(3) (:func:`jaxvs.so3.renormalize`).
    """
    state, z, Q, X_o, K, mask = _update_inputs(state, z, Q, X_o, K, mask)
    dtype = state.t.dtype
    iterations = int_at_least(iterations, "iterations", 1)
    gate_d2 = None if gate is None else chi2_2dof(gate)

    uv, p_c, H = measurement_jacobian(state.t, state.C, X_o, K)
    valid, n_masked, n_invalid = _valid_keypoints(z, Q, p_c, mask, min_depth)
    zero2, z_s, Q_s, eps, H = _masked(z, Q, uv, H, valid)
    maha, used, n_gated, W = _gate(H, state.P, Q_s, eps, valid, gate_d2)

    # Square-root information form: with P = L L^T and M = I + L^T A L = Lm Lm^T (M >= I, so
    # well conditioned), P+ = (P^-1 + A)^-1 = L M^-1 L^T = B B^T with B = L Lm^-T: symmetric
    # positive semi-definite by construction, no inverse of P itself.
    L = xb.cholesky(state.P)
    eye6 = jnp.eye(6, dtype=dtype)
    A, b = _normal_equations(W, H, eps)
    P_post = _posterior(L, A, eye6)
    dx = xb.matvec(P_post, b)
    nis = xb.small_sum(_quad(W, eps)) - b @ dx
    t_new, C_new = retract(state.t, state.C, dx)
    if iterations > 1:
        t_new, C_new, P_post = _iterate(
            state, t_new, C_new, P_post, L, W, used, z_s, zero2, X_o, K, iterations
        )
    return _result(state, t_new, C_new, P_post, nis, used, n_masked, n_invalid, n_gated, maha)


def _update_inputs(state, z, Q, X_o, K, mask):
    """:func:`update`'s arguments checked and in the state's dtype (``mask`` (N,) bool)."""
    state = _check_state(state)
    dtype = state.t.dtype
    z = as_float(z, "z", ("N", 2)).astype(dtype)
    Q = as_float(Q, "Q", ("N", 2, 2)).astype(dtype)
    X_o = as_float(X_o, "X_o", ("N", 3)).astype(dtype)
    K = as_float(K, "K", (3, 3)).astype(dtype)
    n = z.shape[0]
    same_dim("z", n, "Q", Q.shape[0])
    same_dim("z", n, "X_o", X_o.shape[0])
    mask = bool_mask(mask, n)
    return state, z, Q, X_o, K, mask


def _masked(z, Q, uv, H, valid):
    """Harmless values where a keypoint is not ``valid`` (N,): ``(zero2 (N, 2), z_s (N, 2), Q_s
    (N, 2, 2), eps (N, 2), H (N, 2, 6))``, the innovation ``eps = z - uv`` and ``H`` zero there,
    ``Q_s`` the identity."""
    zero2 = jnp.zeros_like(z)
    eye2 = jnp.broadcast_to(jnp.eye(2, dtype=z.dtype), Q.shape)
    z_s = jnp.where(valid[:, None], z, zero2)
    Q_s = jnp.where(valid[:, None, None], Q, eye2)
    eps = xb.materialize(jnp.where(valid[:, None], z_s - uv, zero2))
    H = xb.materialize(jnp.where(valid[:, None, None], H, 0.0))
    return zero2, z_s, Q_s, eps, H


def _gate(H, P, Q_s, eps, valid, gate_d2):
    """The Mahalanobis gate: ``(maha (N,), used (N,), n_gated, W (N, 2, 2))``, ``W = Q^-1`` of the
    used keypoints (zero for the others); every valid keypoint is used when ``gate_d2`` is None."""
    # Per-keypoint innovation covariance S_i = H_i P H_i^T + Q_i and Mahalanobis distance.
    S = xb.matmul(xb.matmul(H, P[None]), jnp.swapaxes(H, -1, -2)) + Q_s
    S_inv, _ = xb.inv2(S)
    maha = jnp.where(valid, _quad(S_inv, eps), 0.0)
    if gate_d2 is None:
        used = valid
    else:
        used = valid & (maha <= gate_d2)
    n_gated = xb.small_sum(valid & ~used)
    W, _ = xb.inv2(Q_s)
    W = xb.materialize(jnp.where(used[:, None, None], W, 0.0))
    return maha, used, n_gated, W


def _posterior(L, A, eye6):
    """``(P^-1 + A)^-1`` (6, 6) as ``B B^T`` from ``P = L L^T`` (see :func:`update`)."""
    M = eye6 + xb.matmul(xb.matmul(L.T, A), L)
    B = xb.matmul(L, xb.tril_inverse(xb.cholesky(M)).T)
    return xb.matmul(B, B.T)


def _normal_equations(W, H, eps):
    """``(H^T W H (6, 6), H^T W eps (6,))`` summed over the keypoints."""
    WH = xb.matmul(W, H)  # (N, 2, 6)
    A = (H[:, :, :, None] * WH[:, :, None, :]).sum((0, 1))  # H^T W H
    b = (WH * eps[:, :, None]).sum((0, 1))  # H^T W eps
    return A, b


def _iterate(state, t_new, C_new, P_post, L, W, used, z_s, zero2, X_o, K, iterations):
    """The iterated EKF's ``iterations - 1`` further Gauss-Newton steps from ``(t_new, C_new)``:
    ``(t, C, P_post)``."""
    L_inv = xb.tril_inverse(L)
    P_inv = xb.matmul(L_inv.T, L_inv)
    for _ in range(iterations - 1):
        # Gauss-Newton on the MAP cost |z - h(x)|^2_W + e(x)^T P^-1 e(x) about the iterate x_j,
        # with e(x) = [t - t_prior, log(C C_prior^T)] and de/d(dx) = J = diag(I, J_l^-1(e_rot))
        # for the left perturbation: (H^T W H + J^T P^-1 J) step = H^T W eps - J^T P^-1 e.
        uv_j, _, H_j = measurement_jacobian(t_new, C_new, X_o, K)
        H_j = jnp.where(used[:, None, None], H_j, 0.0)
        eps_j = jnp.where(used[:, None], z_s - uv_j, zero2)
        A_j, b_j = _normal_equations(W, H_j, eps_j)
        e_prior = jnp.concatenate([t_new - state.t, so3.log(C_new @ state.C.T)])
        J = _prior_residual_jacobian(e_prior[3:])
        JtP = xb.matmul(J.T, P_inv)
        P_post = xb.spd_inverse(xb.symmetrize(A_j + xb.matmul(JtP, J)))
        step = xb.matvec(P_post, b_j - xb.matvec(JtP, e_prior))
        t_new, C_new = retract(t_new, C_new, step)
    return t_new, C_new, P_post


def _result(state, t_new, C_new, P_post, nis, used, n_masked, n_invalid, n_gated, maha):
    """The corrected state and its :class:`UpdateInfo`; the state unchanged unless applied."""
    C_new = so3.renormalize(C_new)  # onto SO(3) again (float32 drifts off it in ~1e4 cycles)
    n_used = xb.small_sum(used)
    finite = (
        xb.small_all(jnp.isfinite(P_post))
        & xb.small_all(jnp.isfinite(t_new))
        & xb.small_all(jnp.isfinite(C_new))
    )
    applied = (n_used > 0) & finite
    new = EKFState(
        t=jnp.where(applied, t_new, state.t),
        C=jnp.where(applied, C_new, state.C),
        P=jnp.where(applied, xb.symmetrize(P_post), state.P),
    )
    info = UpdateInfo(
        nis=jnp.where(applied, nis, 0.0),
        n_used=jnp.where(applied, n_used, 0),
        n_masked=n_masked,
        n_invalid=n_invalid,
        n_gated=n_gated,
        used=used & applied,
        mahalanobis=maha,
        applied=applied,
    )
    return new, info
