"""Servo strategies on a per-frame PnP pose: PBVS (the paper's PBVS+PVNet baseline), PBVS on
alpha-beta-smoothed poses, and the teach-by-showing of every per-frame PnP strategy
(:func:`pnp_teacher`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs import control
from jaxvs._checks import choice, finite_positive, int_at_least
from jaxvs.episodes.servo.controller import (
    Controller,
    Extras,
    Slowdown,
    checked_prior,
    pbvs_twist,
    scale_function,
    stacked,
)
from jaxvs.estimation import alpha_beta as alpha_beta_filter
from jaxvs.estimation import pnp
from jaxvs.lie import se3
from jaxvs.sensing.detector import Measurement, Prior

__all__ = ["PnPControllerState", "pnp_teacher", "pbvs_controller", "pnp_prior"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PnPControllerState:
    """A per-frame PnP controller's carry: ``T_prev`` (4, 4) the last pose its PnP found (the
    next frame's warm start), the desired pose, ``aux`` (the strategy's own constants), and
    ``pose_ok`` (() bool) whether the latest frame's PnP found a pose, ``P`` (6, 6) that PnP's
    covariance over ``[dt, dphi]`` (arbitrary where not ``pose_ok``): the strategy's
    :attr:`jaxvs.servo.Controller.prior` (:func:`pnp_prior`). A state built without them has no
    prediction (``pose_ok`` False, ``P = I``)."""

    T_prev: jax.Array
    T_cdo: jax.Array
    aux: Any
    pose_ok: jax.Array = dataclasses.field(default_factory=lambda: jnp.zeros((), bool))
    P: jax.Array = dataclasses.field(default_factory=lambda: jnp.eye(6))


def pnp_prior(cs: PnPControllerState) -> Prior:
    """A per-frame PnP controller's prediction for the next frame: its latest frame's PnP pose
    and that fit's covariance (inverse Gauss-Newton Hessian), ``ok`` where that PnP found a
    pose. Not propagated: with no motion model, the camera's motion over one frame period
    (``|v| dt``, e.g. 3 mm at 0.1 m/s and 30 Hz) is in neither the pose nor ``P``."""
    return checked_prior(cs.T_prev, cs.P, cs.pose_ok)


def pnp_init(X_o, K, robust):
    """``first(meas) -> (T_co, PnPInfo)``: the first frame's PnP (kernel ``robust``)."""

    def init(meas):
        T, info = pnp.solve(meas.z, meas.Q, X_o, K, mask=meas.mask, robust=robust)
        return T, info

    return init


def pnp_track(X_o, K, robust, warm_start):
    """``track(T_prev, meas) -> (T_co, PnPInfo)``: a later frame's PnP, its LM also started
    from the previous pose ``T_prev`` (4, 4) with ``warm_start`` (else from the canonical
    starts)."""

    def track(T_prev, meas):
        init = T_prev if warm_start else None
        return pnp.solve(
            meas.z,
            meas.Q,
            X_o,
            K,
            init=init,
            mask=meas.mask,
            robust=robust,
            canonical_starts=not warm_start,
        )

    return track


