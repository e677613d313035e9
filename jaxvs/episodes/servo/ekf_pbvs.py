"""EKF-PBVS, the paper's method: an EKF fused with the motion prior of the last command,
probabilistic PBVS on its estimate, an entropy-based slow-down.

The options are one frozen :class:`EKFControllerConfig`, validated once when it is built; the
controller is pure functions of that config, the arrays it runs on (:class:`EKFModel`) and the
carry (:class:`EKFControllerState`): :func:`ekf_init`, :func:`ekf_step`, :func:`ekf_teach`,
:func:`ekf_applied`, :func:`ekf_prior`. :meth:`EKFControllerConfig.controller` binds them into a
:class:`jaxvs.servo.Controller`; :func:`ekf_controller` builds the config from keywords.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple, get_args

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs import control
from jaxvs._checks import choice, concrete_values, finite_positive, int_at_least, real_number
from jaxvs.episodes.servo.controller import (
    Controller,
    Extras,
    Slowdown,
    checked_prior,
    only_where,
    pbvs_twist,
    scale_function,
    stacked,
    tree_where,
)
from jaxvs.estimation import ekf, pnp
from jaxvs.sensing.detector import Measurement, Prior

__all__ = [
    "EKFControllerConfig",
    "EKFControllerState",
    "EKFModel",
    "ekf_controller",
    "ekf_init",
    "ekf_step",
    "ekf_teach",
    "ekf_applied",
    "ekf_prior",
]

_FALLBACK_SIGMA = (0.05, 0.05, 0.05, 0.5, 0.5, 0.5)
"""Standard deviations (m, rad) of the filter's prior where its PnP failed."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EKFControllerState:
    """The EKF-PBVS controller's carry: the filter, the last command (the next motion prior),
    the desired pose, whether the filter has a pose (its first PnP succeeded) and
    ``bad_frames`` (int32), the locked-out frames in a row (see
    :attr:`EKFControllerConfig.reinit_after`; always 0 without it)."""

    filter: ekf.EKFState
    v_prev: jax.Array
    T_cdo: jax.Array
    initialised: jax.Array
    bad_frames: jax.Array = dataclasses.field(default_factory=lambda: jnp.zeros((), jnp.int32))


def _check_noise_sigma(sigma, name):
    """A concrete velocity-noise standard deviation, scalar or (3,), must be finite and >= 0."""
    s = concrete_values(sigma, name)
    if s is not None and not np.all(np.isfinite(s) & (s >= 0.0)):
        raise ValueError(f"{name} must be finite and >= 0, got {sigma!r}")


