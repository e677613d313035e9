"""Servo strategies behind one contract, and the closed-loop episode engine.

A strategy is a ``Controller(init, step)`` pair of pure functions (optax's pattern):

- ``init(T_cdo, measurement) -> state``: from the desired pose and the first frame;
- ``step(state, measurement) -> (state, v_c, extras)``: one frame in, one camera twist out
  (6,) ``[v_p, w]`` m/s, rad/s, camera frame), with :class:`Extras` (velocity covariance and its
  entropy where the method has them).

Three values of that type reproduce the paper's comparison (Section VI-B), all fed by the same
keypoints: :func:`ibvs_controller`, :func:`pbvs_controller` (per-frame uncertainty-weighted PnP)
and :func:`ekf_controller` (the paper's method: EKF fused with the motion prior of the last command,
probabilistic PBVS, entropy-based slow-down).

An episode (:func:`episode`) is a ``lax.scan`` over time of: measurement -> controller step ->
world step, with a real servo's stop logic (converged when the twist stays below tolerance for a
window of steps, a step cap, everything frozen after convergence). :func:`run` vmaps it over
trials: a batch of episodes is one jitted call. The target is the trial's desired pose (the
paper's protocol) or, with ``EpisodeConfig(desired="taught")``, teach-by-showing: what the
controller's own perception (``Controller.teach``) makes of images taken at the desired pose,
which cancels a detector's error that repeats at the same view.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple, get_args

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs import control
from jaxvs._checks import choice, concrete_values, finite_positive, int_at_least, real_number
from jaxvs.control import ibvs
from jaxvs.episodes import scores as metrics
from jaxvs.episodes.worlds import World
from jaxvs.estimation import alpha_beta as alpha_beta_filter
from jaxvs.estimation import ekf, pnp
from jaxvs.lie import se3, so3
from jaxvs.sensing.detector import Detector, Measurement, Prior, stateless

__all__ = [
    "Controller",
    "Extras",
    "EpisodeConfig",
    "Episode",
    "Slowdown",
    "ekf_controller",
    "pbvs_controller",
    "ibvs_controller",
    "make_controller",
    "episode",
    "run",
    "score",
    "METHODS",
    "DESIRED",
    "pnp_teacher",
]

METHODS = ("ibvs", "pbvs", "ekf")
DESIRED = ("given", "taught")


class Controller(NamedTuple):
    """A servo strategy: ``init(T_cdo, measurement) -> state`` and
    ``step(state, measurement) -> (state, v_c, extras)``.

    ``teach`` (optional): ``teach(measurements) -> (T_cdo, ok)``, the desired pose (4, 4) as
    this strategy's own perception sees it in ``F`` images taken at the desired pose (a
    :class:`jaxvs.detector.Measurement` with a leading frame axis: ``z`` (F, N, 2)) and
    whether that estimate exists (``ok`` () bool: False when no frame gave a pose);
    teach-by-showing, used by :func:`episode` with ``EpisodeConfig(desired="taught")``.

    ``applied`` (optional): ``applied(state, v_c) -> state``, told the twist (6,) the robot
    executed for the command ``step`` just returned (after a world's or a robot's limits,
    :attr:`jaxvs.worlds.World.limit`); :func:`ekf_controller` makes it the motion prior of its
    next prediction. Strategies without a motion model have none.

    ``prior`` (optional): ``prior(state) -> Prior``, the strategy's prediction of the object
    pose at the NEXT frame (a :class:`jaxvs.detector.Prior`: ``T_co`` (4, 4), its covariance
    ``P`` (6, 6) over ``[dt, dphi]``, ``ok``), from its state after ``step`` and ``applied``.
    :func:`episode` hands it to a detector with
    :attr:`jaxvs.detector.Detector.measure_guided` for the next step's frame (perception
    guided by control); a strategy without one gives such a detector
    :meth:`jaxvs.detector.Prior.none` at every frame. Each factory documents its prediction.
    """

    init: Callable[[jax.Array, Measurement], Any]
    step: Callable[[Any, Measurement], tuple[Any, jax.Array, Extras]]
    teach: Callable[[Measurement], tuple[jax.Array, jax.Array]] | None = None
    applied: Callable[[Any, jax.Array], Any] | None = None
    prior: Callable[[Any], Prior] | None = None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Extras:
    """Per-step outputs beside the twist.

    Attributes:
      Sigma_v: (6, 6) velocity covariance (zeros where the method has none, e.g. IBVS).
      entropy: its differential entropy, nats (0 where the method has none).
      scale: the uncertainty-aware velocity factor applied (1 when the slow-down is off).
      T_co_est: (4, 4) the pose estimate the law used (PnP for PBVS/IBVS, the EKF for ekf).
      ok: the step produced a velocity from data (False: zero velocity for lack of keypoints).
      n_used: keypoints that entered the estimate.
    """

    Sigma_v: jax.Array
    entropy: jax.Array
    scale: jax.Array
    T_co_est: jax.Array
    ok: jax.Array
    n_used: jax.Array


@dataclasses.dataclass(frozen=True)
class Slowdown:
    """Uncertainty-aware velocity reduction (paper Section V).

    ``threshold`` (nats) on the entropy of ``Sigma_v``; above it the velocity is multiplied by
    ``slow_factor``. ``smooth_width`` (nats) switches to the smooth variant
    :func:`jaxvs.control.smooth_entropy_scale`.
    """

    threshold: float
    slow_factor: float = 0.1
    smooth_width: float | None = None

    def __post_init__(self):
        # Concrete values only: the bridge builds one from traced parameters.
        def concrete(x):
            return not isinstance(x, jax.core.Tracer)

        if concrete(self.threshold) and math.isnan(real_number(self.threshold, "threshold")):
            raise ValueError("threshold must be a number of nats (inf: never), got nan")
        if concrete(self.slow_factor):
            f = real_number(self.slow_factor, "slow_factor")
            if not 0.0 <= f <= 1.0:
                raise ValueError(f"slow_factor must lie in [0, 1] (a slow-down), got {f!r}")
        if self.smooth_width is not None and concrete(self.smooth_width):
            finite_positive(self.smooth_width, "smooth_width")

    def apply(self, v, h):
        return control.scale_velocity(v, h, self.threshold, self.slow_factor, self.smooth_width)


def _no_slowdown(v, h):
    return v, jnp.ones((), v.dtype)


def _velocity_and_covariance(t, C, P, T_cdo, gain, jacobian):
    state = ekf.EKFState(t=t, C=C, P=P)
    v, Sigma = control.velocity_and_covariance(state, T_cdo, gain, jacobian=jacobian)
    return v, Sigma, control.entropy(Sigma)


def _checked_prior(T_co, P, ok) -> Prior:
    """A :class:`jaxvs.detector.Prior` of a prediction ``T_co`` (4, 4), ``P`` (6, 6) that is
    ``ok`` (() bool) where it is finite; elsewhere :meth:`jaxvs.detector.Prior.none`'s values,
    so that a prior without a prediction is always finite."""
    none = Prior.none(T_co.dtype)
    ok = jnp.asarray(ok, bool) & jnp.all(jnp.isfinite(T_co)) & jnp.all(jnp.isfinite(P))
    return Prior(
        T_co=jnp.where(ok, T_co, none.T_co), P=jnp.where(ok, P.astype(T_co.dtype), none.P), ok=ok
    )


def _only_where(need, fn, x, data):
    """``fn(x, data)`` where ``need`` (a bool scalar), else ``x``; ``fn`` maps ``x`` to its own
    structure.

    A ``lax.while_loop`` of at most one pass rather than a ``lax.cond``: for one trial the two
    are the same, but under ``vmap`` a ``cond`` whose predicate differs between trials runs
    ``fn`` for every trial in every step (a select of both branches), while the loop runs it
    only in the steps in which at least one trial needs it, and keeps ``x`` for the others.
    ``data`` rides in the loop's carry and is zeroed by the pass, so that XLA cannot hoist
    ``fn``'s work on it out of the loop as loop-invariant (it would then run in every step).
    (Forward-mode differentiable, like everything in an episode; not reverse-mode.)
    """

    def body(c):
        go, x, d = c
        return jnp.zeros_like(go), fn(x, d), jax.tree.map(jnp.zeros_like, d)

    return jax.lax.while_loop(lambda c: c[0], body, (jnp.asarray(need, bool), x, data))[1]


# --------------------------------------------------------------------------------------------
# EKF-PBVS (the paper's method)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EKFControllerState:
    """The EKF-PBVS controller's carry: the filter, the last command (the next motion prior),
    the desired pose, whether the filter has a pose (its first PnP succeeded) and
    ``bad_frames`` (int32), the locked-out frames in a row (see :func:`ekf_controller`'s
    ``reinit_after``; always 0 without it)."""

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

    Args:
      X_o: model keypoints (N, 3), m. K: intrinsics (3, 3). dt: frame period, s.
      gain: PBVS gain lambda, 1/s.
      sigma_v, sigma_w: velocity-noise standard deviations (m/s, rad/s) of the motion prior.
      propagation, gate, iterations: see :func:`jaxvs.ekf.predict` and :func:`jaxvs.ekf.update`.
      slowdown: the uncertainty-aware reduction, or None (off, as the paper's Table I).
      P0_floor: standard deviations (m, rad) added in quadrature to the PnP covariance that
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
        kernel, or Cauchy with ``"none"``), if that PnP fits at least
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
        ``init_robust``'s PnP accepted as :func:`init` accepts one; the frame that starts it
        gives the first twist (``Extras.n_used``: that PnP's inliers). False: it stays
        without a pose, for a loop that initialises the filter itself (``jaxvs serve``
        starts over from ``init``): the step then has no loop in its program, which XLA:CPU
        runs in 54 instead of 242 us for one trial (float32, inline dispatch; BENCHMARKS.md).

    These PnPs (and the lockout restart's) run only in the frames that need one, and under
    ``vmap`` only in the steps in which some trial needs one (:func:`_only_where`).

    ``prior`` (:attr:`Controller.prior`): the filter's prediction for the next frame, the
    :func:`jaxvs.ekf.predict` of its posterior with the executed twist (``applied``) over
    ``dt``, the very prediction its next ``step`` starts from; ``ok`` False while the filter
    has no pose or is locked out (``bad_frames`` > 0, counted only with ``reinit_after``).
    """
    choice(velocity_jacobian, "velocity_jacobian", control.VELOCITY_JACOBIANS)
    # As ekf.predict and ekf.update check them when the step is traced: here, at once.
    choice(propagation, "propagation", get_args(ekf.Propagation))
    finite_positive(gain, "gain")
    finite_positive(dt, "dt")
    _check_noise_sigma(sigma_v, "sigma_v")
    _check_noise_sigma(sigma_w, "sigma_w")
    if gate is not None:
        ekf.chi2_2dof(real_number(gate, "gate"))
    if not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations must be a positive int, got {iterations!r}")
    if not isinstance(init_retry, bool):
        raise ValueError(f"init_retry must be a bool, got {init_retry!r}")
    if reinit_after is not None and (
        isinstance(reinit_after, bool) or not isinstance(reinit_after, int) or reinit_after < 1
    ):
        raise ValueError(f"reinit_after must be None or an int >= 1, got {reinit_after!r}")
    if not (isinstance(reinit_min_keypoints, int) and reinit_min_keypoints >= 4):
        raise ValueError(f"reinit_min_keypoints must be an int >= 4, got {reinit_min_keypoints!r}")
    reinit_max_rmse_px = real_number(reinit_max_rmse_px, "reinit_max_rmse_px")
    if not reinit_max_rmse_px > 0.0:
        raise ValueError(f"reinit_max_rmse_px must be > 0, got {reinit_max_rmse_px!r}")
    reinit_robust = "cauchy" if init_robust == "none" else init_robust
    q_inflation = real_number(q_inflation, "q_inflation")
    if not q_inflation >= 1.0:
        raise ValueError(f"q_inflation must be >= 1, got {q_inflation!r}")
    if init_robust not in pnp.ROBUST_KERNELS:
        raise ValueError(f"init_robust must be one of {pnp.ROBUST_KERNELS}, got {init_robust!r}")
    X_o = jnp.asarray(X_o)
    K = jnp.asarray(K, X_o.dtype)
    f = concrete_values(P0_floor, "P0_floor")
    if np.shape(P0_floor) != (6,) or (f is not None and not np.all(np.isfinite(f) & (f >= 0))):
        raise ValueError(
            "P0_floor must be 6 finite standard deviations >= 0 (m, m, m, rad, rad, rad), "
            f"got {P0_floor!r}"
        )
    floor = jnp.square(jnp.asarray(P0_floor, X_o.dtype))
    fallback_P = jnp.diag(jnp.array([0.05, 0.05, 0.05, 0.5, 0.5, 0.5], X_o.dtype) ** 2)

    def initial_P(info: pnp.PnPInfo, frames=1):
        """The filter's prior from a PnP of ``frames`` frames' keypoints: one frame's
        covariance (``frames`` times the fit's) plus the floor; a failed fit's is wide."""
        return jnp.where(info.ok, frames * info.cov + jnp.diag(floor), fallback_P)

    scale_fn = slowdown.apply if slowdown is not None else _no_slowdown

    def init(T_cdo, meas: Measurement):
        T, info = pnp.solve(meas.z, meas.Q, X_o, K, mask=meas.mask, robust=init_robust)
        P0 = initial_P(info)
        return EKFControllerState(
            filter=ekf.init(T, P0),
            v_prev=jnp.zeros((6,), X_o.dtype),
            T_cdo=jnp.asarray(T_cdo, X_o.dtype),
            initialised=info.ok,
        )

    # The kernels of the PnPs that start the filter (a first pose) and restart it (lockout).
    kernels = ((init_robust,) if init_retry else ()) + (
        () if reinit_after is None else (reinit_robust,)
    )

    def _pnp_branch(post, bad, go, meas: Measurement):
        """A PnP of this frame: the first pose while the filter has none (accepted as
        :func:`init` accepts one: the fit succeeded), or a restart after ``reinit_after``
        locked-out frames (accepted if it fits well enough). ``(post, bad, go, n_used)``."""
        mask = meas.mask & meas.frame_ok
        fits = {r: pnp.solve(meas.z, meas.Q, X_o, K, mask=mask, robust=r) for r in kernels}
        start, fresh, n_used = jnp.zeros((), bool), post, jnp.full((), -1, jnp.int32)
        if init_retry:
            T0, info0 = fits[init_robust]
            start = ~go & info0.ok
            fresh = ekf.init(T0, initial_P(info0))  # the first pose
            n_used = jnp.where(start, info0.n_inliers, -1)
        if reinit_after is not None:
            T1, info1 = fits[reinit_robust]
            restart = (
                go
                & (bad >= reinit_after)
                & info1.ok
                & (info1.n_inliers >= reinit_min_keypoints)
                & (info1.rmse_inliers_px <= reinit_max_rmse_px)
            )
            again = ekf.init(T1, initial_P(info1))
            fresh = jax.tree.map(lambda a, b: jnp.where(restart, a, b), again, fresh)
            start = start | restart
            n_used = jnp.where(restart, info1.n_inliers, n_used)
        post = jax.tree.map(lambda a, b: jnp.where(start, a, b), fresh, post)
        return post, jnp.where(start, 0, bad).astype(jnp.int32), go | start, n_used

    def _pnp_pass(x, meas):
        post, bad, go, n_used = _pnp_branch(*x[:3], meas)
        return post, bad, go, n_used.astype(x[3].dtype)  # the loop's carry keeps its dtypes

    def step(cs: EKFControllerState, meas: Measurement):
        pred = ekf.predict(cs.filter, cs.v_prev, dt, sigma_v, sigma_w, propagation)
        Q = meas.Q if q_inflation == 1.0 else q_inflation * meas.Q
        post, info = ekf.update(
            pred, meas.z, Q, X_o, K, mask=meas.mask, gate=gate, iterations=iterations
        )
        bad, go = cs.bad_frames, cs.initialised
        need = ~go if init_retry else jnp.zeros((), bool)
        if reinit_after is not None:
            locked = (info.n_used < reinit_min_keypoints) & (info.n_gated >= reinit_min_keypoints)
            tracking = info.n_used >= reinit_min_keypoints
            bad = jnp.where(tracking, 0, jnp.where(locked, bad + 1, bad)).astype(jnp.int32)
            need = need | (bad >= reinit_after)
        n_pnp = jnp.full((), -1, info.n_used.dtype)
        if kernels:  # else no PnP can be needed: no loop in the program
            post, bad, go, n_pnp = _only_where(need, _pnp_pass, (post, bad, go, n_pnp), meas)
        v, Sigma, h = _velocity_and_covariance(
            post.t, post.C, post.P, cs.T_cdo, gain, velocity_jacobian
        )
        v, s = scale_fn(v, h)
        v = jnp.where(go, v, 0.0)
        new = EKFControllerState(
            filter=post, v_prev=v, T_cdo=cs.T_cdo, initialised=go, bad_frames=bad
        )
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

    def teach(meas: Measurement):
        """The filter's own estimate at the desired pose from ``F`` frames (F, N, 2): started
        at a Cauchy-robust PnP of all of them (``initial_P``: one frame's covariance),
        then updated with each frame in turn, the camera still (zero-twist
        prediction), gate and all: where this filter settles when it sees that view.
        ``ok``: that PnP succeeded and the pose is finite."""
        z, Q, X, mask = _stacked(meas, X_o)
        F = meas.z.shape[0]
        T1, info = pnp.solve(z, Q, X, K, mask=mask, robust="cauchy")
        P0 = initial_P(info, F)
        zero6 = jnp.zeros((6,), X_o.dtype)

        def look(f, m):
            pred = ekf.predict(f, zero6, dt, sigma_v, sigma_w, propagation)
            Qm = m.Q if q_inflation == 1.0 else q_inflation * m.Q
            post, _ = ekf.update(
                pred, m.z, Qm, X_o, K, mask=m.mask & m.frame_ok, gate=gate, iterations=iterations
            )
            return post, None

        f, _ = jax.lax.scan(look, ekf.init(T1, P0), meas)
        T = ekf.pose(f)
        return T, info.ok & jnp.all(jnp.isfinite(T))

    def applied(cs: EKFControllerState, v_c):
        return dataclasses.replace(cs, v_prev=jnp.asarray(v_c, cs.v_prev.dtype))

    def prior(cs: EKFControllerState) -> Prior:
        pred = ekf.predict(cs.filter, cs.v_prev, dt, sigma_v, sigma_w, propagation)
        return _checked_prior(ekf.pose(pred), pred.P, cs.initialised & (cs.bad_frames == 0))

    return Controller(init=init, step=step, teach=teach, applied=applied, prior=prior)


