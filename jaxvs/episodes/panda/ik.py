"""Inverse kinematics of the camera pose in pure JAX: damped least squares from several starts,
jittable and vmappable (:func:`solve_ik`)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs.episodes.panda.arm import Q_MAX, Q_MIN, PandaConfig
from jaxvs.episodes.panda.kinematics import _dls, _jacobian_world, _mm, link_frames
from jaxvs.episodes.panda.model import nominal_configuration
from jaxvs.lie import se3, so3

__all__ = ["IKResult", "solve_ik"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class IKResult:
    """``q`` (7,) joint angles, ``pos_err`` (m) and ``rot_err`` (rad) of the camera pose reached,
    ``ok`` both under the configured tolerances (and the joints inside their limits)."""

    q: jax.Array
    pos_err: jax.Array
    rot_err: jax.Array
    ok: jax.Array


def _pose_error(q, C_t, p_t, cfg):
    _, _, C, p = link_frames(q, cfg)
    return p_t - p, so3.log(_mm(C_t, C.T))


def _ik_single(q0, C_t, p_t, cfg, iterations):
    dtype = q0.dtype
    m = cfg.limit_margin
    lo = jnp.asarray(Q_MIN, dtype) + m
    hi = jnp.asarray(Q_MAX, dtype) - m
    lam2 = cfg.ik_damping**2

    def body(q, _):
        J, C, p = _jacobian_world(q, cfg)
        e = jnp.concatenate([p_t - p, so3.log(_mm(C_t, C.T))])
        err = jnp.sqrt(jnp.sum(e * e))
        # Damping that fades with the error (Levenberg-Marquardt-like), steps capped at 0.3 rad.
        dq = _dls(J, e, lam2 * jnp.minimum(err, 1.0) + 1e-10)
        dq = dq / jnp.maximum(jnp.max(jnp.abs(dq)) / 0.3, 1.0)
        return jnp.clip(q + dq, lo, hi), None

    q, _ = jax.lax.scan(body, q0, None, length=iterations)
    e_p, e_r = _pose_error(q, C_t, p_t, cfg)
    return q, jnp.linalg.norm(e_p), jnp.linalg.norm(e_r)


def _seeds(cfg: PandaConfig, dtype):
    """IK starting configurations (S, 7): the nominal one and wrist/elbow variants."""
    q = nominal_configuration(cfg)
    seeds = [q.copy()]
    for dq7 in (-1.2, 1.2):
        s = q.copy()
        s[6] = np.clip(s[6] + dq7, Q_MIN[6] + 0.1, Q_MAX[6] - 0.1)
        seeds.append(s)
    s = q.copy()
    s[5] = np.clip(s[5] + 0.6, Q_MIN[5] + 0.1, Q_MAX[5] - 0.1)
    seeds.append(s)
    return jnp.asarray(np.stack(seeds), dtype)


@xb.full_precision
def solve_ik(
    T_wc,
    cfg: PandaConfig = PandaConfig(),  # noqa: B008 (frozen)
    q_init=None,
    iterations: int | None = None,
):
    """Joint angles whose camera pose is ``T_wc`` (4, 4), by damped least squares from several
    starts (jittable, vmappable; fixed iteration count).

    Each start runs ``iterations`` DLS steps on the world-frame pose error
    ``[p_t - p, log(C_t C^T)]`` with the joints projected inside their limits (minus the margin);
    the start with the smallest residual wins. Returns an :class:`IKResult`.

    Args:
      T_wc: target camera pose in the world (ours: x right, y down, z forward).
      q_init: starting configurations (S, 7) or (7,); None: the nominal configuration and
        three wrist/elbow variants.
    """
    T_wc = jnp.asarray(T_wc)
    dtype = T_wc.dtype
    C_t, p_t = se3.to_rt(T_wc)
    iterations = cfg.ik_iterations if iterations is None else iterations
    seeds = _seeds(cfg, dtype) if q_init is None else jnp.asarray(q_init, dtype).reshape(-1, 7)
    qs, pe, re = jax.vmap(lambda s: _ik_single(s, C_t, p_t, cfg, iterations))(seeds)
    score = pe + 0.1 * re
    best = jnp.argmin(score)
    q, pos_err, rot_err = qs[best], pe[best], re[best]
    inside = jnp.all((q >= Q_MIN) & (q <= Q_MAX))
    ok = (pos_err < cfg.ik_tol_pos) & (rot_err < cfg.ik_tol_rot) & inside
    return IKResult(q=q, pos_err=pos_err, rot_err=rot_err, ok=ok)
