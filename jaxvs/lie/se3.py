"""SE(3): rigid transforms as 4x4 matrices, twists ordered ``xi = [rho, phi]`` (translation first).

- ``exp(xi) = [[exp(phi^), J_l(phi) rho], [0, 1]]`` (Barfoot; CONVENTIONS.md). At tiny angles the
  translation is ``(I + phi^/2 + phi^2/6) rho`` to float precision (the Taylor form of ``J_l``).
- ``log(T) = [J_l(phi)^-1 t, phi]`` with ``phi = so3.log(C)``.
- ``adjoint(T) = [[C, t^ C], [0, C]]`` so that ``T exp(xi) T^-1 = exp(adjoint(T) xi)``.

All functions accept leading batch dimensions: ``T`` (..., 4, 4), ``xi`` (..., 6).
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs._checks import as_float
from jaxvs.lie import so3

__all__ = ["exp", "log", "inverse", "adjoint", "from_rt", "to_rt", "compose", "transform"]


@xb.full_precision
def from_rt(C, t):
    """Homogeneous transform (..., 4, 4) from a rotation ``C`` (..., 3, 3) and translation ``t`` (..., 3)."""
    C = as_float(C, "C", (3, 3), batch=True)
    t = as_float(t, "t", (3,), batch=True)
    C, t = jnp.broadcast_arrays(C, t[..., None])
    t = t[..., 0]
    dtype = jnp.result_type(C, t)
    top = jnp.concatenate([C, t[..., None]], axis=-1).astype(dtype)
    bottom = jnp.broadcast_to(jnp.array([0, 0, 0, 1], dtype=dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


@xb.full_precision
def to_rt(T):
    """Split ``T`` (..., 4, 4) into ``(C (..., 3, 3), t (..., 3))``."""
    T = as_float(T, "T", (4, 4), batch=True)
    return T[..., :3, :3], T[..., :3, 3]


@xb.full_precision
def exp(xi):
    """Exponential map se(3) -> SE(3): ``xi = [rho, phi]`` (..., 6) -> ``T`` (..., 4, 4)."""
    xi = as_float(xi, "xi", (6,), batch=True)
    rho, phi = xi[..., :3], xi[..., 3:]
    t = (so3.left_jacobian(phi) * rho[..., None, :]).sum(-1)
    return from_rt(so3.exp(phi), t)


@xb.full_precision
def log(T):
    """Logarithm SE(3) -> se(3): ``T`` (..., 4, 4) -> ``xi = [rho, phi]`` (..., 6), ``|phi| <= pi``."""
    C, t = to_rt(T)
    phi = so3.log(C)
    rho = (so3.left_jacobian_inv(phi) * t[..., None, :]).sum(-1)
    return jnp.concatenate([rho, phi], axis=-1)


@xb.full_precision
def inverse(T):
    """``T^-1 = [[C^T, -C^T t], [0, 1]]`` (..., 4, 4), without a general matrix inverse."""
    C, t = to_rt(T)
    Ct = jnp.swapaxes(C, -1, -2)
    return from_rt(Ct, -(Ct * t[..., None, :]).sum(-1))


@xb.full_precision
def compose(T_ab, T_bc):
    """``T_ac = T_ab @ T_bc`` (..., 4, 4)."""
    T_ab = as_float(T_ab, "T_ab", (4, 4), batch=True)
    T_bc = as_float(T_bc, "T_bc", (4, 4), batch=True)
    return T_ab @ T_bc


@xb.full_precision
def transform(T, p):
    """Apply ``T`` (..., 4, 4) to points ``p`` (..., 3): ``C p + t``."""
    C, t = to_rt(T)
    p = as_float(p, "p", (3,), batch=True)
    return (C * p[..., None, :]).sum(-1) + t


@xb.full_precision
def adjoint(T):
    """Adjoint ``Ad(T) = [[C, t^ C], [0, C]]`` (..., 6, 6) for twists ordered ``[rho, phi]``."""
    C, t = to_rt(T)
    tC = so3.hat(t) @ C
    zero = jnp.zeros_like(C)
    top = jnp.concatenate([C, tC], axis=-1)
    bottom = jnp.concatenate([zero, C], axis=-1)
    return jnp.concatenate([top, bottom], axis=-2)
