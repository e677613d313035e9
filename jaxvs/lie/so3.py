"""SO(3): the rotation group, its Lie algebra so(3) and their Jacobians.

Conventions (CONVENTIONS.md, Barfoot's "State Estimation for Robotics"):

- ``hat(phi)`` is the skew matrix with ``hat(phi) @ x == cross(phi, x)``; ``vee`` inverts it.
- ``exp(phi) = I + sin(t)/t phi^ + (1 - cos t)/t^2 phi^2`` with ``t = |phi|`` (Rodrigues).
- ``log(C)`` returns ``phi`` with ``|phi| <= pi`` (the axis-angle vector ``theta u``).
- ``J_l(phi) = I + (1 - cos t)/t^2 phi^ + (t - sin t)/t^3 phi^2`` so that
  ``exp(phi + d) ~= exp(J_l(phi) d) exp(phi)``; ``J_r(phi) = J_l(-phi) = J_l(phi)^T`` so that
  ``exp(phi + d) ~= exp(phi) exp(J_r(phi) d)``.

Every coefficient switches to its Taylor series below a dtype-dependent angle and uses the
"double where" pattern, so values and gradients are exact and finite at ``t = 0``; ``log`` goes
through a unit quaternion (Shepperd's method) and ``atan2``, so it is accurate and differentiable
near and at ``t = pi``. All functions accept leading batch dimensions: ``phi`` (..., 3),
``C`` (..., 3, 3).
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs._checks import as_float

__all__ = [
    "hat",
    "vee",
    "exp",
    "log",
    "left_jacobian",
    "left_jacobian_inv",
    "right_jacobian",
    "right_jacobian_inv",
    "renormalize",
]


def _small_angle(dtype) -> float:
    """Angle (rad) below which the Taylor series (to t^12) replace the closed forms.

    Chosen where the series' truncation error meets the closed forms' cancellation error
    (about 0.3 rad in float64, 1 rad in float32).
    """
    return 0.3 if jnp.finfo(dtype).bits >= 64 else 1.0


def _angle_terms(phi):
    """``(t2, small, t)`` with ``t`` safe to differentiate (1 where the series are used)."""
    t2 = xb.small_sum(phi * phi, -1)
    small = t2 < _small_angle(phi.dtype) ** 2
    t = jnp.sqrt(jnp.where(small, jnp.ones_like(t2), t2))
    return t2, small, t


def _series(t2, coeffs):
    """Evaluate ``sum_k coeffs[k] * t2**k`` by Horner's rule."""
    out = jnp.full_like(t2, coeffs[-1])
    for c in coeffs[-2::-1]:
        out = out * t2 + c
    return out


# Taylor coefficients in t^2, to t^12: at the float64 switch (t = 0.3) the first omitted term is
# below 1e-19 in each, so series and closed form agree to the last bit (to t^8 only, sin(t)/t was
# off by 1.5e-13 there and its derivative by 5e-12).
# sin t / t,  (1 - cos t) / t^2,  (t - sin t) / t^3,  1/t^2 - cot(t/2) / (2t):
_SIN_T = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(7))
_ONE_MINUS_COS = tuple((-1) ** k / math.factorial(2 * k + 2) for k in range(7))
_T_MINUS_SIN = tuple((-1) ** k / math.factorial(2 * k + 3) for k in range(7))
_JINV = (1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160, 691 / 1307674368000)
_JINV += (1 / 74724249600,)


def _coef_a(t2, small, t):
    """``sin(t) / t``."""
    return jnp.where(small, _series(t2, _SIN_T), jnp.sin(t) / t)


def _coef_b(t2, small, t):
    """``(1 - cos t) / t^2``, written as ``2 sin^2(t/2) / t^2`` (no cancellation)."""
    s = jnp.sin(0.5 * t) / t
    return jnp.where(small, _series(t2, _ONE_MINUS_COS), 2.0 * s * s)