@xb.full_precision
def pnp_teacher(
    X_o, K, robust: pnp.Robust = "none"
) -> Callable[[Measurement], tuple[jax.Array, jax.Array]]:
    """``teach(measurements) -> (T_cdo, ok)`` of a per-frame PnP controller (PBVS, IBVS): the
    desired pose (4, 4) from ``F`` frames seen from it, ``z`` (F, N, 2), and ``ok`` () bool,
    False when no frame gave a pose (:attr:`jaxvs.servo.Controller.teach`).

    Each frame's pose is the controller's own estimator, a PnP with its kernel ``robust``,
    started from a Cauchy-robust PnP of all frames' keypoints together; the taught pose is the
    per-component median of the frames' poses about that start (in the tangent space,
    :func:`jaxvs.se3.log`), so that a frame spoilt by an outlier does not move it. Servoing to
    it instead of the given ``T_cdo`` cancels a detector's error that repeats at the same view
    (a network's bias): at convergence the current image is the desired one, and the same
    estimator of the same biased keypoints gives the same pose. That needs the controller's
    own estimator, hence one teacher per controller.

    IBVS servos on ``s*``, the reprojection of this pose: its stationary point is where the
    fit's residual is orthogonal to the interaction matrix's columns, which least squares
    gives exactly for equal isotropic keypoint covariances and nearly otherwise. ViSP's
    teach-by-showing takes ``s*`` from an image at the desired pose the same way.
    """
    if robust not in pnp.ROBUST_KERNELS:
        raise ValueError(f"robust must be one of {pnp.ROBUST_KERNELS}, got {robust!r}")
    X_o = jnp.asarray(X_o)
    K = jnp.asarray(K, X_o.dtype)

    def teach(meas: Measurement):
        z, Q, X, mask = stacked(meas, X_o)
        T1, _ = pnp.solve(z, Q, X, K, mask=mask, robust="cauchy")

        def frame(m: Measurement):
            T, info = pnp.solve(m.z, m.Q, X_o, K, init=T1, mask=m.mask, robust=robust,
                                canonical_starts=False)  # fmt: skip
            return se3.log(T @ se3.inverse(T1)), info.ok & m.frame_ok

        # The frames' PnP (LAPACK starts) after the stacked one's: never two at once (xb.after).
        xi, ok = jax.vmap(frame)(dataclasses.replace(meas, z=xb.after(meas.z, T1)))
        med = jnp.nanmedian(jnp.where(ok[:, None], xi, jnp.nan), axis=0)
        med = jnp.where(jnp.any(ok), med, 0.0)
        T = se3.exp(med) @ T1
        return T, jnp.any(ok) & jnp.all(jnp.isfinite(T))

    return teach


@xb.full_precision
def pbvs_controller(
    X_o,
    K,
    *,
    gain: float = 1.0,
    robust: pnp.Robust = "none",
    warm_start: bool = True,
    slowdown: Slowdown | None = None,
    velocity_jacobian: control.VelocityJacobian = "jacfwd",
    alpha_beta: tuple[float, float] | None = None,
    dt: float | None = None,
    lost_frames: int = 15,
) -> Controller:
    """PBVS on a per-frame uncertainty-weighted PnP pose (the paper's PBVS+PVNet baseline).

    ``alpha_beta = (alpha, beta)``: the PnP poses are smoothed by a constant-velocity
    alpha-beta filter on SE(3) (:mod:`jaxvs.alpha_beta`, period ``dt``, required then) before
    the law, the baseline a practitioner tries before a Kalman filter; a frame whose PnP fails
    coasts on the filter's prediction, ``lost_frames`` such frames in a row stop the robot
    (zero velocity) until a PnP pose restarts the filter. The velocity covariance is then the
    PnP covariance times the filter's steady-state variance factor
    (:func:`jaxvs.alpha_beta.variance_factor`).

    ``warm_start``: each frame's LM also starts from the previous frame's pose (as
    ``cv2.solvePnP(useExtrinsicGuess=True)``); the closed-form DLT start is always tried, so every
    frame's pose is still estimated from that frame's keypoints alone. The velocity covariance is
    the PnP covariance pushed through the law (not in the paper; reported, and used only if a
    ``slowdown`` is given; ``velocity_jacobian`` as in :func:`jaxvs.servo.ekf_controller`). A
    frame where PnP fails gives zero velocity. ``prior`` (:attr:`jaxvs.servo.Controller.prior`):
    the latest frame's PnP pose and covariance, ``ok`` where that PnP succeeded
    (:func:`pnp_prior`).
    """
    choice(velocity_jacobian, "velocity_jacobian", control.VELOCITY_JACOBIANS)
    finite_positive(gain, "gain")
    X_o = jnp.asarray(X_o)
    K = jnp.asarray(K, X_o.dtype)
    first = pnp_init(X_o, K, robust)
    track = pnp_track(X_o, K, robust, warm_start)
    scale_fn = scale_function(slowdown)
    if alpha_beta is not None:
        if dt is None:
            raise ValueError("dt (the frame period, s) is required with alpha_beta")
        finite_positive(dt, "dt")
        int_at_least(lost_frames, "lost_frames", 1)
        if not (isinstance(alpha_beta, tuple | list) and len(alpha_beta) == 2):
            raise ValueError(f"alpha_beta must be (alpha, beta), got {alpha_beta!r}")
        a, b = alpha_beta_filter.check_gains(*alpha_beta)
        return _alpha_beta_pbvs(
            X_o, K, gain, first, track, scale_fn, velocity_jacobian, robust,
            (a, b, float(dt), int(lost_frames)),
        )  # fmt: skip

    def init(T_cdo, meas):
        T, info = first(meas)
        T_cdo = jnp.asarray(T_cdo, X_o.dtype)
        return PnPControllerState(T_prev=T, T_cdo=T_cdo, aux=(), pose_ok=info.ok, P=info.cov)

    def step(cs: PnPControllerState, meas):
        T, info = track(cs.T_prev, meas)
        C, t = se3.to_rt(T)
        v, Sigma, h = pbvs_twist(t, C, info.cov, cs.T_cdo, gain, velocity_jacobian)
        v, s = scale_fn(v, h)
        v = jnp.where(info.ok, v, 0.0)
        T_keep = jnp.where(info.ok, T, cs.T_prev)
        extras = Extras(
            Sigma_v=Sigma, entropy=h, scale=s, T_co_est=T, ok=info.ok, n_used=info.n_valid
        )
        new = dataclasses.replace(cs, T_prev=T_keep, pose_ok=info.ok, P=info.cov)
        return new, v, extras

    teach = pnp_teacher(X_o, K, robust)
    return Controller(init=init, step=step, teach=teach, prior=pnp_prior)


