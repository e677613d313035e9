"""Mesh building blocks of the built-in parts: each returns ``(vertices, faces)``; :func:`_solid`
merges coincident vertices, checks the result is closed and turns it outward."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import trimesh

from jaxvs.sensing.objects.cad import _check_closed


def _grid_faces(nj: int, nk: int, wrap_j: bool, wrap_k: bool) -> np.ndarray:
    """Two triangles per quad of a (nj, nk) vertex grid, index ``j * nk + k``."""
    j, k = np.meshgrid(
        np.arange(nj if wrap_j else nj - 1), np.arange(nk if wrap_k else nk - 1), indexing="ij"
    )
    j, k = j.ravel(), k.ravel()
    a, b = j * nk + k, (j + 1) % nj * nk + k
    c, d = (j + 1) % nj * nk + (k + 1) % nk, j * nk + (k + 1) % nk
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _sweep(grid: np.ndarray, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Surface through a (J, K, 3) grid: a loop of J profile points at each of K stations.

    ``closed``: the stations wrap around (a torus, e.g. a lathe); otherwise both ends get a fan
    cap, which needs the profile to be convex.
    """
    nj, nk = grid.shape[:2]
    faces = [_grid_faces(nj, nk, True, closed)]
    if not closed:
        j = np.arange(1, nj - 1)
        faces.append(np.stack([np.zeros_like(j), (j + 1) * nk, j * nk], 1))
        faces.append(np.stack([np.zeros_like(j), j * nk, (j + 1) * nk], 1) + nk - 1)
    return grid.reshape(-1, 3), np.concatenate(faces)


def _solid(parts: Sequence[tuple[np.ndarray, np.ndarray]], what: str) -> trimesh.Trimesh:
    vertices, faces, offset = [], [], 0
    for v, f in parts:
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    mesh = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=True)
    _check_closed(mesh, what)
    return mesh


def _triangulate(polygon: np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple counter-clockwise polygon (n, 2).

    At each step the ear with the largest smallest angle is cut, which avoids slivers.
    """
    idx = list(range(len(polygon)))
    tris = []
    while len(idx) > 3:
        m = len(idx)
        best, best_t = -1.0, -1
        for t in range(m):
            a, b, c = idx[t - 1], idx[t], idx[(t + 1) % m]
            pa, pb, pc = polygon[a], polygon[b], polygon[c]
            if _cross(pb - pa, pc - pb) <= 1e-12:
                continue  # reflex or flat corner
            others = polygon[[i for i in idx if i not in (a, b, c)]]
            inside = (
                (_cross(pb - pa, others - pa) >= 0)
                & (_cross(pc - pb, others - pb) >= 0)
                & (_cross(pa - pc, others - pc) >= 0)
            )
            if inside.any():
                continue
            quality = _min_angle(pa, pb, pc)
            if quality > best:
                best, best_t = quality, t
        if best_t < 0:
            raise ValueError("polygon is not simple: no ear found")
        tris.append((idx[best_t - 1], idx[best_t], idx[(best_t + 1) % m]))
        del idx[best_t]
    tris.append(tuple(idx))
    return np.asarray(tris)


def _min_angle(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    angles = []
    for p, q, r in ((a, b, c), (b, c, a), (c, a, b)):
        u, v = q - p, r - p
        angles.append(math.atan2(abs(float(_cross(u, v))), float(np.dot(u, v))))
    return min(angles)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _area(polygon: np.ndarray) -> float:
    """Signed area (positive counter-clockwise)."""
    return float(np.sum(_cross(polygon, np.roll(polygon, -1, axis=0)))) / 2


def _terraces(points: np.ndarray, cells: Sequence[tuple[Sequence[int], float]]):
    """Flat-topped blocks standing on z = 0 over a partition of a polygon into simple cells.

    ``points`` (n, 2) are shared by the cells; each cell is (counter-clockwise vertex indices, top
    height). Where neighbouring cells differ in height a vertical wall joins them; every wall is cut
    at every height in use so that no vertex lies inside another face's edge.
    """
    points = np.asarray(points, dtype=np.float64)
    levels = sorted({0.0, *(h for _, h in cells)})
    height_of = {}
    for idx, h in cells:
        for a, b in zip(idx, np.roll(idx, -1), strict=True):
            height_of[(int(a), int(b))] = h
    parts = []
    for idx, h in cells:
        idx = np.asarray(idx)
        outline = points[idx]
        tris = _triangulate(outline)
        pa, pb, pc = (outline[tris[:, i]] for i in range(3))
        if not np.isclose(np.abs(_cross(pb - pa, pc - pa)).sum() / 2, _area(outline)):
            raise ValueError("cell is not a simple counter-clockwise polygon")
        n = len(idx)
        flat = np.concatenate(
            [
                np.concatenate([outline, np.zeros((n, 1))], 1),
                np.concatenate([outline, np.full((n, 1), h)], 1),
            ]
        )
        parts.append((flat, np.concatenate([tris[:, ::-1], tris + n])))
        for a, b in zip(idx, np.roll(idx, -1), strict=True):
            zs = [z for z in levels if height_of.get((int(b), int(a)), 0.0) <= z <= h]
            if len(zs) > 1:
                wall = np.array([[[*points[v], z] for z in zs] for v in (a, b)])
                parts.append((wall.reshape(-1, 3), _grid_faces(2, len(zs), False, False)))
    return parts


def _polar(radius: np.ndarray, theta: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.stack([radius * np.cos(theta), radius * np.sin(theta), z], axis=-1)


def _angles(breaks: np.ndarray, step: float) -> np.ndarray:
    """Sorted angles in [0, 2 pi): the ``breaks`` plus a uniform fill that keeps clear of them."""
    breaks = np.mod(breaks, 2 * np.pi)
    fill = np.arange(0.0, 2 * np.pi, step)
    gap = np.abs(np.angle(np.exp(1j * (fill[:, None] - breaks[None, :]))))
    return np.unique(np.concatenate([breaks, fill[gap.min(axis=1) > step / 3]]))


def _interp_periodic(theta: np.ndarray, at: np.ndarray, values: np.ndarray) -> np.ndarray:
    order = np.argsort(np.mod(at, 2 * np.pi))
    return np.interp(theta, np.mod(at, 2 * np.pi)[order], values[order], period=2 * np.pi)
