"""A user's CAD part read as an :class:`~jaxvs.sensing.objects.ObjectModel` (:func:`load`): the
mesh checked and turned outward, moved into the object frame, given a diameter and keypoints as
the built-in parts are (the package docstring, :mod:`jaxvs.sensing.objects`, says how)."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import trimesh

from jaxvs.sensing.objects.model import ObjectModel, _load_options

_FORMATS = (".stl", ".obj", ".ply")
_DIAMETER_RANGE = (0.005, 1.0)  # m, what load() accepts
_N_SURFACE = 10_000  # surface points that FPS chooses from
_MM = 1e-3


def load(
    path: str | Path,
    name: str | None = None,
    units: str = "auto",
    n_keypoints: int = 8,
    symmetric: bool = False,
) -> ObjectModel:
    """Load a user's CAD part (STL, OBJ or PLY) as an :class:`ObjectModel`.

    The mesh is checked (readable, closed, enclosing a volume, a plausible size), turned outward if
    it was inside out, moved into the object frame (:mod:`jaxvs.sensing.objects`), and given
    keypoints and a diameter exactly as the built-in parts are.

    Args:
      path: mesh file.
      name: object name; the file's stem by default.
      units: ``"m"``, ``"mm"`` or ``"auto"``. With ``"auto"``, a mesh more than 1 unit across is
        taken to be in millimetres (with a warning); otherwise metres.
      n_keypoints: number ``N`` of FPS keypoints (the bounding-box centre is added).
      symmetric: whether the part has a pose-ambiguous symmetry (ADD-S instead of ADD).

    Raises:
      FileNotFoundError: no file at ``path``.
      ValueError: an unknown ``units``, ``n_keypoints`` not an int >= 1 (a NumPy integer is one,
        a bool is not), ``symmetric`` not a bool (as :class:`UserPart`); unsupported format,
        unreadable or empty file, open (non-watertight) mesh, zero volume, or a size outside
        [5 mm, 1 m] in the given units.
    """
    path = Path(path)
    n_keypoints, symmetric = _load_options(units, n_keypoints, symmetric)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    if path.suffix.lower() not in _FORMATS:
        raise ValueError(
            f"unsupported mesh format {path.suffix!r} for {path}: expected one of {list(_FORMATS)}"
        )
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as err:  # trimesh raises many types for a corrupt file
        raise ValueError(f"could not read mesh {path}: {err}") from err
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"mesh {path} has no triangles (empty or unreadable file)")
    mesh.remove_unreferenced_vertices()
    _check_closed(mesh, str(path))

    d = _diameter(np.asarray(mesh.vertices))
    if units == "auto" and d > 1.0:
        warnings.warn(
            f"mesh {path} is {d:.4g} units across; assuming millimetres and converting to metres "
            "(pass units='mm' or units='m' to say so)",
            stacklevel=2,
        )
        units = "mm"
    if units == "mm":
        mesh.apply_scale(_MM)
        d *= _MM
    lo, hi = _DIAMETER_RANGE
    if not lo <= d <= hi:
        hint = ""
        if d > hi and units != "mm":
            hint = " (a file in millimetres needs units='mm')"
        elif d < lo and units == "mm":
            hint = " (a file in metres needs units='m')"
        read_as = "millimetres" if units == "mm" else "metres"
        raise ValueError(
            f"mesh {path} is {d:.4g} m across (read as {read_as}), outside [{lo}, {hi}] m: "
            f"check its units{hint}"
        )
    return _model(path.stem if name is None else name, mesh, n_keypoints, symmetric)


def _check_closed(mesh: trimesh.Trimesh, what: str) -> None:
    """Raise unless ``mesh`` is closed, consistently wound and has volume; turn it outward."""
    counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)[1]
    n_open, n_shared = int(np.sum(counts == 1)), int(np.sum(counts > 2))
    if n_open or n_shared or not mesh.is_watertight:
        raise ValueError(
            f"mesh {what} is not watertight ({n_open} open edges, {n_shared} edges shared by more "
            "than two faces); close it in your CAD tool and export a solid"
        )
    if not mesh.is_winding_consistent:
        raise ValueError(f"mesh {what} has inconsistent face winding; re-export it as a solid")
    scale = float(np.max(mesh.extents))
    with np.errstate(invalid="ignore", divide="ignore"):  # trimesh divides by a zero volume
        volume = float(mesh.volume)
    if not abs(volume) > 1e-6 * scale**3:
        raise ValueError(f"mesh {what} encloses zero volume (degenerate or flat); export a solid")
    if volume < 0:
        mesh.invert()


def _to_object_frame(mesh: trimesh.Trimesh) -> None:
    """Move the centre of the bounding box's bottom face to the origin (in place)."""
    lo, hi = mesh.bounds
    mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])


def _diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (over the convex hull's vertices, in chunks)."""
    pts = np.asarray(trimesh.convex.convex_hull(vertices).vertices, dtype=np.float64)
    best = 0.0
    for i in range(0, len(pts), 1024):
        block = pts[i : i + 1024]
        sq = np.sum((block[:, None, :] - pts[None, :, :]) ** 2, axis=-1)
        best = max(best, float(sq.max()))
    return math.sqrt(best)


def _surface_points(mesh: trimesh.Trimesh, n: int) -> np.ndarray:
    """``n`` points on the surface, area-uniform, from a low-discrepancy sequence (no RNG)."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    cdf = np.cumsum(np.asarray(mesh.area_faces, dtype=np.float64))
    k = np.arange(n, dtype=np.float64)
    face = np.searchsorted(cdf, (k + 0.5) / n * cdf[-1]).clip(0, len(tri) - 1)
    g = 1.32471795724474602596  # plastic number: the R2 sequence (Roberts 2018)
    r1 = np.mod(0.5 + k / g, 1.0)
    r2 = np.mod(0.5 + k / g**2, 1.0)
    s = np.sqrt(r1)
    w = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=-1)
    return np.einsum("nk,nkd->nd", w, tri[face])


def _farthest_point_sampling(points: np.ndarray, n: int) -> np.ndarray:
    """PVNet's FPS with ``init_center``: start from the point farthest from the centroid."""
    dist = np.linalg.norm(points - points.mean(axis=0), axis=1)
    chosen = []
    for _ in range(n):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(points - points[i], axis=1))
    return points[chosen]


def _model(name: str, mesh: trimesh.Trimesh, n_keypoints: int, symmetric: bool) -> ObjectModel:
    _to_object_frame(mesh)
    lo, hi = mesh.bounds
    fps = _farthest_point_sampling(_surface_points(mesh, _N_SURFACE), n_keypoints)
    keypoints = np.concatenate([fps, ((lo + hi) / 2)[None]], axis=0)
    keypoints.setflags(write=False)
    return ObjectModel(name, mesh, _diameter(np.asarray(mesh.vertices)), keypoints, symmetric)