@dataclasses.dataclass(frozen=True)
class EKFControllerConfig:
    """The options of EKF-PBVS, validated when built (a ValueError names the argument).

    Numbers the bridge passes traced (``dt``, ``gain``, ``sigma_v``, ``sigma_w``) are checked
    only where concrete.

    Attributes:
      dt: frame period, s.
      gain: PBVS gain lambda, 1/s.
      sigma_v, sigma_w: velocity-noise standard deviations (m/s, rad/s; scalar or (3,)) of the
        motion prior.
      propagation, gate, iterations: see :func:`jaxvs.ekf.predict` and :func:`jaxvs.ekf.update`.
      slowdown: the uncertainty-aware reduction, or None (off, as the paper's Table I).
      P0_floor: standard deviations (6,) (m, rad) added in quadrature to the PnP covariance that
        initialises the filter.
      q_inflation: the update uses ``q_inflation * Q`` (static, >= 1): for a detector whose
        errors repeat from frame to frame (a network at one view), which a filter that takes
        frames as independent over-weights. 1 (the default) is the paper's update.
      init_robust: the robust kernel of the PnP that initialises the filter (``"none"``,
        ``"huber"`` or ``"cauchy"``; :func:`jaxvs.pnp.solve`). With ``"none"`` (the default),
        a first frame with a few confidently wrong keypoints (occluded ones voted onto an
        occluder) starts the filter far off and confident, its gate then rejects every correct
        keypoint, and the robot servos on the prediction alone: the commonest adverse failure
        in ``experiments/ablations.py`` (d). ``evaluation.METHODS["ekf"]`` uses ``"cauchy"``.
      reinit_after: recover from a lockout, as ``jaxvs serve`` re-initialises a lost filter
        (``lost_frames``): after this many locked-out frames in a row (fewer than
        ``reinit_min_keypoints`` keypoints entered the update while at least that many valid
        ones were gated out), start the filter again from this frame's PnP (``init_robust``
        kernel, or Cauchy with ``"none"``: :attr:`reinit_robust`), if that PnP fits at least
        ``reinit_min_keypoints`` inliers with an RMS reprojection error over them of at most
        ``reinit_max_rmse_px`` pixels; else keep counting. A frame that updates with enough
        keypoints ends the run; one with too few keypoints in view (occluded, undetected,
        dropped) neither counts nor ends it, since a PnP of it would be no better a start.
        The twist of the restarting step is the new filter's. None (the default, the paper's
        filter): never.
      velocity_jacobian: how ``Sigma_v``'s Jacobian is taken: ``"jacfwd"`` (the default) or
        ``"analytic"``, its closed form (:func:`jaxvs.control.velocity_jacobian`; equal to
        rounding, cheaper).
      init_retry: a filter without a pose (its first frame's PnP failed: too few keypoints in
        view, a dropped frame) commands zero and tries again on each later frame, with
        ``init_robust``'s PnP accepted as :func:`ekf_init` accepts one; the frame that starts it
        gives the first twist (``Extras.n_used``: that PnP's inliers). False: it stays
        without a pose, for a loop that initialises the filter itself (``jaxvs serve``
        starts over from ``init``): the step then has no loop in its program, which is
        cheaper for one trial (BENCHMARKS.md).
    """

    dt: float
    gain: float = 1.0
    sigma_v: Any = 0.01
    sigma_w: Any = 0.02
    propagation: ekf.Propagation = "consistent"
    gate: float | None = None
    iterations: int = 1
    slowdown: Slowdown | None = None
    P0_floor: Any = (1e-3, 1e-3, 1e-3, 0.02, 0.02, 0.02)
    q_inflation: float = 1.0
    init_robust: pnp.Robust = "none"
    reinit_after: int | None = None
    reinit_min_keypoints: int = 4
    reinit_max_rmse_px: float = 5.0
    velocity_jacobian: control.VelocityJacobian = "jacfwd"
    init_retry: bool = True

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        choice(self.velocity_jacobian, "velocity_jacobian", control.VELOCITY_JACOBIANS)
        # As ekf.predict and ekf.update check them when the step is traced: here, at once.
        choice(self.propagation, "propagation", get_args(ekf.Propagation))
        finite_positive(self.gain, "gain")
        finite_positive(self.dt, "dt")
        _check_noise_sigma(self.sigma_v, "sigma_v")
        _check_noise_sigma(self.sigma_w, "sigma_w")
        if self.gate is not None:
            ekf.chi2_2dof(real_number(self.gate, "gate"))
        put("iterations", int_at_least(self.iterations, "iterations", 1))
        if not isinstance(self.init_retry, bool):
            raise ValueError(f"init_retry must be a bool, got {self.init_retry!r}")
        if self.reinit_after is not None:
            put("reinit_after", int_at_least(self.reinit_after, "reinit_after", 1))
        put(
            "reinit_min_keypoints",
            int_at_least(self.reinit_min_keypoints, "reinit_min_keypoints", 4),
        )
        put("reinit_max_rmse_px", real_number(self.reinit_max_rmse_px, "reinit_max_rmse_px"))
        if not self.reinit_max_rmse_px > 0.0:
            raise ValueError(f"reinit_max_rmse_px must be > 0, got {self.reinit_max_rmse_px!r}")
        put("q_inflation", real_number(self.q_inflation, "q_inflation"))
        if not self.q_inflation >= 1.0:
            raise ValueError(f"q_inflation must be >= 1, got {self.q_inflation!r}")
        choice(self.init_robust, "init_robust", pnp.ROBUST_KERNELS)
        f = concrete_values(self.P0_floor, "P0_floor")
        if np.shape(self.P0_floor) != (6,) or (
            f is not None and not np.all(np.isfinite(f) & (f >= 0))
        ):
            raise ValueError(
                "P0_floor must be 6 finite standard deviations >= 0 (m, m, m, rad, rad, rad), "
                f"got {self.P0_floor!r}"
            )

    @property
    def reinit_robust(self) -> pnp.Robust:
        """The kernel of the lockout restart's PnP: ``init_robust``, or Cauchy for ``"none"``."""
        return "cauchy" if self.init_robust == "none" else self.init_robust

    @property
    def kernels(self) -> tuple[str, ...]:
        """The kernels of the PnPs a step may run: the first pose's (``init_retry``) and the
        lockout restart's (``reinit_after``); empty: the step runs no PnP."""
        first = (self.init_robust,) if self.init_retry else ()
        return first + (() if self.reinit_after is None else (self.reinit_robust,))

    def controller(self, X_o, K) -> Controller:
        """The :class:`jaxvs.servo.Controller` of these options for the model keypoints ``X_o``
        (N, 3), m, and the intrinsics ``K`` (3, 3) (:func:`ekf_controller`)."""
        model = EKFModel.create(self, X_o, K)
        bind = functools.partial
        return Controller(
            init=bind(ekf_init, self, model),
            step=bind(ekf_step, self, model),
            teach=bind(ekf_teach, self, model),
            applied=ekf_applied,
            prior=bind(ekf_prior, self),
        )


