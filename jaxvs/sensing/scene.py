"""The synthetic detectors, standing in for the keypoint network in large batches: they project
the true keypoints and corrupt them the way a voting network fails (Gaussian noise, gross outliers
reported with an over-confident covariance, dropouts), all as a pure function of a PRNG key.
:func:`synthetic` draws one frame at fixed rates (:class:`SyntheticNoise`); :func:`scene_detector`
follows a scenario's :class:`Conditions` (:data:`NORMAL`, :data:`ADVERSE`): occluders, lighting
bursts, clutter, noise that persists over an episode."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs._checks import as_float, int_at_least, real_number
from jaxvs.lie import se3
from jaxvs.sensing import camera, raycast
from jaxvs.sensing.measurement import Detector, Measurement


@dataclasses.dataclass(frozen=True)
class SyntheticNoise:
    """Rates of the synthetic detector (defaults: a well-working detector, normal conditions).

    A pytree: the rates and ``min_depth`` are its leaves, ``width`` and ``height`` static, so
    one compiled program serves every noise level (pass it to a jitted function, or ``vmap``
    over a batch of rates, e.g. ``jax.vmap(lambda s: synthetic(key, T_co, X_o, K,
    SyntheticNoise(sigma_px=s)))``). It is also hashable, for ``static_argnames``.

    Attributes:
      sigma_px: standard deviation of the pixel noise, px (isotropic).
      p_outlier: probability that a keypoint is a gross outlier (uniform in the image) reported
        with the nominal covariance (over-confident, as a confused voting field is).
      p_dropout: probability that a keypoint is missing.
      p_frame_drop: probability that the whole frame is dropped.
      width, height: image size, px; keypoints projecting outside are not reported.
      min_depth: keypoints closer than this (m) are not reported.

    Raises:
      ValueError: ``sigma_px`` not a finite number > 0 (the reported covariance is
        ``sigma_px^2 I``, and a zero covariance marks every keypoint invalid: use a small value
        for near-exact keypoints), a probability outside [0, 1], ``width`` or ``height`` not an
        int >= 1, ``min_depth`` not a finite number.
    """

    sigma_px: float = 1.0
    p_outlier: float = 0.0
    p_dropout: float = 0.0
    p_frame_drop: float = 0.0
    width: int = camera.D435_SIZE[0]
    height: int = camera.D435_SIZE[1]
    min_depth: float = 0.02

    def __post_init__(self):
        # Scalars or arrays (a batch of rates to vmap over); traced values (a noise built inside
        # a jitted or vmapped function) pass unchecked.
        def concrete(name):
            x = getattr(self, name)
            if isinstance(x, jax.core.Tracer):
                return None
            a = np.asarray(x) if not isinstance(x, (str, bytes)) else np.asarray(None)
            if a.dtype.kind not in "iuf":
                raise ValueError(f"{name} must be a real number (or an array of them), got {x!r}")
            return a.astype(float)

        sigma = concrete("sigma_px")
        if sigma is not None and not np.all(np.isfinite(sigma) & (sigma > 0.0)):
            raise ValueError(
                f"sigma_px must be a finite number > 0, got {self.sigma_px!r}: the reported "
                "covariance is sigma_px^2 I, and a zero one marks every keypoint invalid (use a "
                "small value, e.g. 1e-6, for near-exact keypoints)"
            )
        for name in ("p_outlier", "p_dropout", "p_frame_drop"):
            p = concrete(name)
            if p is not None and not np.all((p >= 0.0) & (p <= 1.0)):
                raise ValueError(
                    f"{name} must be a probability in [0, 1], got {getattr(self, name)!r}"
                )
        for name in ("width", "height"):
            int_at_least(getattr(self, name), name, 1)
        d = concrete("min_depth")
        if d is not None and not np.all(np.isfinite(d)):
            raise ValueError(f"min_depth must be a finite number, got {self.min_depth!r}")


def _register_checked_dataclass(cls, data_fields, meta_fields=()):
    """Register a frozen dataclass whose constructor validates as a pytree that is rebuilt
    without it: JAX rebuilds pytrees with placeholder leaves (vmap's in_axes, tree prefixes,
    ``jax.tree.map(lambda _: 0, x)``), which the checks would refuse. Validation is the
    constructor's job, for values a user writes."""

    def flatten(x):
        return tuple(getattr(x, f) for f in data_fields), tuple(getattr(x, f) for f in meta_fields)

    def unflatten(aux, children):
        x = object.__new__(cls)
        for name, value in zip(data_fields, children, strict=True):
            object.__setattr__(x, name, value)
        for name, value in zip(meta_fields, aux, strict=True):
            object.__setattr__(x, name, value)
        return x

    jax.tree_util.register_pytree_node(cls, flatten, unflatten)
    return cls


