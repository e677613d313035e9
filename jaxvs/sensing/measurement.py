"""Keypoint measurements and the detector protocol: what a detector reports for a frame
(:class:`Measurement`), what the estimator predicts for it (:class:`Prior`), a detector as a pair
of pure functions (:class:`Detector`), and transformations of its measurements
(:func:`map_measurements`, :func:`isotropic`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs._checks import as_float, bool_mask


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Measurement:
    """N keypoints of one frame: ``z`` (N, 2) px, ``Q`` (N, 2, 2) px^2, ``mask`` (N,) bool.

    ``mask`` is False for keypoints the detector did not report; ``z`` and ``Q`` there are
    arbitrary finite values (consumers ignore them). ``frame_ok`` is False for a dropped frame
    (no keypoint at all).
    """

    z: jax.Array
    Q: jax.Array
    mask: jax.Array
    frame_ok: jax.Array

    @staticmethod
    def create(z, Q, mask=None):
        """Validated constructor: ``z`` (N, 2), ``Q`` (N, 2, 2), optional ``mask`` (N,)."""
        z = as_float(z, "z", ("N", 2))
        Q = as_float(Q, "Q", ("N", 2, 2)).astype(z.dtype)
        if Q.shape[0] != z.shape[0]:
            raise ValueError(f"z and Q must agree on N: got {z.shape[0]} and {Q.shape[0]}")
        n = z.shape[0]
        mask = bool_mask(mask, n)
        return Measurement(z=z, Q=Q, mask=mask, frame_ok=jnp.any(mask))

    @property
    def usable(self) -> jax.Array:
        """The keypoints a consumer may use, ``mask & frame_ok`` (N,) bool (for stacked frames
        ``z`` (T, N, 2), (T, N)): the one way ``mask`` and ``frame_ok`` combine."""
        return (
            self.mask & jnp.expand_dims(self.frame_ok, -1)
            if jnp.ndim(self.frame_ok)
            else (self.mask & self.frame_ok)
        )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Prior:
    """What the estimator predicts for the frame about to be measured (a pytree), for a detector
    that uses it to know where to look (:attr:`Detector.measure_guided`).

    Attributes:
      T_co: (4, 4) the predicted object pose in the camera frame at that frame.
      P: (6, 6) its covariance over the filter's error state ``[dt, dphi]`` (m, rad), left
        perturbation: the true pose is about ``(t + dt, exp(dphi^) C)`` (CONVENTIONS.md).
      ok: () bool, False when there is no prediction (the episode's first frame, a strategy
        without a pose, an estimator that lost the part); ``T_co`` and ``P`` are then
        arbitrary finite values (consumers ignore them).

    Under ``vmap`` each field has a leading trial axis.
    """

    T_co: jax.Array
    P: jax.Array
    ok: jax.Array

    @staticmethod
    def none(dtype) -> Prior:
        """No prediction: the identity pose, ``P = I`` (6, 6), ``ok`` False, in ``dtype``."""
        return Prior(
            T_co=jnp.eye(4, dtype=dtype), P=jnp.eye(6, dtype=dtype), ok=jnp.zeros((), bool)
        )


class Detector(NamedTuple):
    """A keypoint detector as a pair of pure functions (state for temporally correlated failures).

    ``init(key, scenario) -> state``; ``measure(state, key, T_co) -> (state, Measurement)``.

    ``measure_active`` (optional): ``measure_active(state, key, T_co, active) -> (state,
    Measurement)``, the same as ``measure`` where ``active`` (a bool scalar; under ``vmap``, one
    per trial) is True. The episode engine passes False once the episode has stopped: from then
    on the measurement and the new state are discarded, so a costly detector (one that renders
    an image on the host) may skip the work and return anything of the right shapes.

    ``measure_guided`` (optional): ``measure_guided(state, key, T_co, prior, active) -> (state,
    Measurement)``, ``measure_active`` told the estimator's prediction for this frame, a
    :class:`Prior` (perception guided by control: a refinement or a crop around the predicted
    pose, within its covariance). ``T_co`` is still the TRUE pose (4, 4), at which a simulated
    detector renders or projects; ``prior`` is what the estimator believes, and its ``ok`` is
    False where there is none (then the detector must search the whole image as ``measure``
    does).

    Which one the episode engine (:func:`jaxvs.servo.episode`) calls for each step's frame:
    ``measure_guided`` if present (with the controller's :attr:`jaxvs.servo.Controller.prior`
    of the previous step; :meth:`Prior.none` at the first step), else ``measure_active``, else
    ``measure``. The frame that initialises the controller, and teach-by-showing's frames at
    the desired pose, go through ``measure`` (there is no prediction for them).
    """

    init: Callable[[jax.Array, Any], Any]
    measure: Callable[[Any, jax.Array, jax.Array], tuple[Any, Measurement]]
    measure_active: (
        Callable[[Any, jax.Array, jax.Array, jax.Array], tuple[Any, Measurement]] | None
    ) = None
    measure_guided: (
        Callable[[Any, jax.Array, jax.Array, Prior, jax.Array], tuple[Any, Measurement]] | None
    ) = None


@xb.full_precision
def stateless(fn: Callable[[jax.Array, jax.Array], Measurement]) -> Detector:
    """Wrap ``fn(key, T_co) -> Measurement`` as a :class:`Detector` with no state."""
    return Detector(init=lambda key, scenario: (), measure=lambda s, key, T_co: (s, fn(key, T_co)))


COVARIANCES = ("reported", "isotropic")
"""Which covariances a servo uses: the detector's own (``"reported"``, the paper's) or one per
frame (``"isotropic"``, :func:`isotropic`); the network detector's and ``jaxvs serve``'s
``covariance`` option take these values."""


@xb.full_precision
def isotropic(meas: Measurement) -> Measurement:
    """The frame's keypoints with one covariance each: ``s^2 I``, ``s^2`` the mean eigenvalue
    ``mean_i tr(Q_i) / 2`` over the reported keypoints (``mask``) whose covariance is usable
    (finite, symmetric, positive definite); a keypoint whose covariance is not keeps its own, so
    the filter and the PnP still leave it out.

    The frame keeps its overall uncertainty and loses the per-keypoint weights. For the shipped
    networks that is the better pose: their voting spread ranks keypoints weakly (Spearman 0.3-0.4
    with the actual error), and weighting by it lets a few confidently wrong keypoints steer the
    fit (``experiments/pnp_weighting.py``: median ADD of the PnP pose roughly halved on all five
    parts). ``z``, ``mask`` and ``frame_ok`` are unchanged; a frame with no keypoint gets ``I``.
    Jittable and vmappable; compose it onto a detector with :func:`map_measurements`.
    """
    good = xb.is_covariance2(meas.Q)
    m = meas.mask & good
    half_trace = 0.5 * (meas.Q[..., 0, 0] + meas.Q[..., 1, 1])  # (N,)
    n = jnp.sum(m, -1)
    s2 = jnp.sum(jnp.where(m, half_trace, 0.0), -1) / jnp.maximum(n, 1)
    s2 = jnp.where(n > 0, s2, 1.0).astype(meas.Q.dtype)
    eye = jnp.eye(2, dtype=meas.Q.dtype)
    Q = jnp.broadcast_to(s2[..., None, None, None] * eye, meas.Q.shape)
    # A keypoint reported without a usable covariance keeps its own, so the filter and the PnP
    # still leave it out, and it does not spoil the frame's mean.
    return dataclasses.replace(meas, Q=jnp.where(good[..., None, None], Q, meas.Q))


@xb.full_precision
def map_measurements(det: Detector, fn: Callable[[Measurement], Measurement]) -> Detector:
    """``det`` with ``fn`` applied to every :class:`Measurement` it returns (``measure``,
    ``measure_active`` and ``measure_guided`` alike; its state is untouched): e.g.
    ``map_measurements(det, isotropic)``.
    """

    def measure(state, key, T_co):
        state, meas = det.measure(state, key, T_co)
        return state, fn(meas)

    active = None
    if det.measure_active is not None:

        def active(state, key, T_co, on):
            state, meas = det.measure_active(state, key, T_co, on)
            return state, fn(meas)

    guided = None
    if det.measure_guided is not None:

        def guided(state, key, T_co, prior, on):
            state, meas = det.measure_guided(state, key, T_co, prior, on)
            return state, fn(meas)

    return Detector(init=det.init, measure=measure, measure_active=active, measure_guided=guided)
