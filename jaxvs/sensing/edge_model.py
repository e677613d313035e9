"""The edge model of a CAD part for :mod:`jaxvs.edges`: points on its sharp and silhouette edges.

:func:`model` (host side, once per part, cached) samples points along

- **crease edges**: mesh edges whose dihedral angle (between the two faces' normals) exceeds
  ``crease_deg``; visible when at least one of the two faces turns towards the camera;
- **silhouette candidates**: smoother edges (a tessellated cylinder's facets), visible only where
  one face turns towards the camera and the other away (the occluding contour),

with their tangents and both face normals, as an :class:`EdgeModel` pytree of fixed shapes.
Self-occlusion (a concave part hiding its own edges) is precomputed by MuJoCo's ray casting
against the mesh triangles from ``n_views`` directions around the part at ``ref_distance``; at
run time the table row of the nearest direction applies.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs._checks import finite_positive, int_at_least

__all__ = ["EdgeModel", "model"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EdgeModel:
    """A part's edge points and what decides their visibility (a pytree of arrays).

    Attributes:
      points: (M, 3) object-frame points on edges, m.
      tangents: (M, 3) unit edge directions.
      normals: (M, 2, 3) unit outward normals of the two faces that meet at the edge.
      crease: (M,) bool: True for a crease (visible when either face turns towards the
        camera), False for a silhouette candidate (visible when exactly one face does).
      valid: (M,) bool, False for padding.
      view_dirs: (V, 3) unit directions, object frame, from ``centre`` towards the camera
        positions of the self-occlusion table.
      unoccluded: (V, M) bool: point ``m`` is not hidden by the part itself, seen from
        ``centre + ref_distance * view_dirs[v]``.
      centre: (3,) the bounding-box centre, m.
      priority: (M,) a fixed random order in [0, 1): where more points are visible than
        :attr:`RefineConfig.n_active`, the refinement uses the visible ones of highest priority
        (a uniform random subset, spread over the part).
      radius: () half the part's diameter, m (scales the jittered starts).
    """

    points: jax.Array
    tangents: jax.Array
    normals: jax.Array
    crease: jax.Array
    valid: jax.Array
    view_dirs: jax.Array
    unoccluded: jax.Array
    centre: jax.Array
    priority: jax.Array
    radius: jax.Array

    @property
    def size(self) -> int:
        """``M``, the number of edge points (padding included)."""
        return self.points.shape[-2]


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _unoccluded_table(obj, points, dirs, centre, ref_distance) -> np.ndarray:
    """(V, P) bool: ``points`` (P, 3) seen unobstructed from ``centre + ref_distance * dirs[v]``
    (MuJoCo's ray casting against the part's mesh, the triangles themselves)."""
    import mujoco

    m = mujoco.MjModel.from_xml_string(obj.mjcf_model())
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    out = np.ones((len(dirs), len(points)), bool)
    geom = np.zeros(len(points), np.int32)
    dist = np.zeros(len(points))
    for v, dv in enumerate(dirs):
        origin = centre + ref_distance * dv
        vec = points - origin
        length = np.linalg.norm(vec, axis=1)
        vec = np.ascontiguousarray((vec / length[:, None]).ravel())
        mujoco.mj_multiRay(m, d, origin, vec, None, 1, -1, geom, dist, None, len(points), 1e3)
        # Hidden: the ray meets the part more than 0.1 mm before the point.
        out[v] = ~((dist >= 0) & (dist < length - 1e-4))
    return out


def _sample_edges(segments, spacing):
    """Points at the centres of equal pieces (about ``spacing`` long) of each segment (E, 2, 3);
    returns the points (P, 3) and the index of their segment (P,)."""
    a, b = segments[:, 0], segments[:, 1]
    length = np.linalg.norm(b - a, axis=1)
    n = np.maximum(1, np.round(length / spacing).astype(int))
    seg = np.repeat(np.arange(len(segments)), n)
    start = np.cumsum(n) - n
    frac = (np.arange(n.sum()) - np.repeat(start, n) + 0.5) / np.repeat(n, n)
    return a[seg] + frac[:, None] * (b - a)[seg], seg


@functools.lru_cache(maxsize=32)
def _model_cached(obj, crease_deg, smooth_deg, max_points, n_views, ref_distance, dtype_name):
    mesh = obj.mesh
    verts = np.asarray(mesh.vertices, np.float64)
    fn = np.asarray(mesh.face_normals, np.float64)
    angle = np.degrees(np.asarray(mesh.face_adjacency_angles))
    crease = angle > crease_deg
    keep = crease | (angle > smooth_deg)
    segs = verts[np.asarray(mesh.face_adjacency_edges)[keep]]  # (E, 2, 3)
    faces = np.asarray(mesh.face_adjacency)[keep]  # (E, 2)
    kind = crease[keep]
    centre = 0.5 * (verts.min(0) + verts.max(0))
    dirs = _fibonacci_sphere(n_views)
    m = int(max_points)
    pts, tan, nrm = np.zeros((m, 3)), np.zeros((m, 3)), np.zeros((m, 2, 3))
    crs, valid = np.zeros((m,), bool), np.zeros((m,), bool)
    unocc = np.ones((n_views, m), bool)
    length = np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1)
    if length.sum() > 0:
        # Sample densely, drop the points no view of the table sees (a bore's inside, a
        # tube's generators hidden behind the bend), then thin evenly to the budget.
        spacing = max(length.sum() / (4 * m), obj.diameter / 300.0)
        p, seg = _sample_edges(segs, spacing)
        n2 = fn[faces[seg]]  # (P, 2, 3)
        # Rays aim just off the edge, on the camera side of both faces, so that the two faces
        # meeting there do not count as occluders.
        table = _unoccluded_table(obj, p + 2e-5 * n2.sum(1), dirs, centre, ref_distance)
        cams = centre + ref_distance * dirs  # (V, 3)
        facing = np.einsum("pkj,vpj->vpk", n2, cams[:, None, :] - p[None]) > 0  # (V, P, 2)
        seen = np.where(
            kind[seg][None], facing[..., 0] | facing[..., 1], facing[..., 0] != facing[..., 1]
        )
        useful = np.flatnonzero((seen & table).any(0))
        if len(useful) > m:
            useful = useful[np.round(np.linspace(0, len(useful) - 1, m)).astype(int)]
        k = len(useful)
        d = segs[seg[useful], 1] - segs[seg[useful], 0]
        pts[:k] = p[useful]
        tan[:k] = d / np.linalg.norm(d, axis=1, keepdims=True)
        nrm[:k] = n2[useful]
        crs[:k] = kind[seg[useful]]
        valid[:k] = True
        unocc[:, :k] = table[:, useful]
    # A fixed random order: the points a view keeps when more are visible than it uses.
    priority = np.random.default_rng(0).permutation(m) / m
    dt = jnp.dtype(dtype_name)
    return EdgeModel(
        points=jnp.asarray(pts, dt),
        tangents=jnp.asarray(tan, dt),
        normals=jnp.asarray(nrm, dt),
        crease=jnp.asarray(crs),
        valid=jnp.asarray(valid),
        view_dirs=jnp.asarray(dirs, dt),
        unoccluded=jnp.asarray(unocc),
        centre=jnp.asarray(centre, dt),
        priority=jnp.asarray(priority, dt),
        radius=jnp.asarray(0.5 * obj.diameter, dt),
    )


def model(
    obj,
    *,
    crease_deg: float = 30.0,
    smooth_deg: float = 2.0,
    max_points: int = 4096,
    n_views: int = 320,
    ref_distance: float = 0.2,
    dtype=jnp.float32,
) -> EdgeModel:
    """The edge model of a part (host side; cached per part and options).

    Args:
      obj: a :class:`jaxvs.objects.ObjectModel` (a built-in part or what
        :func:`jaxvs.objects.load` returns).
      crease_deg: dihedral angle (degrees, between the faces' normals) above which an edge is
        a crease.
      smooth_deg: edges between ``smooth_deg`` and ``crease_deg`` are silhouette candidates;
        flatter ones (coplanar triangles) are never seen.
      max_points: ``M``, the fixed number of edge points (padded with ``valid`` False): the
        spacing along the edges is chosen to fill it.
      n_views: directions of the self-occlusion table.
      ref_distance: camera distance of the self-occlusion table, m (the servo's working range).
      dtype: floating dtype of the arrays.

    A part without creases or silhouette candidates (a perfectly flat mesh) gets an all-invalid
    model, and :func:`refine` reports ``ok`` False for it.

    Raises:
      ValueError: an angle outside (0, 180) or ``smooth_deg >= crease_deg``, ``max_points`` or
        ``n_views`` not an int >= 1, ``ref_distance`` not a finite number > 0, ``obj`` without
        a mesh.
    """
    for name, x in (("crease_deg", crease_deg), ("smooth_deg", smooth_deg)):
        finite_positive(x, name)
        if not x < 180.0:
            raise ValueError(f"{name} must be in (0, 180) degrees, got {x!r}")
    if not smooth_deg < crease_deg:
        raise ValueError(f"smooth_deg must be < crease_deg, got {smooth_deg!r} >= {crease_deg!r}")
    int_at_least(max_points, "max_points", 1)
    int_at_least(n_views, "n_views", 1)
    finite_positive(ref_distance, "ref_distance")
    if not hasattr(obj, "mesh") or not hasattr(obj, "diameter"):
        raise ValueError(f"obj must be a jaxvs.objects.ObjectModel, got {type(obj).__name__}")
    return _model_cached(
        obj,
        float(crease_deg),
        float(smooth_deg),
        int(max_points),
        int(n_views),
        float(ref_distance),
        jnp.dtype(dtype).name,
    )