class EKFModel(NamedTuple):
    """The arrays an EKF-PBVS controller runs on, in the keypoints' dtype: ``X_o`` (N, 3) model
    keypoints, m; ``K`` (3, 3) intrinsics; ``floor`` (6,) the variances
    :attr:`EKFControllerConfig.P0_floor` adds to a PnP covariance; ``fallback_P`` (6, 6) the
    filter's prior where its PnP failed."""

    X_o: jax.Array
    K: jax.Array
    floor: jax.Array
    fallback_P: jax.Array

    @staticmethod
    def create(cfg: EKFControllerConfig, X_o, K) -> EKFModel:
        X_o = jnp.asarray(X_o)
        K = jnp.asarray(K, X_o.dtype)
        floor = jnp.square(jnp.asarray(cfg.P0_floor, X_o.dtype))
        fallback_P = jnp.diag(jnp.array(_FALLBACK_SIGMA, X_o.dtype) ** 2)
        return EKFModel(X_o=X_o, K=K, floor=floor, fallback_P=fallback_P)


def _initial_P(model: EKFModel, info: pnp.PnPInfo, frames=1):
    """The filter's prior (6, 6) from a PnP of ``frames`` frames' keypoints: one frame's
    covariance (``frames`` times the fit's) plus the floor; a failed fit's is wide."""
    return jnp.where(info.ok, frames * info.cov + jnp.diag(model.floor), model.fallback_P)


def _predict(cfg: EKFControllerConfig, f: ekf.EKFState, v):
    """:func:`jaxvs.ekf.predict` of the filter ``f`` with the twist ``v`` (6,) over ``dt``."""
    return ekf.predict(f, v, cfg.dt, cfg.sigma_v, cfg.sigma_w, cfg.propagation)


def _update(cfg: EKFControllerConfig, model: EKFModel, pred, meas: Measurement, drop_frame):
    """:func:`jaxvs.ekf.update` of ``pred`` with a frame's keypoints, their covariances times
    ``q_inflation``; ``drop_frame``: a dropped frame's keypoints are masked too."""
    Q = meas.Q if cfg.q_inflation == 1.0 else cfg.q_inflation * meas.Q
    mask = meas.usable if drop_frame else meas.mask
    return ekf.update(
        pred, meas.z, Q, model.X_o, model.K, mask=mask, gate=cfg.gate, iterations=cfg.iterations
    )


@xb.full_precision
def ekf_init(cfg: EKFControllerConfig, model: EKFModel, T_cdo, meas: Measurement):
    """The carry (:class:`EKFControllerState`) at the first frame: the filter at that frame's
    PnP (``init_robust`` kernel), ``initialised`` where the PnP succeeded; ``T_cdo`` (4, 4)."""
    X_o, K = model.X_o, model.K
    T, info = pnp.solve(meas.z, meas.Q, X_o, K, mask=meas.mask, robust=cfg.init_robust)
    P0 = _initial_P(model, info)
    return EKFControllerState(
        filter=ekf.init(T, P0),
        v_prev=jnp.zeros((6,), X_o.dtype),
        T_cdo=jnp.asarray(T_cdo, X_o.dtype),
        initialised=info.ok,
    )


def _count_lockout(cfg: EKFControllerConfig, info: ekf.UpdateInfo, bad):
    """``bad_frames`` after this update: one more where it was locked out (too few keypoints
    used, enough gated out), 0 where it tracked (enough used), unchanged otherwise."""
    k = cfg.reinit_min_keypoints
    locked = (info.n_used < k) & (info.n_gated >= k)
    tracking = info.n_used >= k
    return jnp.where(tracking, 0, jnp.where(locked, bad + 1, bad)).astype(jnp.int32)