_register_checked_dataclass(
    SyntheticNoise,
    ("sigma_px", "p_outlier", "p_dropout", "p_frame_drop", "min_depth"),
    ("width", "height"),
)


@xb.full_precision
def project_model(T_co, X_o, K):
    """True pixels (N, 2) and depths (N,) of model keypoints ``X_o`` (N, 3) at pose ``T_co``."""
    p_c = se3.transform(T_co[None], X_o)
    return camera.project(K, p_c), p_c[:, 2]


@xb.full_precision
def synthetic(key, T_co, X_o, K, noise: SyntheticNoise = SyntheticNoise()) -> Measurement:
    """Synthetic keypoints of the true pose ``T_co`` (4, 4): projection + noise + failures."""
    X_o = as_float(X_o, "X_o", (None, 3))
    dtype = X_o.dtype
    k_noise, k_out, k_pos, k_drop, k_frame = jax.random.split(key, 5)
    uv, depth = project_model(T_co, X_o, K)
    n = X_o.shape[0]
    z = uv + noise.sigma_px * jax.random.normal(k_noise, uv.shape, dtype)
    outlier = jax.random.uniform(k_out, (n,)) < noise.p_outlier
    size = jnp.array([noise.width, noise.height], dtype)
    z = jnp.where(outlier[:, None], jax.random.uniform(k_pos, (n, 2), dtype) * size, z)
    seen = (depth > noise.min_depth) & camera.in_image(
        jnp.where(depth[:, None] > 0, uv, -1.0), noise.width, noise.height
    )
    present = seen & (jax.random.uniform(k_drop, (n,)) >= noise.p_dropout)
    frame_ok = jax.random.uniform(k_frame, ()) >= noise.p_frame_drop
    mask = present & frame_ok
    z = xb.materialize(jnp.where(mask[:, None], z, 0.0))  # once, not per consumer
    Q = jnp.broadcast_to(jnp.eye(2, dtype=dtype) * noise.sigma_px**2, (n, 2, 2))
    return Measurement(z=z, Q=Q, mask=mask, frame_ok=frame_ok & jnp.any(mask))


