"""Ray casting against box occluders: which keypoints does an occluder hide from the camera?

Occluders are boxes given by their centre ``centre`` (M, 3), half extents ``half`` (M, 3) and
rotation ``C`` (M, 3, 3) (box axes in the frame of the points), plus ``valid`` (M,) to pad a
fixed-size set. A point is hidden when the segment from the camera centre to it crosses a box
(the slab method in each box's own frame), strictly before the point.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs._checks import as_float

__all__ = ["Boxes", "segment_hits_box", "occluded"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Boxes:
    """Oriented boxes: ``centre`` (M, 3) m, ``half`` (M, 3) m, ``C`` (M, 3, 3), ``valid`` (M,)."""

    centre: jax.Array
    half: jax.Array
    C: jax.Array
    valid: jax.Array

    @staticmethod
    def none(dtype=jnp.float32, m: int = 1) -> Boxes:
        """``m`` invalid (absent) boxes, for scenes without occluders."""
        return Boxes(
            centre=jnp.zeros((m, 3), dtype),
            half=jnp.zeros((m, 3), dtype),
            C=jnp.broadcast_to(jnp.eye(3, dtype=dtype), (m, 3, 3)),
            valid=jnp.zeros((m,), bool),
        )


@xb.full_precision
def segment_hits_box(a, b, centre, half, C, eps=1e-9):
    """Does the segment ``a -> b`` (3,) enter the box before reaching ``b``? Slab method.

    Returns a bool scalar. ``a`` on the box surface or inside counts as a hit.
    """
    a_l = C.T @ (a - centre)
    d_l = C.T @ (b - a)
    safe = jnp.where(jnp.abs(d_l) > eps, d_l, eps)
    t1 = (-half - a_l) / safe
    t2 = (half - a_l) / safe
    # Axis parallel to the ray: inside the slab for all t, or never.
    parallel = jnp.abs(d_l) <= eps
    inside_slab = jnp.abs(a_l) <= half
    t_lo = jnp.where(parallel, jnp.where(inside_slab, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
    t_hi = jnp.where(parallel, jnp.where(inside_slab, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
    enter = jnp.max(t_lo)
    leave = jnp.min(t_hi)
    return (enter <= leave) & (leave >= 0.0) & (enter < 1.0 - 1e-6)


@xb.full_precision
def occluded(camera_centre, points, boxes: Boxes):
    """(N,) bool: point ``points[i]`` (N, 3) is hidden from ``camera_centre`` (3,) by a valid box.

    All in one frame (e.g. the object frame, where occluders on the table are static).
    """
    camera_centre = as_float(camera_centre, "camera_centre", (3,))
    points = as_float(points, "points", ("N", 3))

    def per_point(p):
        hits = jax.vmap(lambda c, h, R: segment_hits_box(camera_centre, p, c, h, R))(
            boxes.centre, boxes.half, boxes.C
        )
        return jnp.any(hits & boxes.valid)

    return jax.vmap(per_point)(points)