def _pnp_branch(cfg: EKFControllerConfig, model: EKFModel, post, bad, go, meas: Measurement):
    """A PnP of this frame: the first pose while the filter has none (accepted as
    :func:`ekf_init` accepts one: the fit succeeded), or a restart after ``reinit_after``
    locked-out frames (accepted if it fits well enough). ``(post, bad, go, n_used)``, with
    ``n_used`` -1 where no PnP started the filter."""
    X_o, K = model.X_o, model.K
    mask = meas.usable
    fits = {r: pnp.solve(meas.z, meas.Q, X_o, K, mask=mask, robust=r) for r in cfg.kernels}
    start, fresh, n_used = jnp.zeros((), bool), post, jnp.full((), -1, jnp.int32)
    if cfg.init_retry:
        T0, info0 = fits[cfg.init_robust]
        start = ~go & info0.ok
        fresh = ekf.init(T0, _initial_P(model, info0))  # the first pose
        n_used = jnp.where(start, info0.n_inliers, -1)
    if cfg.reinit_after is not None:
        T1, info1 = fits[cfg.reinit_robust]
        restart = (
            go
            & (bad >= cfg.reinit_after)
            & info1.ok
            & (info1.n_inliers >= cfg.reinit_min_keypoints)
            & (info1.rmse_inliers_px <= cfg.reinit_max_rmse_px)
        )
        again = ekf.init(T1, _initial_P(model, info1))
        fresh = tree_where(restart, again, fresh)
        start = start | restart
        n_used = jnp.where(restart, info1.n_inliers, n_used)
    post = tree_where(start, fresh, post)
    return post, jnp.where(start, 0, bad).astype(jnp.int32), go | start, n_used


def _pnp_pass(cfg: EKFControllerConfig, model: EKFModel, x, meas: Measurement):
    """:func:`_pnp_branch` on ``x = (post, bad, go, n_used)``, the carry of
    :func:`jaxvs.servo.controller.only_where`'s loop (which keeps its dtypes)."""
    post, bad, go, n_used = _pnp_branch(cfg, model, *x[:3], meas)
    return post, bad, go, n_used.astype(x[3].dtype)


@xb.full_precision
def ekf_step(cfg: EKFControllerConfig, model: EKFModel, cs: EKFControllerState, meas):
    """One frame: predict with the last executed twist, update with the keypoints (a PnP where
    the filter has no pose or is locked out, see :attr:`EKFControllerConfig.init_retry` and
    ``reinit_after``), PBVS on the estimate with ``Sigma_v = J P J^T`` and the slow-down.
    ``(state, v_c (6,), Extras)``; ``v_c`` is zero while the filter has no pose.

    The PnPs run only in the frames that need one, and under ``vmap`` only in the steps in which
    some trial needs one (:func:`jaxvs.servo.controller.only_where`).
    """
    pred = _predict(cfg, cs.filter, cs.v_prev)
    post, info = _update(cfg, model, pred, meas, drop_frame=False)
    bad, go = cs.bad_frames, cs.initialised
    need = ~go if cfg.init_retry else jnp.zeros((), bool)
    if cfg.reinit_after is not None:
        bad = _count_lockout(cfg, info, bad)
        need = need | (bad >= cfg.reinit_after)
    n_pnp = jnp.full((), -1, info.n_used.dtype)
    if cfg.kernels:  # else no PnP can be needed: no loop in the program
        pnp_pass = functools.partial(_pnp_pass, cfg, model)
        post, bad, go, n_pnp = only_where(need, pnp_pass, (post, bad, go, n_pnp), meas)
    v, Sigma, h = pbvs_twist(post.t, post.C, post.P, cs.T_cdo, cfg.gain, cfg.velocity_jacobian)
    v, s = scale_function(cfg.slowdown)(v, h)
    v = jnp.where(go, v, 0.0)
    new = EKFControllerState(filter=post, v_prev=v, T_cdo=cs.T_cdo, initialised=go, bad_frames=bad)
    started = n_pnp >= 0  # this frame's PnP (re)started the filter
    extras = Extras(
        Sigma_v=Sigma,
        entropy=h,
        scale=s,
        T_co_est=ekf.pose(post),
        ok=go & (info.applied | started),
        n_used=jnp.where(started, n_pnp, info.n_used).astype(info.n_used.dtype),
    )
    return new, v, extras


