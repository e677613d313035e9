"""Pure-JAX kinematics of the arm: forward kinematics (:func:`link_frames`,
:func:`camera_pose`), the camera-frame Jacobian (:func:`camera_jacobian`), the twist-to-joint
velocity map with limit avoidance (:func:`joint_velocity`) and the object's pose on the table
(:func:`object_pose`)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs.episodes.panda.arm import (
    FLANGE_D,
    Q_MAX,
    Q_MIN,
    QDOT_MAX,
    PandaConfig,
    _joint_offsets,
    _mount,
    _rotz,
)
from jaxvs.lie import se3

__all__ = ["link_frames", "camera_pose", "camera_jacobian", "joint_velocity", "object_pose"]


def _consts(dtype):
    offsets = _joint_offsets()
    t = jnp.asarray(np.stack([o[0] for o in offsets]), dtype)
    C = jnp.asarray(np.stack([o[1] for o in offsets]), dtype)
    return t, C


def _mm(a, b):
    return xb.matmul(a, b)


def _mv(a, x):
    return xb.matvec(a, x)


@xb.full_precision
def link_frames(q, cfg: PandaConfig = PandaConfig()):  # noqa: B008 (frozen)
    """World frames of the 7 joints and of our camera at joint angles ``q`` (7,).

    Returns ``(C_j (7, 3, 3), p_j (7, 3), C_wc (3, 3), p_wc (3,))``: joint ``i``'s rotation axis is
    ``C_j[i, :, 2]`` through ``p_j[i]``.
    """
    q = jnp.asarray(q)
    dtype = q.dtype if jnp.issubdtype(q.dtype, jnp.floating) else jnp.float32
    q = q.astype(dtype)
    t_off, C_off = _consts(dtype)
    C_fc, t_fc = (jnp.asarray(x, dtype) for x in _mount(cfg))
    C = jnp.eye(3, dtype=dtype)
    p = jnp.asarray(cfg.base_pos, dtype)
    Cs, ps = [], []
    for i in range(7):
        p = p + _mv(C, t_off[i])
        c, s = jnp.cos(q[i]), jnp.sin(q[i])
        z, o = jnp.zeros_like(c), jnp.ones_like(c)
        Rz = jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])
        C = _mm(C, _mm(C_off[i], Rz))
        Cs.append(C)
        ps.append(p)
    p_f = p + C[:, 2] * FLANGE_D
    return jnp.stack(Cs), jnp.stack(ps), _mm(C, C_fc), p_f + _mv(C, t_fc)


@xb.full_precision
def camera_pose(q, cfg: PandaConfig = PandaConfig()):  # noqa: B008 (frozen)
    """``T_wc`` (4, 4): our camera frame (x right, y down, z forward) in the world at ``q`` (7,)."""
    _, _, C_wc, p_wc = link_frames(q, cfg)
    return se3.from_rt(C_wc, p_wc)


def _jacobian_world(q, cfg):
    """World-frame Jacobian (6, 7) ``[d p_wc; omega_w]`` at ``q`` and the camera frame."""
    Cj, pj, C_wc, p_wc = link_frames(q, cfg)
    z = Cj[:, :, 2]
    Jp = jnp.cross(z, p_wc[None, :] - pj)
    return jnp.concatenate([Jp.T, z.T], axis=0), C_wc, p_wc


@xb.full_precision
def camera_jacobian(q, cfg: PandaConfig = PandaConfig()):  # noqa: B008 (frozen)
    """Camera-frame (body) Jacobian ``J_c`` (6, 7): ``v_c = J_c qdot`` with ``v_c = [v_p, w]``
    the camera's twist in its own frame (the convention of :func:`jaxvs.worlds.free_camera`).

    ``J_c = blockdiag(C_wc^T, C_wc^T) [z_i x (p_c - p_i); z_i]`` over the joints' world axes
    ``z_i`` through ``p_i``.
    """
    J, C_wc, _ = _jacobian_world(q, cfg)
    Ct = C_wc.T
    return jnp.concatenate([_mm(Ct, J[:3]), _mm(Ct, J[3:])], axis=0)


def _dls(J, e, lam2, cols=None):
    """``J^T (J J^T + lam2 I)^-1 e`` with optional column mask (7,) (masked joints get 0)."""
    if cols is not None:
        J = J * cols[None, :]
    A = _mm(J, J.T) + lam2 * jnp.eye(6, dtype=J.dtype)
    return _mv(J.T, _mv(xb.spd_inverse(A), e))


@xb.full_precision
def joint_velocity(
    q,
    v_c,
    cfg: PandaConfig = PandaConfig(),  # noqa: B008 (frozen)
    horizon: float | None = None,
):
    """Joint velocity command (7,) for the camera twist ``v_c`` (6,) (camera frame) at ``q`` (7,).

    1. Damped least squares ``u = J_c^T (J_c J_c^T + lambda^2 I)^-1 v_c`` (:func:`camera_jacobian`).
    2. Joint-limit avoidance: each joint's command is bounded to
       ``[(q_min + m - q) / h, (q_max - m - q) / h]`` (margin ``m``, horizon ``h``), clipped to the
       velocity limits. Joints whose command exceeds a bound tighter than its velocity limit are
       held at that bound and the remaining twist is re-solved with the other joints.
    3. Velocity limits: the command is scaled uniformly (its direction kept) so that
       ``|u_i| <= velocity_fraction qdot_max_i``, then clipped to the bounds of step 2.

    With a first-order actuation lag ``tau``, a horizon ``h >= 4 tau`` makes the approach to
    a limit critically damped or slower: the joint does not overshoot ``q_max - m``.
    """
    q = jnp.asarray(q)
    dtype = q.dtype
    v_c = jnp.asarray(v_c, dtype)
    if horizon is None:
        horizon = cfg.limit_horizon if cfg.limit_horizon is not None else 4.0 * cfg.lag
    lo_q, hi_q = jnp.asarray(Q_MIN, dtype), jnp.asarray(Q_MAX, dtype)
    vmax = jnp.asarray(QDOT_MAX * cfg.velocity_fraction, dtype)
    m = cfg.limit_margin
    upper = jnp.clip((hi_q - m - q) / horizon, -vmax, vmax)
    lower = jnp.clip((lo_q + m - q) / horizon, -vmax, vmax)
    J = camera_jacobian(q, cfg)
    lam2 = cfg.damping**2
    u = _dls(J, v_c, lam2)
    sat = ((u > upper) & (upper < vmax)) | ((u < lower) & (lower > -vmax))
    u_sat = jnp.where(sat, jnp.clip(u, lower, upper), 0.0)
    free = (~sat).astype(dtype)
    u_free = _dls(J, v_c - _mv(J, u_sat), lam2, free)
    u = jnp.where(sat, u_sat, u_free)
    ratio = jnp.max(jnp.abs(u) / vmax)
    u = u / jnp.maximum(ratio, 1.0)
    return jnp.clip(u, lower, upper)


@xb.full_precision
def object_pose(cfg: PandaConfig = PandaConfig(), dtype=jnp.float32):  # noqa: B008 (frozen)
    """``T_wo`` (4, 4): the object on the table (z up), from ``object_pos`` and ``object_yaw``."""
    return se3.from_rt(
        jnp.asarray(_rotz(cfg.object_yaw), dtype), jnp.asarray(cfg.object_pos, dtype)
    )
