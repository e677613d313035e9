"""Probabilistic PBVS (paper Section V): velocity, its covariance, entropy and uncertainty scaling.

PBVS law, eye-in-hand, ViSP's ``vpFeatureTranslation(cdMc)`` + ``vpFeatureThetaU(cdRc)`` with the
current interaction matrix::

    T_cdc = T_cdo T_co^-1,    v_c = -lambda [C_cdc^T t_cdc, theta u],    theta u = log(C_cdc).

The velocity covariance propagates the EKF posterior through the law, ``Sigma_v = J P J^T`` with
``J = d v_c / d dx`` at the estimate, taken with ``jax.jacfwd`` through the filter's own injection
(``t + dt``, ``exp(dphi^) C``), or in closed form (``jacobian="analytic"``, the same ``J`` to
rounding and about 4x cheaper; :func:`velocity_jacobian`). Its differential entropy is
``h = 0.5 ln((2 pi e)^6 det Sigma_v)`` nats, computed from a Cholesky factor.
"""

from __future__ import annotations

import math
from typing import Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs._checks import as_float, choice, concrete_values, finite_positive, real_scalar
from jaxvs.estimation import ekf
from jaxvs.lie import se3, so3

__all__ = [
    "pbvs_velocity",
    "pbvs_velocity_from_state",
    "velocity_jacobian",
    "velocity_covariance",
    "velocity_and_covariance",
    "VELOCITY_JACOBIANS",
    "entropy",
    "entropy_scale",
    "smooth_entropy_scale",
    "scale_velocity",
    "saturate",
    "VelocityJacobian",
]


@xb.full_precision
def pbvs_velocity(T_co, T_cdo, gain):
    """PBVS camera twist (6,) ``-gain [C_cdc^T t_cdc, log(C_cdc)]`` (m/s, rad/s for gain in 1/s).

    Args:
      T_co: current object pose in the camera frame (4, 4).
      T_cdo: desired object pose in the desired camera frame (4, 4).
      gain: ``lambda > 0``, 1/s.
    """
    T_co = as_float(T_co, "T_co", (4, 4))
    T_cdo = as_float(T_cdo, "T_cdo", (4, 4))
    gain = real_scalar(gain, "gain", jnp.result_type(T_co, T_cdo))
    T_cdc = T_cdo @ se3.inverse(T_co)
    C, t = se3.to_rt(T_cdc)
    return -gain * jnp.concatenate([C.T @ t, so3.log(C)])


def _state_and_target(state: ekf.EKFState, T_cdo):
    """The checked state and ``T_cdo`` (4, 4) in the state's dtype (so that every option
    computes in the filter's precision)."""
    state = ekf._check_state(state)
    return state, as_float(T_cdo, "T_cdo", (4, 4)).astype(state.t.dtype)


def _velocity_of_error(state: ekf.EKFState, T_cdo, gain):
    def v(dx):
        t, C = ekf.retract(state.t, state.C, dx)
        return pbvs_velocity(se3.from_rt(C, t), T_cdo, gain)

    return v


@xb.full_precision
def pbvs_velocity_from_state(state: ekf.EKFState, T_cdo, gain):
    """:func:`pbvs_velocity` at the filter's estimate (in the state's dtype)."""
    state, T_cdo = _state_and_target(state, T_cdo)
    return pbvs_velocity(ekf.pose(state), T_cdo, gain)


VelocityJacobian = Literal["jacfwd", "analytic"]
VELOCITY_JACOBIANS = get_args(VelocityJacobian)


def _jacobian_and_velocity(state: ekf.EKFState, T_cdo, gain):
    """``(J, v_c)`` from one ``jax.jacfwd`` pass: the velocity is its primal output (the
    injection of ``dx = 0`` is exact, so it equals :func:`pbvs_velocity_from_state`)."""
    state, T_cdo = _state_and_target(state, T_cdo)
    zero = jnp.zeros((6,), state.t.dtype)
    f = _velocity_of_error(state, T_cdo, gain)
    return jax.jacfwd(lambda dx: (f(dx), f(dx)), has_aux=True)(zero)