@xb.full_precision
def ekf_teach(cfg: EKFControllerConfig, model: EKFModel, meas: Measurement):
    """The filter's own estimate at the desired pose from ``F`` frames, ``z`` (F, N, 2):
    started at a Cauchy-robust PnP of all of them (one frame's covariance), then updated with
    each frame in turn, the camera still (zero-twist prediction), gate and all: where this
    filter settles when it sees that view. ``(T_cdo (4, 4), ok)``, ``ok``: that PnP succeeded
    and the pose is finite (:attr:`jaxvs.servo.Controller.teach`)."""
    z, Q, X, mask = stacked(meas, model.X_o)
    F = meas.z.shape[0]
    T1, info = pnp.solve(z, Q, X, model.K, mask=mask, robust="cauchy")
    P0 = _initial_P(model, info, F)
    zero6 = jnp.zeros((6,), model.X_o.dtype)

    def look(f, m):
        post, _ = _update(cfg, model, _predict(cfg, f, zero6), m, drop_frame=True)
        return post, None

    f, _ = jax.lax.scan(look, ekf.init(T1, P0), meas)
    T = ekf.pose(f)
    return T, info.ok & jnp.all(jnp.isfinite(T))


def ekf_applied(cs: EKFControllerState, v_c) -> EKFControllerState:
    """The carry told the twist ``v_c`` (6,) the robot executed: the next motion prior."""
    return dataclasses.replace(cs, v_prev=jnp.asarray(v_c, cs.v_prev.dtype))


@xb.full_precision
def ekf_prior(cfg: EKFControllerConfig, cs: EKFControllerState) -> Prior:
    """The filter's prediction for the next frame: :func:`jaxvs.ekf.predict` of its posterior
    with the executed twist over ``dt``, the very prediction its next step starts from; ``ok``
    False while the filter has no pose or is locked out (``bad_frames`` > 0)."""
    pred = _predict(cfg, cs.filter, cs.v_prev)
    return checked_prior(ekf.pose(pred), pred.P, cs.initialised & (cs.bad_frames == 0))


@xb.full_precision
def ekf_controller(
    X_o,
    K,
    dt: float,
    *,
    gain: float = 1.0,
    sigma_v: float = 0.01,
    sigma_w: float = 0.02,
    propagation: ekf.Propagation = "consistent",
    gate: float | None = None,
    iterations: int = 1,
    slowdown: Slowdown | None = None,
    P0_floor=(1e-3, 1e-3, 1e-3, 0.02, 0.02, 0.02),
    q_inflation: float = 1.0,
    init_robust: pnp.Robust = "none",
    reinit_after: int | None = None,
    reinit_min_keypoints: int = 4,
    reinit_max_rmse_px: float = 5.0,
    velocity_jacobian: control.VelocityJacobian = "jacfwd",
    init_retry: bool = True,
) -> Controller:
    """EKF-PBVS: predict with the last commanded twist, update with the keypoints, PBVS on the
    estimate, ``Sigma_v = J P J^T``, optional entropy slow-down (the slowed twist is the next
    motion prior: the coupling of the paper).

    ``X_o``: model keypoints (N, 3), m. ``K``: intrinsics (3, 3). ``dt`` and the keywords: the
    options of :class:`EKFControllerConfig` (the same names and defaults, checked there):
    ``EKFControllerConfig(dt, ...).controller(X_o, K)``.

    ``prior`` (:attr:`jaxvs.servo.Controller.prior`): :func:`ekf_prior`, the filter's
    prediction for the next frame; ``ok`` False while the filter has no pose or is locked out
    (``bad_frames`` > 0, counted only with ``reinit_after``).
    """
    cfg = EKFControllerConfig(
        dt=dt,
        gain=gain,
        sigma_v=sigma_v,
        sigma_w=sigma_w,
        propagation=propagation,
        gate=gate,
        iterations=iterations,
        slowdown=slowdown,
        P0_floor=P0_floor,
        q_inflation=q_inflation,
        init_robust=init_robust,
        reinit_after=reinit_after,
        reinit_min_keypoints=reinit_min_keypoints,
        reinit_max_rmse_px=reinit_max_rmse_px,
        velocity_jacobian=velocity_jacobian,
        init_retry=init_retry,
    )
    return cfg.controller(X_o, K)