# --------------------------------------------------------------------------------------------
# PBVS on per-frame PnP


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PnPControllerState:
    """A per-frame PnP controller's carry: ``T_prev`` (4, 4) the last pose its PnP found (the
    next frame's warm start), the desired pose, ``aux`` (the strategy's own constants), and
    ``pose_ok`` (() bool) whether the latest frame's PnP found a pose, ``P`` (6, 6) that PnP's
    covariance over ``[dt, dphi]`` (arbitrary where not ``pose_ok``): the strategy's
    :attr:`Controller.prior` (:func:`_pnp_prior`). A state built without them has no
    prediction (``pose_ok`` False, ``P = I``)."""

    T_prev: jax.Array
    T_cdo: jax.Array
    aux: Any
    pose_ok: jax.Array = dataclasses.field(default_factory=lambda: jnp.zeros((), bool))
    P: jax.Array = dataclasses.field(default_factory=lambda: jnp.eye(6))


def _pnp_prior(cs: PnPControllerState) -> Prior:
    """A per-frame PnP controller's prediction for the next frame: its latest frame's PnP pose
    and that fit's covariance (inverse Gauss-Newton Hessian), ``ok`` where that PnP found a
    pose. Not propagated: with no motion model, the camera's motion over one frame period
    (``|v| dt``, e.g. 3 mm at 0.1 m/s and 30 Hz) is in neither the pose nor ``P``."""
    return _checked_prior(cs.T_prev, cs.P, cs.pose_ok)