def _coef_c(t2, small, t):
    """``(t - sin t) / t^3``."""
    return jnp.where(small, _series(t2, _T_MINUS_SIN), (t - jnp.sin(t)) / (t * t * t))


def _coef_d(t2, small, t):
    """``1/t^2 - (1 + cos t) / (2 t sin t)`` = ``1/t^2 - cot(t/2) / (2 t)``; finite at t = pi."""
    half = 0.5 * t
    exact = 1.0 / (t * t) - jnp.cos(half) / (2.0 * t * jnp.sin(half))
    return jnp.where(small, _series(t2, _JINV), exact)


@xb.full_precision
def hat(phi):
    """Skew-symmetric matrix of ``phi`` (..., 3) -> (..., 3, 3): ``hat(a) @ b = a x b``."""
    phi = as_float(phi, "phi", (3,), batch=True)
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], axis=-1),
            jnp.stack([z, zero, -x], axis=-1),
            jnp.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


@xb.full_precision
def vee(W):
    """Inverse of :func:`hat`: (..., 3, 3) -> (..., 3), from the antisymmetric part of ``W``."""
    W = as_float(W, "W", (3, 3), batch=True)
    return 0.5 * jnp.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=-1,
    )


def _eye_like(phi):
    return jnp.broadcast_to(jnp.eye(3, dtype=phi.dtype), phi.shape[:-1] + (3, 3))


def _poly(phi, c1, c2):
    """``I + c1 phi^ + c2 phi^2`` with scalar coefficients (...,)."""
    W = hat(phi)
    W2 = W @ W
    return _eye_like(phi) + c1[..., None, None] * W + c2[..., None, None] * W2


@xb.full_precision
def exp(phi):
    """Rotation matrix ``exp(phi^)`` (..., 3, 3) of an axis-angle vector ``phi`` (..., 3), rad."""
    phi = as_float(phi, "phi", (3,), batch=True)
    t2, small, t = _angle_terms(phi)
    return _poly(phi, _coef_a(t2, small, t), _coef_b(t2, small, t))


@xb.full_precision
def left_jacobian(phi):
    """Left Jacobian ``J_l(phi) = I + (1-cos t)/t^2 phi^ + (t - sin t)/t^3 phi^2`` (..., 3, 3)."""
    phi = as_float(phi, "phi", (3,), batch=True)
    t2, small, t = _angle_terms(phi)
    return _poly(phi, _coef_b(t2, small, t), _coef_c(t2, small, t))


@xb.full_precision
def left_jacobian_inv(phi):
    """``J_l(phi)^-1 = I - phi^/2 + (1/t^2 - (1+cos t)/(2 t sin t)) phi^2`` (..., 3, 3).

    Finite for ``|phi| < 2 pi`` (singular at 2 pi, outside the range of :func:`log`).
    """
    phi = as_float(phi, "phi", (3,), batch=True)
    t2, small, t = _angle_terms(phi)
    return _poly(phi, jnp.full_like(t2, -0.5), _coef_d(t2, small, t))


@xb.full_precision
def right_jacobian(phi):
    """Right Jacobian ``J_r(phi) = J_l(-phi)``: ``exp(phi + d) ~= exp(phi) exp(J_r(phi) d)``."""
    return left_jacobian(-as_float(phi, "phi", (3,), batch=True))


@xb.full_precision
def right_jacobian_inv(phi):
    """``J_r(phi)^-1 = J_l(-phi)^-1`` (..., 3, 3)."""
    return left_jacobian_inv(-as_float(phi, "phi", (3,), batch=True))


