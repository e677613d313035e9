"""Plain NumPy implementation of one EKF-PBVS step, the peer of the JAX step in bench_step.py.

The same math as ``jaxvs`` (CONVENTIONS.md), written the straightforward way: ``numpy.linalg``
for inverses, Cholesky factors and log-determinants, the keypoints vectorised with ``@`` and
``einsum``, and the velocity Jacobian in closed form. One step is

1. predict, "consistent" propagation: ``R = exp(-w^ dt)``, ``t' = R t - v_p dt``, ``C' = R C``,
   ``P' = F P F^T + G diag(sigma_v^2 I, sigma_w^2 I) G^T`` with ``F = blockdiag(R, R)`` and
   ``G = [[-dt I, (R t)^ J_l(-w dt) dt], [0, -J_l(-w dt) dt]]``;
2. update with N keypoints, information form: ``H_i = J_proj(p_i) [I, -(C X_i)^]``,
   ``P+ = (P^-1 + sum H_i^T Q_i^-1 H_i)^-1``, ``dx = P+ sum H_i^T Q_i^-1 eps_i``,
   ``t+ = t + dx[:3]``, ``C+ = exp(dx[3:]^) C``;
3. PBVS velocity ``v = -lambda [C_cdc^T t_cdc, log(C_cdc)]``, ``T_cdc = T_cdo T_co^-1``;
4. its covariance ``Sigma_v = J P+ J^T`` with the closed-form ``J = d v / d dx``: from
   ``C_cdc^T t_cdc = C C_cdo^T t_cdo - t`` and ``C_cdc = C_cdo C^T``,
   ``J = lambda [[I, a^], [0, J_r^-1(log C_cdc)]]``, ``a = C C_cdo^T t_cdo``;
5. entropy ``h = 0.5 (6 ln(2 pi e) + ln det Sigma_v)`` from ``numpy.linalg.slogdet``.

Every function works in the dtype of its inputs (float32 or float64).
"""

from __future__ import annotations

import math

import numpy as np

LOG_2PIE = math.log(2.0 * math.pi * math.e)


def hat(p):
    """Skew matrix (3, 3) of a 3-vector: ``hat(a) @ b = a x b``."""
    return np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]], dtype=p.dtype)


def so3_exp(phi):
    """Rodrigues' formula."""
    t = np.linalg.norm(phi)
    W = hat(phi)
    eye = np.eye(3, dtype=phi.dtype)
    if t < 1e-4:
        return eye + W + 0.5 * (W @ W)
    return eye + (math.sin(t) / t) * W + ((1.0 - math.cos(t)) / t**2) * (W @ W)


def so3_renormalize(C):
    """``C (3 I - C^T C) / 2``: one Newton step of the polar decomposition (jaxvs.so3.renormalize)."""
    return C @ (1.5 * np.eye(3, dtype=C.dtype) - 0.5 * (C.T @ C))


def so3_left_jacobian(phi):
    """``J_l(phi) = I + (1 - cos t)/t^2 phi^ + (t - sin t)/t^3 phi^2``."""
    t = np.linalg.norm(phi)
    W = hat(phi)
    eye = np.eye(3, dtype=phi.dtype)
    if t < 1e-3:
        return eye + 0.5 * W + (W @ W) / 6.0
    return eye + ((1.0 - math.cos(t)) / t**2) * W + ((t - math.sin(t)) / t**3) * (W @ W)


def so3_right_jacobian_inv(phi):
    """``J_r(phi)^-1 = I + phi^/2 + (1/t^2 - (1 + cos t)/(2 t sin t)) phi^2``."""
    t = np.linalg.norm(phi)
    W = hat(phi)
    eye = np.eye(3, dtype=phi.dtype)
    if t < 1e-3:
        return eye + 0.5 * W + (W @ W) / 12.0
    d = 1.0 / t**2 - (1.0 + math.cos(t)) / (2.0 * t * math.sin(t))
    return eye + 0.5 * W + d * (W @ W)


def so3_log(C):
    """Axis-angle vector of a rotation (angles below pi; arccos of the trace)."""
    cos_t = np.clip(0.5 * (np.trace(C) - 1.0), -1.0, 1.0)
    t = math.acos(cos_t)
    v = 0.5 * np.array([C[2, 1] - C[1, 2], C[0, 2] - C[2, 0], C[1, 0] - C[0, 1]], dtype=C.dtype)
    if t < 1e-4:
        return v
    return (t / math.sin(t)) * v