@dataclasses.dataclass(frozen=True)
class Conditions:
    """Per-trial rates of the scene detector (a pytree of scalars, so conditions are data and one
    compiled program serves them all). Defaults: :data:`NORMAL`; see :data:`ADVERSE`.

    Attributes:
      sigma_px: median keypoint noise standard deviation, px.
      sigma_spread: log-normal spread of each keypoint's noise scale, frame to frame.
      anisotropy: largest axis ratio of a keypoint's noise ellipse (random orientation); the
        reported covariance is the true one (a calibrated detector, PVNet-like ellipses).
      p_dropout: probability a keypoint is missing.
      p_outlier: probability a keypoint is a gross outlier (uniform in the image) reported with
        its nominal covariance (over-confident).
      p_occluded_missing: an occluded keypoint is missing with this probability, else reported
        displaced by ``occluded_offset_px`` x U(0.3, 1) in a random direction with the nominal
        covariance (voting on the occluder's pixels produces a confident wrong answer).
      occluded_offset_px: scale of the displacement of occluded keypoints, px.
      p_burst_start: per-frame probability that a lighting-change burst starts.
      burst_frames: mean burst length, frames (geometric).
      burst_noise_factor: noise multiplier during a burst (reported covariance not inflated).
      burst_outlier: outlier probability during a burst.
      p_clutter: probability a keypoint is attracted to the scene's distractor (reported at the
        distractor's projection plus noise: temporally consistent spurious keypoints).
      p_frame_drop: probability a frame is dropped (no keypoints).
    """

    sigma_px: float = 1.0
    sigma_spread: float = 0.3
    anisotropy: float = 2.0
    p_dropout: float = 0.01
    p_outlier: float = 0.0
    p_occluded_missing: float = 0.5
    occluded_offset_px: float = 40.0
    p_burst_start: float = 0.0
    burst_frames: float = 15.0
    burst_noise_factor: float = 4.0
    burst_outlier: float = 0.2
    p_clutter: float = 0.0
    p_frame_drop: float = 0.0

    def __post_init__(self):
        # Python and NumPy numbers only: traced or array rates (a batch of conditions, or
        # scenarios.sample's per-trial ones) pass unchecked.
        def check(name, ok, what):
            x = getattr(self, name)
            if isinstance(x, bool) or not isinstance(x, int | float | np.integer | np.floating):
                return
            if not (math.isfinite(x) and ok(float(x))):
                raise ValueError(f"{name} must be {what}, got {x!r}")

        for name in ("sigma_px", "occluded_offset_px", "burst_noise_factor"):
            check(name, lambda v: v > 0, "a finite number > 0")
        check("sigma_spread", lambda v: v >= 0, "a finite number >= 0")
        check("anisotropy", lambda v: v >= 1, "an axis ratio >= 1")
        check("burst_frames", lambda v: v >= 1, "a mean length >= 1 frame")
        for f in dataclasses.fields(self):
            if f.name.startswith("p_") or f.name == "burst_outlier":
                check(f.name, lambda v: 0 <= v <= 1, "a probability in [0, 1]")

    def astype(self, dtype) -> Conditions:
        return jax.tree.map(lambda x: jnp.asarray(x, dtype), self)


_register_checked_dataclass(Conditions, tuple(f.name for f in dataclasses.fields(Conditions)))


NORMAL = Conditions()
"""Controlled settings: 1 px median noise, 1 % dropouts, no occlusion, bursts or clutter."""