def _alpha_beta_pbvs(X_o, K, gain, first, track, scale_fn, jac, robust, opts) -> Controller:
    """:func:`pbvs_controller` with ``alpha_beta``: ``aux`` is the filter's state and the
    number of frames since its last PnP pose."""
    alpha, beta, dt, lost = opts
    factor = alpha_beta_filter.variance_factor(alpha, beta)

    def init(T_cdo, meas):
        T, info = first(meas)
        C, t = se3.to_rt(T)
        misses = jnp.where(info.ok, 0, lost).astype(jnp.int32)
        aux = (alpha_beta_filter.init(t, C), misses)
        T_cdo = jnp.asarray(T_cdo, X_o.dtype)
        return PnPControllerState(T_prev=T, T_cdo=T_cdo, aux=aux, pose_ok=info.ok, P=info.cov)

    def step(cs: PnPControllerState, meas):
        ab, misses = cs.aux
        T, info = track(cs.T_prev, meas)
        C_m, t_m = se3.to_rt(T)
        restart = info.ok & (misses >= lost)  # lost, or never started: begin again at rest
        ab = jax.tree.map(
            lambda a, b: jnp.where(restart, a, b),
            alpha_beta_filter.init(t_m, C_m),
            alpha_beta_filter.update(ab, t_m, C_m, info.ok, dt, alpha, beta),
        )
        misses = jnp.where(info.ok, 0, jnp.minimum(misses + 1, lost)).astype(jnp.int32)
        live = misses < lost
        P = jnp.where(info.ok, factor * info.cov, cs.P)
        v, Sigma, h = pbvs_twist(ab.t, ab.C, P, cs.T_cdo, gain, jac)
        v, s = scale_fn(v, h)
        v = jnp.where(live, v, 0.0)
        T_f = se3.from_rt(ab.C, ab.t)
        extras = Extras(
            Sigma_v=Sigma, entropy=h, scale=s, T_co_est=T_f, ok=live, n_used=info.n_valid
        )
        new = dataclasses.replace(cs, T_prev=T_f, aux=(ab, misses), pose_ok=live, P=P)
        return new, v, extras

    teach = pnp_teacher(X_o, K, robust)
    return Controller(init=init, step=step, teach=teach, prior=pnp_prior)