def _pnp_init(X_o, K, robust):
    def init(meas):
        T, info = pnp.solve(meas.z, meas.Q, X_o, K, mask=meas.mask, robust=robust)
        return T, info

    return init


def _pnp_track(X_o, K, robust, warm_start):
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


def _stacked(meas: Measurement, X_o):
    """The keypoints of ``F`` frames as one set: ``z`` (F N, 2), ``Q`` (F N, 2, 2), the model
    keypoints repeated (F N, 3) and the mask (F N,) (dropped frames masked)."""
    F, N = meas.z.shape[:2]
    mask = meas.mask & meas.frame_ok[:, None]
    return (
        meas.z.reshape(F * N, 2),
        meas.Q.reshape(F * N, 2, 2),
        jnp.tile(X_o, (F, 1)),
        mask.reshape(F * N),
    )


@xb.full_precision
def pnp_teacher(
    X_o, K, robust: pnp.Robust = "none"
) -> Callable[[Measurement], tuple[jax.Array, jax.Array]]:
    """``teach(measurements) -> (T_cdo, ok)`` of a per-frame PnP controller (PBVS, IBVS): the
    desired pose (4, 4) from ``F`` frames seen from it, ``z`` (F, N, 2), and ``ok`` () bool,
    False when no frame gave a pose (:attr:`Controller.teach`).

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
        z, Q, X, mask = _stacked(meas, X_o)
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
    ``slowdown`` is given; ``velocity_jacobian`` as in :func:`ekf_controller`). A frame where
    PnP fails gives zero velocity. ``prior`` (:attr:`Controller.prior`): the latest frame's PnP
    pose and covariance, ``ok`` where that PnP succeeded (:func:`_pnp_prior`).
    """
    choice(velocity_jacobian, "velocity_jacobian", control.VELOCITY_JACOBIANS)
    finite_positive(gain, "gain")
    X_o = jnp.asarray(X_o)
    K = jnp.asarray(K, X_o.dtype)
    first = _pnp_init(X_o, K, robust)
    track = _pnp_track(X_o, K, robust, warm_start)
    scale_fn = slowdown.apply if slowdown is not None else _no_slowdown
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
        v, Sigma, h = _velocity_and_covariance(t, C, info.cov, cs.T_cdo, gain, velocity_jacobian)
        v, s = scale_fn(v, h)
        v = jnp.where(info.ok, v, 0.0)
        T_keep = jnp.where(info.ok, T, cs.T_prev)
        extras = Extras(
            Sigma_v=Sigma, entropy=h, scale=s, T_co_est=T, ok=info.ok, n_used=info.n_valid
        )
        new = dataclasses.replace(cs, T_prev=T_keep, pose_ok=info.ok, P=info.cov)
        return new, v, extras

    teach = pnp_teacher(X_o, K, robust)
    return Controller(init=init, step=step, teach=teach, prior=_pnp_prior)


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
        v, Sigma, h = _velocity_and_covariance(ab.t, ab.C, P, cs.T_cdo, gain, jac)
        v, s = scale_fn(v, h)
        v = jnp.where(live, v, 0.0)
        T_f = se3.from_rt(ab.C, ab.t)
        extras = Extras(
            Sigma_v=Sigma, entropy=h, scale=s, T_co_est=T_f, ok=live, n_used=info.n_valid
        )
        new = dataclasses.replace(cs, T_prev=T_f, aux=(ab, misses), pose_ok=live, P=P)
        return new, v, extras

    teach = pnp_teacher(X_o, K, robust)
    return Controller(init=init, step=step, teach=teach, prior=_pnp_prior)