ADVERSE = Conditions(
    sigma_px=1.5,
    p_dropout=0.03,
    p_outlier=0.02,
    p_burst_start=0.005,
    p_clutter=0.02,
    p_frame_drop=0.02,
)
"""Adverse settings: occluders in the scene (see :mod:`jaxvs.scenarios`), 1.5 px noise, about
1.5 lighting bursts of 0.5 s per 10 s episode (4x noise, 20 % outliers), 2 % of keypoints pulled to
a distractor, 2 % i.i.d. outliers, 3 % dropouts, 2 % dropped frames."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SceneDetectorState:
    burst_left: jax.Array
    conditions: Conditions
    occluders: Any
    distractor: jax.Array
    bias: jax.Array
    bias_cov: jax.Array


def _noise_covariances(key, n, cond: Conditions, scale, dtype):
    """Per-keypoint anisotropic covariances ``R diag(a^2, b^2) R^T`` (n, 2, 2)."""
    k1, k2, k3 = jax.random.split(key, 3)
    s = cond.sigma_px * scale * jnp.exp(cond.sigma_spread * jax.random.normal(k1, (n,), dtype))
    ratio = 1.0 + (cond.anisotropy - 1.0) * jax.random.uniform(k2, (n,), dtype)
    a, b = s * jnp.sqrt(ratio), s / jnp.sqrt(ratio)
    th = jax.random.uniform(k3, (n,), dtype, 0.0, jnp.pi)
    c, si = jnp.cos(th), jnp.sin(th)
    R = jnp.stack([jnp.stack([c, -si], -1), jnp.stack([si, c], -1)], -2)
    D = jnp.stack([jnp.stack([a * a, 0 * a], -1), jnp.stack([0 * a, b * b], -1)], -2)
    return R @ D @ jnp.swapaxes(R, -1, -2)


@xb.full_precision
def scene_detector(
    X_o,
    K,
    width: int = camera.D435_SIZE[0],
    height: int = camera.D435_SIZE[1],
    min_depth: float = 0.02,
    persistent: float = 0.0,
) -> Detector:
    """The synthetic stand-in for the keypoint network under a scenario's conditions.

    The scenario (e.g. :func:`jaxvs.scenarios.sample`) supplies ``conditions``
    (:class:`Conditions`), ``occluders`` (:class:`jaxvs.raycast.Boxes`, object frame) and a
    ``distractor`` point (3,) (object frame). Keypoints hidden by an occluder (ray cast from the
    camera centre) are missing or confidently wrong; lighting bursts are a two-state Markov
    process carried in the detector state.

    ``persistent`` (static, in [0, 1]) is the fraction ``f`` of the keypoint noise's variance
    that persists over the episode: the error is ``sqrt(1 - f) e_t + sqrt(f) b``, with ``e_t ~
    N(0, Q_t)`` the per-frame noise of the conditions and ``b ~ N(0, Q_b)`` drawn once per
    keypoint and episode, ``Q_b`` from the same distribution as ``Q_t`` (bursts scale ``e_t``
    only). The reported covariance is the error's, ``(1 - f) Q_t + f Q_b``, so each frame is
    calibrated and the marginal error does not depend on ``f``; what ``f`` changes is the
    correlation between frames. 0 (the default, Table I's model): white noise, which a filter
    averages away while the camera stands still; 1: a network's error at one view, the same in
    every frame of it (a filter that takes frames as independent grows over-confident).
    """
    persistent_in = persistent
    persistent = real_number(persistent, "persistent")
    if not 0.0 <= persistent <= 1.0:
        raise ValueError(f"persistent must be a fraction in [0, 1], got {persistent_in!r}")
    int_at_least(width, "width", 1)
    int_at_least(height, "height", 1)
    if not math.isfinite(real_number(min_depth, "min_depth")):
        raise ValueError(f"min_depth must be a finite number, got {min_depth!r}")

    X_o = as_float(X_o, "X_o", (None, 3))
    dtype = X_o.dtype
    K = jnp.asarray(K, dtype)
    n = X_o.shape[0]
    size = jnp.array([width, height], dtype)

    def init(key, scenario):
        return _scene_init(key, scenario, n, dtype, persistent)

    def measure(st: SceneDetectorState, key, T_co):
        return _scene_measure(st, key, T_co, X_o, K, size, width, height, min_depth, persistent)

    return Detector(init=init, measure=measure)


def _scene_init(key, scenario, n: int, dtype, persistent: float) -> SceneDetectorState:
    """The scene detector's state at an episode's start (:func:`scene_detector`'s ``init``)."""
    c = scenario.conditions.astype(dtype)
    if persistent:
        k_cov, k_bias = jax.random.split(key)
        bias_cov = _noise_covariances(k_cov, n, c, 1.0, dtype)
        bias = (xb.cholesky(bias_cov) @ jax.random.normal(k_bias, (n, 2, 1), dtype))[..., 0]
    else:  # nothing carried (zero-size arrays): white noise has no per-episode bias
        bias, bias_cov = jnp.zeros((0, 2), dtype), jnp.zeros((0, 2, 2), dtype)
    return SceneDetectorState(
        burst_left=jnp.zeros((), jnp.int32),
        conditions=c,
        occluders=scenario.occluders,
        distractor=jnp.asarray(scenario.distractor, dtype),
        bias=bias,
        bias_cov=bias_cov,
    )


def _scene_measure(
    st: SceneDetectorState, key, T_co, X_o, K, size, width, height, min_depth, persistent
):
    """One frame of the scene detector (:func:`scene_detector`'s ``measure``): ``(state,
    Measurement)`` at the true pose ``T_co`` (4, 4), ``size`` the ``(width, height)`` array."""
    dtype = X_o.dtype
    n = X_o.shape[0]
    c = st.conditions
    ks = jax.random.split(key, 12)
    # Lighting bursts: start with p_burst_start, last a geometric number of frames.
    start = (st.burst_left <= 0) & (jax.random.uniform(ks[0]) < c.p_burst_start)
    length = jnp.ceil(
        jnp.log(jax.random.uniform(ks[1], (), dtype, 1e-6, 1.0)) / jnp.log1p(-1.0 / c.burst_frames)
    ).astype(jnp.int32)
    burst_left = jnp.where(start, jnp.maximum(length, 1), jnp.maximum(st.burst_left - 1, 0))
    in_burst = burst_left > 0

    uv, depth = project_model(T_co, X_o, K)
    Q = _noise_covariances(ks[2], n, c, 1.0, dtype)
    noise_scale = jnp.where(in_burst, c.burst_noise_factor, 1.0)
    Lq = xb.cholesky(Q)  # closed form: no LAPACK call in the scan
    e = (Lq @ jax.random.normal(ks[3], (n, 2, 1), dtype))[..., 0]
    if persistent:
        z = uv + noise_scale * (math.sqrt(1.0 - persistent) * e)
        z = z + math.sqrt(persistent) * st.bias
        Q = (1.0 - persistent) * Q + persistent * st.bias_cov
    else:
        z = uv + noise_scale * e

    # Occlusion by the scene's boxes (object frame).
    C, t = se3.to_rt(T_co)
    centre_o = -C.T @ t
    hidden = raycast.occluded(centre_o, X_o, st.occluders)
    hidden_missing = hidden & (jax.random.uniform(ks[4], (n,)) < c.p_occluded_missing)
    ang = jax.random.uniform(ks[5], (n,), dtype, 0.0, 2 * jnp.pi)
    mag = c.occluded_offset_px * jax.random.uniform(ks[6], (n,), dtype, 0.3, 1.0)
    shift = jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1) * mag[:, None]
    z = jnp.where((hidden & ~hidden_missing)[:, None], uv + shift, z)

    # Clutter: keypoints pulled to the distractor's projection.
    p_d = C @ st.distractor + t
    uv_d = camera.project(K, p_d)
    # (A distractor behind the camera projects to a mirrored pixel: it attracts nothing.)
    clutter = (jax.random.uniform(ks[7], (n,)) < c.p_clutter) & (p_d[2] > min_depth)
    z = jnp.where(clutter[:, None], uv_d + c.sigma_px * jax.random.normal(ks[8], (n, 2), dtype), z)

    # Gross outliers (more during bursts).
    p_out = jnp.where(in_burst, jnp.maximum(c.p_outlier, c.burst_outlier), c.p_outlier)
    outlier = jax.random.uniform(ks[9], (n,)) < p_out
    z = jnp.where(outlier[:, None], jax.random.uniform(ks[10], (n, 2), dtype) * size, z)

    seen = (depth > min_depth) & camera.in_image(
        jnp.where(depth[:, None] > 0, uv, -1.0), width, height
    )
    dropped = jax.random.uniform(ks[11], (n + 1,))
    present = seen & ~hidden_missing & (dropped[:n] >= c.p_dropout)
    frame_ok = dropped[n] >= c.p_frame_drop
    reported = present & frame_ok & camera.in_image(z, width, height)
    z = xb.materialize(jnp.where(reported[:, None], z, 0.0))
    Q = jnp.where(reported[:, None, None], Q, jnp.eye(2, dtype=dtype))
    meas = Measurement(z=z, Q=Q, mask=reported, frame_ok=frame_ok & jnp.any(reported))
    state = dataclasses.replace(st, burst_left=burst_left)
    return state, meas
