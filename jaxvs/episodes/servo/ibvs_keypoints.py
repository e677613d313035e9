"""IBVS on the keypoints (the paper's IBVS+PVNet baseline), with ViSP's three interaction
matrices."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs._checks import choice, finite_positive
from jaxvs.control import ibvs
from jaxvs.episodes.servo.controller import Controller, Extras
from jaxvs.episodes.servo.pnp_pbvs import (
    PnPControllerState,
    pnp_init,
    pnp_prior,
    pnp_teacher,
    pnp_track,
)
from jaxvs.estimation import pnp

__all__ = ["ibvs_controller"]


@xb.full_precision
def ibvs_controller(
    X_o,
    K,
    *,
    gain: float = 1.0,
    mode: ibvs.Mode = "current",
    robust: pnp.Robust = "none",
    warm_start: bool = True,
) -> Controller:
    """IBVS on the keypoints (the paper's IBVS+PVNet baseline), ViSP's three interaction matrices.

    ``s*`` projects the model keypoints with ``T_cdo``; the current depths (modes ``"current"``
    and ``"mean"``) come from the per-frame PnP pose, the desired ones from ``T_cdo``.

    ``prior`` (:attr:`jaxvs.servo.Controller.prior`): as :func:`jaxvs.servo.pbvs_controller`'s,
    the latest frame's PnP pose and covariance (:func:`jaxvs.episodes.servo.pnp_pbvs.pnp_prior`);
    mode ``"desired"`` runs no PnP after the first frame and so has no prediction (``ok``
    False).
    """
    choice(mode, "mode", ibvs.MODES)
    finite_positive(gain, "gain")
    X_o = jnp.asarray(X_o)
    K = jnp.asarray(K, X_o.dtype)
    first = pnp_init(X_o, K, robust)
    track = pnp_track(X_o, K, robust, warm_start)
    need_depth = mode != "desired"

    def init(T_cdo, meas):
        T_cdo = jnp.asarray(T_cdo, X_o.dtype)
        uv_star, Z_star = ibvs.desired_pixels(T_cdo, X_o, K)
        T, info = first(meas)
        ok = info.ok if need_depth else jnp.zeros((), bool)
        return PnPControllerState(
            T_prev=T, T_cdo=T_cdo, aux=(uv_star, Z_star), pose_ok=ok, P=info.cov
        )

    def step(cs: PnPControllerState, meas):
        uv_star, Z_star = cs.aux
        if need_depth:
            T, pinfo = track(cs.T_prev, meas)
            Z = ibvs.depths(T, X_o)
            T_keep = jnp.where(pinfo.ok, T, cs.T_prev)
            depth_ok, pose_ok, P = pinfo.ok, pinfo.ok, pinfo.cov
        else:
            T, T_keep, Z, depth_ok = cs.T_prev, cs.T_prev, Z_star, jnp.array(True)
            pose_ok, P = cs.pose_ok, cs.P  # no PnP: no prediction (init's pose_ok is False)
        v, info = ibvs.velocity_pixels(meas.z, uv_star, Z, Z_star, K, gain, mode, meas.mask)
        ok = info.ok & depth_ok
        v = jnp.where(ok, v, 0.0)
        zero6 = jnp.zeros((6, 6), X_o.dtype)
        extras = Extras(
            Sigma_v=zero6,
            entropy=jnp.zeros((), X_o.dtype),
            scale=jnp.ones((), X_o.dtype),
            T_co_est=T,
            ok=ok,
            n_used=info.n_used,
        )
        new = dataclasses.replace(cs, T_prev=T_keep, pose_ok=pose_ok, P=P)
        return new, v, extras

    teach = pnp_teacher(X_o, K, robust)
    return Controller(init=init, step=step, teach=teach, prior=pnp_prior)