# --------------------------------------------------------------------------------------------
# IBVS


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

    ``prior`` (:attr:`Controller.prior`): as :func:`pbvs_controller`'s, the latest frame's PnP
    pose and covariance (:func:`_pnp_prior`); mode ``"desired"`` runs no PnP after the first
    frame and so has no prediction (``ok`` False).
    """
    choice(mode, "mode", ibvs.MODES)
    finite_positive(gain, "gain")
    X_o = jnp.asarray(X_o)
    K = jnp.asarray(K, X_o.dtype)
    first = _pnp_init(X_o, K, robust)
    track = _pnp_track(X_o, K, robust, warm_start)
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
    return Controller(init=init, step=step, teach=teach, prior=_pnp_prior)


@xb.full_precision
def make_controller(method: str, X_o, K, dt: float, **kwargs) -> Controller:
    """``"ibvs"``, ``"pbvs"`` or ``"ekf"`` with keyword options of the matching factory."""
    if method == "ekf":
        return ekf_controller(X_o, K, dt, **kwargs)
    if method == "pbvs":
        return pbvs_controller(X_o, K, dt=dt, **kwargs)  # dt: the alpha-beta option's period
    if method == "ibvs":
        return ibvs_controller(X_o, K, **kwargs)
    raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")


# --------------------------------------------------------------------------------------------
# Episode engine


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Episode length and stop logic.

    Attributes:
      steps: step cap (frames).
      dt: frame period, s (30 Hz, the paper's RealSense).
      v_tol_lin, v_tol_ang: convergence tolerances on ``|v_p|`` (m/s) and ``|w|`` (rad/s) of
        the twist averaged over the last ``window`` frames.
      window: frames (1/3 s at 30 Hz) over which the twist is averaged; convergence also needs
        ``window`` consecutive frames with a data-driven velocity (no dropped frames counted as
        "stopped"). Averaging is what a robot's own velocity estimate does: zero-mean jitter from
        per-frame noise is not motion, a drift is.
      desired: ``"given"`` (the paper's protocol): the controller servos to the trial's
        ``T_cdo``. ``"taught"``: teach-by-showing; the detector first takes ``teach_frames``
        images at the desired pose, and the controller servos to what its own perception makes
        of them (:attr:`Controller.teach`). Success is judged against the trial's ``T_cdo``
        either way. A failed teach (no frame gave a pose) aborts the episode: the robot
        does not move, ``Episode.teach_ok`` is False and the trial is not converged.
      teach_frames: images at the desired pose for ``desired="taught"`` (a robot held still
        there for a third of a second at 30 Hz by default).

    Raises:
      ValueError: ``steps``, ``window`` or ``teach_frames`` not an int >= 1, ``dt`` not a
        finite number > 0, a tolerance not a number > 0, an unknown ``desired``.
    """

    steps: int = 300
    dt: float = 1.0 / 30.0
    v_tol_lin: float = metrics.V_TOL_LIN
    v_tol_ang: float = metrics.V_TOL_ANG
    window: int = 10
    desired: str = "given"
    teach_frames: int = 10

    def __post_init__(self):
        for name in ("steps", "window"):
            int_at_least(getattr(self, name), name, 1)
        finite_positive(self.dt, "dt")
        for name in ("v_tol_lin", "v_tol_ang"):
            if not real_number(getattr(self, name), name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.desired not in DESIRED:
            raise ValueError(f"desired must be one of {DESIRED}, got {self.desired!r}")
        int_at_least(self.teach_frames, "teach_frames", 1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Episode:
    """A recorded episode. Per step (leading axis T): ``T_co`` (T, 4, 4) true pose when the frame
    was taken, ``v`` (T, 6) commanded twist, ``Sigma_v`` (T, 6, 6), ``entropy`` (T,), ``scale``
    (T,), ``est_te`` (T,) m and ``est_re`` (T,) rad errors of the controller's pose estimate,
    ``n_used`` (T,), ``ok`` (T,), ``active`` (T,) False once converged (frozen). Final:
    ``T_co_final`` (4, 4), ``v_final`` (6,) the twist averaged over the last window, ``converged`` and
    ``steps_run`` (frames before convergence or the cap). ``T_cdo`` (4, 4): the desired pose the
    controller servoed to (the trial's, or the taught one); ``teach_ok`` () bool: False when
    teach-by-showing found no pose, and the episode was aborted (``T_cdo`` is then the trial's,
    never used); always True for ``"given"``."""

    T_co: jax.Array
    v: jax.Array
    Sigma_v: jax.Array
    entropy: jax.Array
    scale: jax.Array
    est_te: jax.Array
    est_re: jax.Array
    n_used: jax.Array
    ok: jax.Array
    active: jax.Array
    T_co_final: jax.Array
    v_final: jax.Array
    converged: jax.Array
    steps_run: jax.Array
    T_cdo: jax.Array
    teach_ok: jax.Array


def _tree_where(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


@xb.full_precision
def episode(
    key,
    trial,
    world: World,
    detect: Detector | Callable[[jax.Array, jax.Array], Measurement],
    controller: Controller,
    cfg: EpisodeConfig = EpisodeConfig(),
) -> Episode:
    """One closed-loop episode (a ``lax.scan`` over ``cfg.steps`` frames).

    Args:
      key: PRNG key (the measurement noise of every frame derives from it).
      trial: a :class:`jaxvs.trials.Trial` (initial ``T_co``, desired ``T_cdo``).
      world: a :class:`jaxvs.worlds.World`.
      detect: a :class:`jaxvs.detector.Detector` (``init(key, trial)`` sees the whole trial or
        scenario), or a stateless ``detect(key, T_co) -> Measurement`` of the true pose.
        Each step's frame goes to its ``measure_guided`` if it has one, told the controller's
        prediction for that frame (:attr:`Controller.prior` of the previous step's state,
        :meth:`jaxvs.detector.Prior.none` at the first step and for a controller without
        one), else to ``measure_active``, else to ``measure``
        (:class:`jaxvs.detector.Detector`).
      controller: a :class:`Controller`.
      cfg: :class:`EpisodeConfig`.
    """
    det = detect if isinstance(detect, Detector) else stateless(detect)
    k0, k_run, k_det = jax.random.split(key, 3)
    w0 = world.reset(trial)
    T_cdo, teach_ok = trial.T_cdo, jnp.array(True)
    if cfg.desired == "taught":
        if controller.teach is None:
            raise ValueError('EpisodeConfig(desired="taught") needs a controller with teach')

        # Images at the desired pose before the run; this detector state is then dropped.
        def look(ds, k):
            return det.measure(ds, k, trial.T_cdo)

        k_teach = jax.random.split(jax.random.fold_in(k0, 1), cfg.teach_frames)
        _, meas_d = jax.lax.scan(look, det.init(k_det, trial), k_teach)
        T_taught, teach_ok = controller.teach(meas_d)
        teach_ok = jnp.asarray(teach_ok, bool)
        T_cdo = jnp.where(teach_ok, T_taught.astype(trial.T_cdo.dtype), trial.T_cdo)
    ds0, meas0 = det.measure(det.init(k_det, trial), k0, world.T_co(w0))
    if cfg.desired == "taught":  # the start's PnP after the teach's (xb.after)
        meas0 = dataclasses.replace(meas0, z=xb.after(meas0.z, T_cdo))
    cs0 = controller.init(T_cdo, meas0)
    dtype = trial.T_co.dtype
    zero6 = jnp.zeros((6,), dtype)
    guided = det.measure_guided is not None

    def predicted(cs) -> Prior:
        """The controller's prediction for the next frame, in the episode's dtype."""
        if controller.prior is None:
            return Prior.none(dtype)
        p = controller.prior(cs)
        return Prior(T_co=p.T_co.astype(dtype), P=p.P.astype(dtype), ok=jnp.asarray(p.ok, bool))

    def body(carry, k):
        w, ds, cs, count, done, buf, prior = carry
        T_true = world.T_co(w)
        if guided:  # told the prediction, and that a stopped episode's frame is discarded
            ds_n, meas = det.measure_guided(ds, k, T_true, prior, ~done)
        elif det.measure_active is None:
            ds_n, meas = det.measure(ds, k, T_true)
        else:  # told that a stopped episode's measurement is discarded (carry_n below)
            ds_n, meas = det.measure_active(ds, k, T_true, ~done)
        cs_n, v, ex = controller.step(cs, meas)
        # The twist the world executes (its limits), which is the EKF's next motion prior.
        v_exec = v if world.limit is None else world.limit(v)
        if controller.applied is not None:
            cs_n = controller.applied(cs_n, v_exec)
        # Only a guided detector's program computes a prediction (else the carry's () stays).
        prior_n = _tree_where(done, prior, predicted(cs_n)) if guided else prior
        buf_n = jnp.concatenate([buf[1:], v[None]], 0)
        v_mean = buf_n.mean(0)
        small = (jnp.linalg.norm(v_mean[:3]) < cfg.v_tol_lin) & (
            jnp.linalg.norm(v_mean[3:]) < cfg.v_tol_ang
        )
        count_n = jnp.where(ex.ok, count + 1, 0)
        stop = done | ((count_n >= cfg.window) & small)
        w_n = world.step(w, jnp.where(stop, zero6, v_exec), cfg.dt)
        carry_n = (
            _tree_where(done, w, w_n),
            _tree_where(done, ds, ds_n),
            _tree_where(done, cs, cs_n),
            jnp.where(done, count, count_n),
            stop,
            jnp.where(done, buf, buf_n),
            prior_n,
        )
        C_est, t_est = se3.to_rt(ex.T_co_est)
        C_true, t_true = se3.to_rt(T_true)
        rec = dict(
            T_co=T_true,
            v=jnp.where(done, zero6, v),
            Sigma_v=ex.Sigma_v,
            entropy=ex.entropy,
            scale=ex.scale,
            est_te=jnp.linalg.norm(t_est - t_true),
            est_re=jnp.linalg.norm(so3.log(C_est @ C_true.T)),
            n_used=ex.n_used,
            ok=ex.ok,
            active=~done,
        )
        return carry_n, rec

    buf0 = jnp.zeros((cfg.window, 6), dtype)
    # A failed teach starts the episode stopped: nothing moves, nothing is run.
    prior0 = Prior.none(dtype) if guided else ()  # no prediction for the first step's frame
    init = (w0, ds0, cs0, jnp.zeros((), jnp.int32), ~teach_ok, buf0, prior0)
    (w, _, _, _, done, buf, _), rec = jax.lax.scan(body, init, jax.random.split(k_run, cfg.steps))
    return Episode(
        **rec,
        T_co_final=world.T_co(w),
        v_final=buf.mean(0),
        converged=done & teach_ok,
        steps_run=jnp.sum(rec["active"]),
        T_cdo=T_cdo,
        teach_ok=teach_ok,
    )


@xb.full_precision
def run(
    key,
    trials,
    world: World,
    detect: Detector | Callable[[jax.Array, jax.Array], Measurement],
    controller: Controller,
    cfg: EpisodeConfig = EpisodeConfig(),
) -> Episode:
    """Episodes for a batch of trials (leading axis B), vmapped: one key per trial from ``key``."""
    B = trials.T_co.shape[0]
    keys = jax.random.split(key, B)
    return jax.vmap(lambda k, tr: episode(k, tr, world, detect, controller, cfg))(keys, trials)


@xb.full_precision
def score(
    ep: Episode,
    trial,
    points,
    diameter,
    cfg: EpisodeConfig = EpisodeConfig(),
    add_frac=0.1,
    *,
    te_max=0.010,
    re_max_deg=5.0,
):
    """Per-trial metrics of one episode (vmap for a batch): a dict of scalars.

    ``success`` (stopped and ADD < ``add_frac`` x diameter), ``success_camera`` (converged, and
    the final camera within ``te_max`` m and ``re_max_deg`` degrees of the desired one:
    :func:`jaxvs.metrics.camera_success`), ``te`` (m) and ``re`` (rad) of the final ``T_cdc``,
    ``lr`` (camera-centre path over the straight line from start to desired), ``add`` (m),
    ``path`` (m), ``converged``, ``steps``, ``teach_ok``.
    """
    positions = metrics.camera_centre(ep.T_co)
    p_final = metrics.camera_centre(ep.T_co_final)
    positions = jnp.concatenate([positions, p_final[None]], 0)
    mask = jnp.concatenate([ep.active, jnp.array([True])])
    p_desired = metrics.camera_centre(trial.T_cdo)
    path = metrics.path_length(positions, mask)
    lr = metrics.length_ratio(positions, positions[0], p_desired, mask)
    ok = metrics.success(
        ep.v_final,
        ep.T_co_final,
        trial.T_cdo,
        points,
        diameter,
        cfg.v_tol_lin,
        cfg.v_tol_ang,
        add_frac,
    )
    return dict(
        success=ok & ep.converged,
        success_camera=metrics.camera_success(ep.T_co_final, trial.T_cdo, te_max, re_max_deg)
        & ep.converged,
        te=metrics.translation_error(ep.T_co_final, trial.T_cdo),
        re=metrics.rotation_error(ep.T_co_final, trial.T_cdo),
        lr=lr,
        add=metrics.add(ep.T_co_final, trial.T_cdo, points),
        path=path,
        converged=ep.converged,
        steps=ep.steps_run,
        teach_ok=ep.teach_ok,
    )
