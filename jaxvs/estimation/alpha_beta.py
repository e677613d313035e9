"""A constant-velocity alpha-beta filter of a pose on SE(3): what a practitioner puts after a
per-frame pose estimate before reaching for a Kalman filter.

The state is a pose ``T = (C, t)`` and its rate ``w = [w_t, w_phi]`` (6,) in the filter's error
state (:mod:`jaxvs.ekf`: ``t + dt``, ``exp(dphi^) C``; CONVENTIONS.md), per second. Each frame,
with the period ``dt`` and a measured pose ``T_m``:

1. predict at constant velocity: ``t_p = t + w_t dt``, ``C_p = exp((w_phi dt)^) C``;
2. the residual ``r = [t_m - t_p, log(C_m C_p^T)]``;
3. correct: ``t = t_p + alpha r_t``, ``C = exp((alpha r_phi)^) C_p``, ``w = w + (beta / dt) r``.

A frame without a measurement coasts on the prediction. The gains are constants (no covariance
is propagated): with white measurement noise of covariance ``R`` on a still pose, the filtered
pose's covariance settles at ``variance_factor(alpha, beta) R``, Kalata's steady state
(:func:`variance_factor`). ``alpha = 1, beta = 0`` passes the measurement through.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs.lie import so3

__all__ = ["AlphaBetaState", "init", "predict", "update", "variance_factor", "check_gains"]


class AlphaBetaState(NamedTuple):
    """``t`` (3,) m, ``C`` (3, 3), ``w`` (6,) the rate ``[w_t (m/s), w_phi (rad/s)]``."""

    t: jax.Array
    C: jax.Array
    w: jax.Array


@xb.full_precision
def check_gains(alpha, beta) -> tuple[float, float]:
    """``(alpha, beta)`` as floats, or a ValueError naming the bad one: ``0 < alpha <= 1`` and
    ``0 <= beta < 4 - 2 alpha`` (the filter's stability region)."""
    alpha, beta = float(alpha), float(beta)
    if not (math.isfinite(alpha) and 0.0 < alpha <= 1.0):
        raise ValueError(f"alpha must lie in (0, 1], got {alpha!r}")
    if not (math.isfinite(beta) and 0.0 <= beta < 4.0 - 2.0 * alpha):
        raise ValueError(
            f"beta must lie in [0, 4 - 2 alpha) = [0, {4 - 2 * alpha:g}), got {beta!r}"
        )
    return alpha, beta


@xb.full_precision
def variance_factor(alpha: float, beta: float) -> float:
    """Steady-state variance of the filtered pose over the measurement's, for white noise:
    ``(2 alpha^2 + beta (2 - 3 alpha)) / (alpha (4 - 2 alpha - beta))`` (1 at ``alpha = 1,
    beta = 0``)."""
    alpha, beta = check_gains(alpha, beta)
    return (2 * alpha**2 + beta * (2 - 3 * alpha)) / (alpha * (4 - 2 * alpha - beta))


@xb.full_precision
def init(t, C) -> AlphaBetaState:
    """The state at a first pose ``(t (3,), C (3, 3))``, at rest."""
    t = jnp.asarray(t)
    return AlphaBetaState(t=t, C=jnp.asarray(C, t.dtype), w=jnp.zeros((6,), t.dtype))


@xb.full_precision
def predict(state: AlphaBetaState, dt: float) -> tuple[jax.Array, jax.Array]:
    """The constant-velocity prediction ``(t_p (3,), C_p (3, 3))`` one period ``dt`` ahead."""
    return state.t + state.w[:3] * dt, so3.exp(state.w[3:] * dt) @ state.C


@xb.full_precision
def update(state: AlphaBetaState, t_m, C_m, ok, dt: float, alpha: float, beta: float):
    """One frame: predict, and correct by the measured pose ``(t_m (3,), C_m (3, 3))`` where
    ``ok`` (() bool); coast on the prediction elsewhere. Jittable; ``dt``, ``alpha`` and
    ``beta`` are Python floats (validated by the caller, :func:`check_gains`)."""
    t_p, C_p = predict(state, dt)
    r = jnp.concatenate([t_m - t_p, so3.log(C_m @ C_p.T)])
    r = jnp.where(ok & jnp.all(jnp.isfinite(r)), r, 0.0)
    return AlphaBetaState(
        t=t_p + alpha * r[:3],
        C=so3.exp(alpha * r[3:]) @ C_p,
        w=state.w + (beta / dt) * r,
    )