def _quaternion(C):
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix (Shepperd's method).

    All four branches are evaluated with guarded square roots so that neither the chosen value
    nor the gradient of an unchosen branch is NaN.
    """
    r00, r01, r02 = C[..., 0, 0], C[..., 0, 1], C[..., 0, 2]
    r10, r11, r12 = C[..., 1, 0], C[..., 1, 1], C[..., 1, 2]
    r20, r21, r22 = C[..., 2, 0], C[..., 2, 1], C[..., 2, 2]
    tr = r00 + r11 + r22
    # 4 * (the squared quaternion component each branch divides by).
    d = jnp.stack([1 + tr, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], -1)
    best = xb.small_argmax(d)
    # The chosen entry is >= 1 (the four sum to 4); guard the others against sqrt of <= 0.
    s = 2.0 * jnp.sqrt(jnp.where(d > 0.25, d, jnp.ones_like(d)))  # 4 * component
    q_w = jnp.stack(
        [s[..., 0] / 4, (r21 - r12) / s[..., 0], (r02 - r20) / s[..., 0], (r10 - r01) / s[..., 0]],
        -1,
    )
    q_x = jnp.stack(
        [(r21 - r12) / s[..., 1], s[..., 1] / 4, (r01 + r10) / s[..., 1], (r02 + r20) / s[..., 1]],
        -1,
    )
    q_y = jnp.stack(
        [(r02 - r20) / s[..., 2], (r01 + r10) / s[..., 2], s[..., 2] / 4, (r12 + r21) / s[..., 2]],
        -1,
    )
    q_z = jnp.stack(
        [(r10 - r01) / s[..., 3], (r02 + r20) / s[..., 3], (r12 + r21) / s[..., 3], s[..., 3] / 4],
        -1,
    )
    b = best[..., None]
    q = jnp.where(b == 0, q_w, jnp.where(b == 1, q_x, jnp.where(b == 2, q_y, q_z)))
    return jnp.where(q[..., :1] < 0, -q, q)


@xb.full_precision
def log(C):
    """Axis-angle vector ``theta u = log(C)^vee`` (..., 3) of a rotation matrix (..., 3, 3).

    ``|log(C)| <= pi``. At exactly ``pi`` either of the two valid answers may be returned.
    Computed as ``2 atan2(|v|, w) v / |v|`` from the unit quaternion ``(w, v)``, ``w >= 0``.
    """
    C = as_float(C, "C", (3, 3), batch=True)
    q = _quaternion(C)
    w, v = q[..., 0], q[..., 1:]
    n2 = xb.small_sum(v * v, -1)
    small = n2 < 1e-6
    n = jnp.sqrt(jnp.where(small, jnp.ones_like(n2), n2))
    exact = 2.0 * jnp.arctan2(n, w) / n
    # atan2(n, w) / n = (1/w) (1 - r/3 + r^2/5 - r^3/7), r = (n/w)^2, for small n (w ~ 1).
    w_safe = jnp.where(small, w, jnp.ones_like(w))
    r = n2 / (w_safe * w_safe)
    series = 2.0 / w_safe * (1.0 + r * (-1 / 3 + r * (1 / 5 - r / 7)))
    return jnp.where(small, series, exact)[..., None] * v


@xb.full_precision
def renormalize(C):
    """Pull a nearly orthonormal ``C`` (..., 3, 3) back onto SO(3): ``C (3 I - C^T C) / 2``.

    One Newton step of the polar decomposition (Bjorck and Bowie's first-order iteration): if
    ``|C^T C - I| = e``, the result's is ``O(e^2)``, and a rotation is returned unchanged to
    rounding. Use it where rotations are composed without end (a filter's ``exp(dx^) C``, a
    long-running servo loop), where float32 rounding otherwise drifts off SO(3) by about
    ``1e-5`` in ``10^4`` compositions. Meant for drift (``e << 1``), not as a projection of
    arbitrary matrices.
    """
    C = xb.materialize(as_float(C, "C", (3, 3), batch=True))  # read 9 times per entry below
    CtC = xb.matmul(jnp.swapaxes(C, -1, -2), C)
    return xb.matmul(C, 1.5 * _eye_like(C[..., 0]) - 0.5 * CtC)