def _analytic_jacobian_and_velocity(state: ekf.EKFState, T_cdo, gain):
    """``(J, v_c)`` in closed form (see :func:`velocity_jacobian`)."""
    state, T_cdo = _state_and_target(state, T_cdo)
    gain = real_scalar(gain, "gain", state.t.dtype)
    C_cdo, t_cdo = T_cdo[:3, :3], T_cdo[:3, 3]
    a = xb.matvec(state.C, xb.matvec(C_cdo.T, t_cdo))
    thetau = so3.log(xb.matmul(C_cdo, state.C.T))
    v = -gain * jnp.concatenate([a - state.t, thetau])  # C_cdc^T t_cdc = a - t
    eye = jnp.eye(3, dtype=state.t.dtype)
    zero = jnp.zeros((3, 3), state.t.dtype)
    J = gain * jnp.block([[eye, so3.hat(a)], [zero, so3.right_jacobian_inv(thetau)]])
    return J, v


def _jacobian_fn(jacobian: VelocityJacobian):
    choice(jacobian, "jacobian", VELOCITY_JACOBIANS)
    return _jacobian_and_velocity if jacobian == "jacfwd" else _analytic_jacobian_and_velocity


@xb.full_precision
def velocity_jacobian(state: ekf.EKFState, T_cdo, gain, *, jacobian: VelocityJacobian = "jacfwd"):
    """``J = d v_c / d dx`` (6, 6) at the estimate, for the filter's injection
    ``t + dt``, ``exp(dphi^) C``.

    ``jacobian="jacfwd"`` (the default) differentiates the law through the injection with
    ``jax.jacfwd``; ``"analytic"`` is its closed form: with ``C_cdc = C_cdo C^T``,
    ``theta u = log(C_cdc)`` and ``a = C C_cdo^T t_cdo`` (so that ``C_cdc^T t_cdc = a - t``),

        J = gain [[I, a^], [0, J_r^-1(theta u)]],

    since ``exp(dphi^) a = a - a^ dphi`` to first order and ``C_cdc exp(-dphi^)`` moves
    ``theta u`` by ``-J_r^-1(theta u) dphi``. The two agree to rounding (tested); the closed form
    is cheaper (BENCHMARKS.md).
    """
    return _jacobian_fn(jacobian)(state, T_cdo, gain)[0]


@xb.full_precision
def velocity_covariance(state: ekf.EKFState, T_cdo, gain, *, jacobian: VelocityJacobian = "jacfwd"):
    """Velocity covariance ``Sigma_v = J P J^T`` (6, 6), (m/s, rad/s)^2; ``jacobian`` as in
    :func:`velocity_jacobian`."""
    state = ekf._check_state(state)
    J = velocity_jacobian(state, T_cdo, gain, jacobian=jacobian)
    return xb.sandwich(J, state.P)


@xb.full_precision
def velocity_and_covariance(
    state: ekf.EKFState, T_cdo, gain, *, jacobian: VelocityJacobian = "jacfwd"
):
    """``(v_c, Sigma_v)``: :func:`pbvs_velocity_from_state` and :func:`velocity_covariance` in
    one pass (with ``"jacfwd"``, the twist is the ``jacfwd``'s primal output, so the law is
    evaluated once). Either ``jacobian`` gives the same twist and ``Sigma_v`` to rounding (about 1e-7
    relative in float32), not bit for bit: a chaotic episode (PBVS on per-frame PnP under
    occlusion) may then take another path."""
    state = ekf._check_state(state)
    J, v = _jacobian_fn(jacobian)(state, T_cdo, gain)
    return v, xb.sandwich(J, state.P)


@xb.full_precision
def entropy(Sigma):
    """Differential entropy ``0.5 ln((2 pi e)^n det Sigma)`` of a Gaussian, nats.

    ``Sigma`` (..., n, n) SPD; the log-determinant comes from a Cholesky factor. A matrix that is
    not numerically positive definite gets ``+inf`` (unknown counts as maximally uncertain, so
    the uncertainty-aware scaling slows down), never NaN.
    """
    Sigma = as_float(Sigma, "Sigma", (None, None), batch=True)
    n = Sigma.shape[-1]
    if Sigma.shape[-2] != n:
        raise ValueError(f"Sigma must be square (..., n, n), got {tuple(Sigma.shape)}")
    logdet = xb.logdet_spd(xb.symmetrize(Sigma))
    h = 0.5 * (n * math.log(2 * math.pi * math.e) + logdet)
    return jnp.where(jnp.isfinite(h), h, jnp.inf)