def predict(t, C, P, v_c, dt, sigma_v, sigma_w):
    """Consistent propagation: ``(t', C', P')``."""
    w_dt = -v_c[3:] * dt
    R = so3_exp(w_dt)
    Jl = so3_left_jacobian(w_dt)
    Rt = R @ t
    t_new = Rt - v_c[:3] * dt
    C_new = so3_renormalize(R @ C)
    Z = np.zeros((3, 3), t.dtype)
    eye = np.eye(3, dtype=t.dtype)
    F = np.block([[R, Z], [Z, R]])
    G = np.block([[-dt * eye, dt * hat(Rt) @ Jl], [Z, -dt * Jl]])
    noise = np.array([sigma_v**2] * 3 + [sigma_w**2] * 3, dtype=t.dtype)
    P_new = F @ P @ F.T + (G * noise) @ G.T
    return t_new, C_new, 0.5 * (P_new + P_new.T)


def update(t, C, P, z, Q, X_o, K):
    """Information-form update with N keypoints: ``(t+, C+, P+)``."""
    CX = X_o @ C.T  # (N, 3)
    p = CX + t
    x, y, iz = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2], 1.0 / p[:, 2]
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    uv = np.stack([fx * x + s * y + cx, fy * y + cy], axis=-1)
    zero = np.zeros_like(iz)
    Jp = np.stack(
        [
            np.stack([fx * iz, s * iz, -(fx * x + s * y) * iz], -1),
            np.stack([zero, fy * iz, -fy * y * iz], -1),
        ],
        axis=-2,
    )  # (N, 2, 3)
    hat_CX = np.stack([hat(c) for c in CX])
    H = np.concatenate([Jp, -Jp @ hat_CX], axis=-1)  # (N, 2, 6)
    eps = z - uv
    W = np.linalg.inv(Q)  # (N, 2, 2)
    WH = W @ H
    A = np.einsum("nki,nkj->ij", H, WH)
    b = np.einsum("nki,nk->i", WH, eps)
    P_post = np.linalg.inv(np.linalg.inv(P) + A)
    P_post = 0.5 * (P_post + P_post.T)
    dx = P_post @ b
    return t + dx[:3], so3_renormalize(so3_exp(dx[3:]) @ C), P_post


def pbvs_velocity(t, C, T_cdo, gain):
    """``-gain [C_cdc^T t_cdc, log(C_cdc)]`` with ``T_cdc = T_cdo T_co^-1``."""
    T_co = np.eye(4, dtype=t.dtype)
    T_co[:3, :3], T_co[:3, 3] = C, t
    T_cdc = T_cdo @ np.linalg.inv(T_co)
    C_cdc, t_cdc = T_cdc[:3, :3], T_cdc[:3, 3]
    return -gain * np.concatenate([C_cdc.T @ t_cdc, so3_log(C_cdc)])


def velocity_jacobian(t, C, T_cdo, gain):
    """Closed-form ``J = d v / d dx = gain [[I, a^], [0, J_r^-1(log C_cdc)]]``, ``a = C C_cdo^T t_cdo``."""
    C_d, t_d = T_cdo[:3, :3], T_cdo[:3, 3]
    a = C @ (C_d.T @ t_d)
    J = np.zeros((6, 6), t.dtype)
    J[:3, :3] = np.eye(3)
    J[:3, 3:] = hat(a)
    J[3:, 3:] = so3_right_jacobian_inv(so3_log(C_d @ C.T))
    return gain * J


def entropy(Sigma):
    """``0.5 ln((2 pi e)^n det Sigma)`` nats; ``+inf`` if Sigma is not positive definite."""
    sign, logdet = np.linalg.slogdet(Sigma)
    if sign <= 0:
        return math.inf
    return 0.5 * (Sigma.shape[-1] * LOG_2PIE + logdet)


def step(t, C, P, v_c, z, Q, X_o, K, T_cdo, *, gain, dt, sigma_v, sigma_w):
    """One perception-control step: ``((t, C, P), v, Sigma_v, h)``."""
    t, C, P = predict(t, C, P, v_c, dt, sigma_v, sigma_w)
    t, C, P = update(t, C, P, z, Q, X_o, K)
    v = pbvs_velocity(t, C, T_cdo, gain)
    J = velocity_jacobian(t, C, T_cdo, gain)
    Sigma_v = J @ P @ J.T
    Sigma_v = 0.5 * (Sigma_v + Sigma_v.T)
    return (t, C, P), v, Sigma_v, entropy(Sigma_v)
