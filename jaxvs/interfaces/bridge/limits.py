"""The limits on what the robot is told: per-axis velocity, then acceleration, each by a uniform
scale of the twist ``[v, w]`` (6,) (m/s, rad/s), so that its direction is kept."""

from __future__ import annotations

__all__ = ["limit_velocity"]


def limit_velocity(v, v_last, v_max, a_max, dt):
    """Per-axis velocity then acceleration limits, each applied by a uniform scale: ``v`` (6,)
    the target, ``v_last`` (6,) the last command, ``v_max``, ``a_max`` (6,), ``dt`` s; the
    command (6,).

    The target ``v`` is scaled by the largest ``s <= 1`` with ``|s v_i| <= v_max_i`` on every
    axis (:func:`jaxvs.control.saturate`, ViSP's ``vpRobot::saturateVelocities``: a uniform
    scale, unlike a per-axis clip, keeps the PBVS direction, so the path stays the geodesic
    one); then the step from the last command, ``dv = target - v_last``, by the largest factor
    with ``|dv_i| <= a_max_i dt``. The result lies on the segment between two points inside the
    velocity box, so both limits hold on every axis whenever ``v_last`` is inside the box. Works
    on NumPy or JAX arrays (it is traced inside the server's compiled step). Non-finite input
    gives zero.
    """
    import jax.numpy as jnp

    from jaxvs import control

    target = control.saturate(v, v_max)
    out = v_last + control.saturate(target - v_last, a_max * dt)
    ok = jnp.all(jnp.isfinite(v)) & jnp.all(jnp.isfinite(out))
    return jnp.where(ok, out, jnp.zeros_like(out))
