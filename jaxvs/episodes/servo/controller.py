"""The servo strategy contract (:class:`Controller`), its per-step outputs (:class:`Extras`),
the entropy slow-down (:class:`Slowdown`) and the helpers the strategies share."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxvs import control
from jaxvs._checks import finite_positive, real_number
from jaxvs.estimation import ekf
from jaxvs.sensing.detector import Measurement, Prior

__all__ = ["Controller", "Extras", "Slowdown"]


class Controller(NamedTuple):
    """A servo strategy: ``init(T_cdo, measurement) -> state`` and
    ``step(state, measurement) -> (state, v_c, extras)``.

    ``teach`` (optional): ``teach(measurements) -> (T_cdo, ok)``, the desired pose (4, 4) as
    this strategy's own perception sees it in ``F`` images taken at the desired pose (a
    :class:`jaxvs.detector.Measurement` with a leading frame axis: ``z`` (F, N, 2)) and
    whether that estimate exists (``ok`` () bool: False when no frame gave a pose);
    teach-by-showing, used by :func:`jaxvs.servo.episode` with
    ``EpisodeConfig(desired="taught")``.

    ``applied`` (optional): ``applied(state, v_c) -> state``, told the twist (6,) the robot
    executed for the command ``step`` just returned (after a world's or a robot's limits,
    :attr:`jaxvs.worlds.World.limit`); :func:`jaxvs.servo.ekf_controller` makes it the motion
    prior of its next prediction. Strategies without a motion model have none.

    ``prior`` (optional): ``prior(state) -> Prior``, the strategy's prediction of the object
    pose at the NEXT frame (a :class:`jaxvs.detector.Prior`: ``T_co`` (4, 4), its covariance
    ``P`` (6, 6) over ``[dt, dphi]``, ``ok``), from its state after ``step`` and ``applied``.
    :func:`jaxvs.servo.episode` hands it to a detector with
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
        """``(v * scale, scale)`` for the twist ``v`` (6,) and its entropy ``h`` (nats)."""
        return control.scale_velocity(v, h, self.threshold, self.slow_factor, self.smooth_width)


def no_slowdown(v, h):
    """:meth:`Slowdown.apply` of no slow-down: ``(v, 1)``."""
    return v, jnp.ones((), v.dtype)


def scale_function(slowdown: Slowdown | None):
    """``scale(v, h) -> (v, scale)``: the slow-down's, or :func:`no_slowdown` for None."""
    return slowdown.apply if slowdown is not None else no_slowdown


def pbvs_twist(t, C, P, T_cdo, gain, jacobian):
    """The PBVS twist ``v`` (6,), its covariance ``Sigma_v`` (6, 6) and that covariance's
    entropy (nats) at the pose estimate ``t`` (3,), ``C`` (3, 3) of covariance ``P`` (6, 6)
    (:func:`jaxvs.control.velocity_and_covariance`)."""
    state = ekf.EKFState(t=t, C=C, P=P)
    v, Sigma = control.velocity_and_covariance(state, T_cdo, gain, jacobian=jacobian)
    return v, Sigma, control.entropy(Sigma)


def checked_prior(T_co, P, ok) -> Prior:
    """A :class:`jaxvs.detector.Prior` of a prediction ``T_co`` (4, 4), ``P`` (6, 6) that is
    ``ok`` (() bool) where it is finite; elsewhere :meth:`jaxvs.detector.Prior.none`'s values,
    so that a prior without a prediction is always finite."""
    none = Prior.none(T_co.dtype)
    ok = jnp.asarray(ok, bool) & jnp.all(jnp.isfinite(T_co)) & jnp.all(jnp.isfinite(P))
    return Prior(
        T_co=jnp.where(ok, T_co, none.T_co), P=jnp.where(ok, P.astype(T_co.dtype), none.P), ok=ok
    )


def stacked(meas: Measurement, X_o):
    """The keypoints of ``F`` frames as one set: ``z`` (F N, 2), ``Q`` (F N, 2, 2), the model
    keypoints repeated (F N, 3) and the mask (F N,) (dropped frames masked)."""
    F, N = meas.z.shape[:2]
    mask = meas.usable
    return (
        meas.z.reshape(F * N, 2),
        meas.Q.reshape(F * N, 2, 2),
        jnp.tile(X_o, (F, 1)),
        mask.reshape(F * N),
    )


def tree_where(c, a, b):
    """``a`` where ``c`` (a bool scalar) else ``b``, leaf by leaf over two pytrees of one
    structure."""
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


def only_where(need, fn, x, data):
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