@xb.full_precision
def entropy_scale(h, threshold, slow_factor=0.1):
    """The paper's rule: ``slow_factor`` when ``h > threshold`` (nats), else 1."""
    h = jnp.asarray(h)
    dtype = h.dtype if jnp.issubdtype(h.dtype, jnp.floating) else jnp.result_type(float)
    slow = jnp.asarray(slow_factor, dtype)
    return jnp.where(h > threshold, slow, jnp.ones_like(slow))


@xb.full_precision
def smooth_entropy_scale(h, threshold, width=1.0, slow_factor=0.1):
    """Smooth variant: ``slow + (1 - slow) sigmoid((threshold - h) / width)``; ``width`` in nats.

    Continuous in ``h`` (no velocity jumps when the entropy hovers at the threshold); tends to
    the hard rule as ``width -> 0``. ``width`` must be finite and > 0 (a ValueError otherwise,
    when it is a Python or NumPy number).
    """
    finite_positive(width, "width", " (nats)")
    s = jax.nn.sigmoid((threshold - h) / width)
    return slow_factor + (1.0 - slow_factor) * s


@xb.full_precision
def scale_velocity(v_c, h, threshold, slow_factor=0.1, smooth_width=None):
    """Uncertainty-aware velocity: ``(v_c * s, s)`` with ``s`` from the entropy ``h``.

    ``smooth_width=None`` uses the paper's hard threshold, a number (nats, finite and > 0) the
    smooth variant.
    """
    v_c = as_float(v_c, "v_c", (6,), batch=True)
    if smooth_width is None:
        s = entropy_scale(h, threshold, slow_factor)
    else:
        finite_positive(smooth_width, "smooth_width", " (nats)")
        s = smooth_entropy_scale(h, threshold, smooth_width, slow_factor)
    s = jnp.asarray(s, v_c.dtype)
    return v_c * s[..., None], s


@xb.full_precision
def saturate(v_c, v_max):
    """A twist scaled into a velocity box by one factor, as ViSP's ``vpRobot::saturateVelocities``.

    ``v_c * s`` with the largest ``s <= 1`` such that ``|s v_i| <= v_max_i`` on every axis. One
    factor for the whole twist keeps its direction (a PBVS command stays on the geodesic path),
    where a per-axis clip turns it towards a corner of the box.

    Args:
      v_c: (..., N) twists (``N = 6`` for ``[v_p, w]``, but any length works).
      v_max: (N,) or a scalar, per-axis limits (> 0; m/s for the translation, rad/s for the
        rotation); an ``inf`` entry leaves that axis unlimited.

    Returns:
      (..., N) the scaled twists. A non-finite entry in a twist gives that twist's zero (inside
      jit there is no error to raise).

    Raises:
      ValueError: a concrete ``v_max`` with an entry that is not > 0 (NaN included).
    """
    lim = concrete_values(v_max, "v_max")
    if lim is not None and not np.all(lim > 0):
        raise ValueError(f"v_max must be > 0 on every axis (inf: no limit), got {lim}")
    v_c = jnp.asarray(v_c)
    if not jnp.issubdtype(v_c.dtype, jnp.floating):
        v_c = v_c.astype(jnp.result_type(float))
    bound = jnp.asarray(v_max, v_c.dtype)
    if bound.ndim > 1 or (bound.ndim == 1 and bound.shape[0] != v_c.shape[-1]):
        raise ValueError(
            f"v_max must be a scalar or have shape ({v_c.shape[-1]},) to match v_c's last axis, "
            f"got shape {tuple(bound.shape)}"
        )
    ax = jnp.abs(v_c)
    # Double where: the untaken branch's divisor is 1, so no 0 (or tiny) divisor puts an inf
    # into a reverse-mode gradient (a twist with a zero entry, or the zero twist).
    over = ax > bound
    ratio = jnp.where(over, bound / jnp.where(over, ax, 1.0), 1.0)
    s = jnp.minimum(jnp.min(ratio, axis=-1, keepdims=True), 1.0)
    finite = jnp.all(jnp.isfinite(v_c), axis=-1, keepdims=True)
    return jnp.where(finite, v_c * s, jnp.zeros_like(v_c))
