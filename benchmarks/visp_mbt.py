"""ViSP's model-based edge tracker as the reference for ``jaxvs.edges.refine``, on the same cases.

``examples/visp_mbt`` (C++, ViSP 3.5 ``vpMbEdgeTracker``) reads a JSON job: a ``.cao`` model, the
intrinsics and a list of (image, start pose); for each image it calls ``initFromPose`` and then
``track()`` (``track_calls`` times) and writes the poses and the time of each ``track()`` call.
This module writes the model (:func:`write_cao`), builds the program (:func:`build`), runs it on
:mod:`benchmarks.edge_cases` cases (:func:`run`) and, from the command line, prints per part the
final keypoint error of ViSP beside that of ``jaxvs.edges.refine`` (when importable) on the same
renders and starts::

    python -m benchmarks.visp_mbt --parts zigzag,gear,l_bracket --n 40 [--occluded]

The .cao model (:func:`write_cao`)
----------------------------------
ViSP's edge tracker follows every edge of every model polygon and, with the scan-line visibility
test, only where that edge is visible. A triangle mesh written as triangles would make it track
the diagonals inside flat faces, and the seams between the small facets of curved surfaces (the
pipe's tube, the gear's bore and rounded tips, the connector's 16-sided pins), where the image
has no edge. The model is therefore written in three parts:

- tracked lines: the crease edges, those whose two faces meet at a dihedral angle above
  ``crease_deg`` (30 degrees by default; convex or concave), as "3D lines" named ``crease``;
  runs of collinear crease edges become one segment. A 3D line that belongs to no polygon is
  always "visible" to ViSP; the scan-line test (on in the program) keeps the parts of it that
  no polygon hides, and a line that is also an occluder's edge merges with it.
- occluders, for the visibility test only: the faces grouped into patches ("faces from 3D
  points", in the mesh's winding: counter-clockwise seen from outside), named ``occluder``; the
  program turns their edge tracking off (``setUseEdgeTracking("occluder", false)``). A patch is
  a connected set of faces whose normals lie within ``occluder_deg`` (10 degrees) of its first
  face's: flat faces merge whole, curved surfaces into strips a few facets wide (slightly
  non-planar polygons, harmless for a depth test); a patch whose boundary is not one simple
  loop (an annulus) is cut in two until it is. ViSP's scan-line test costs time in proportion
  to the number of polygons (the pipe: 4224 triangles, 322 patches).
- cylinders: each convex, straight, round surface (a group of parallel seams on one circle all
  around an axis, :func:`_cylinders`) as a ViSP cylinder ("3D cylinders", named ``cylinder``),
  whose two occluding contours (limbs) ViSP tracks, with no scan-line test (ViSP 3.5 clips
  lines, not cylinders: a limb hidden by another part of the object is left to the robust
  weights); ``cylinders=False`` leaves them out.

So ViSP tracks the sharp edges and the straight tubes' contours. On the pipe: the flange's rims,
the lug, the tube's ends and its junction with the flange, and the limbs of the two straight
legs; not the bend's contour (an occluding contour slides over a smooth surface as the view
changes, which a fixed model edge cannot follow, and ViSP has no torus) nor the bore's. On the
gear: both faces' outlines (teeth included), the bore and keyway rims, the hub and the boss; not
the seams of its rounded surfaces (6 degrees at most) nor the hub's contour (the boss interrupts
it). On the connector: the housing, the cells, the pins' rims and the pins' limbs. On the cat:
the outline of each relief level, not the seams between its outline's segments where they bend
by less than 30 degrees.

Moving edges (``vpMe``): mask size 5, 180 masks, search range 10 px, sample step 3 px, ViSP 3.5's
likelihood threshold 10000, mu1 = mu2 = 0.5 (:data:`ME`); clipping 0.01-1 m; Tukey weights (the
tracker's own M-estimator).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh

from benchmarks import edge_cases
from jaxvs import objects

__all__ = ["ME", "CaoModel", "build", "l_bracket", "load_part", "main", "run", "run_job",
           "summary", "write_cao"]  # fmt: skip

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "examples" / "visp_mbt"
BINARY = "jaxvs_visp_mbt"  # the executable's name in the build folder
OCCLUDER = "occluder"  # name of the polygons whose edges are not tracked
CREASE = "crease"  # name of the tracked 3D lines
CYLINDER = "cylinder"  # name of the tracked cylinders
# vpMe settings of the job (the program's defaults too).
ME = {"mask_size": 5, "mask_number": 180, "range": 10, "sample_step": 3.0, "threshold": 10000.0,
      "mu1": 0.5, "mu2": 0.5}  # fmt: skip
_COLLINEAR = 1e-6  # sin of the largest angle between crease edges merged into one segment
# Cylinder detection (_cylinders): seams above this dihedral angle (deg) are a smooth surface's
# facet boundaries; parallel within _CYL_PARALLEL_DEG; on a circle within _CYL_RESIDUAL of the
# radius; around it with no gap over _CYL_GAP_DEG; at least _CYL_MIN_LENGTH radii long.
_SEAM_DEG = 0.5
_CYL_PARALLEL_DEG = 1.0
_CYL_RESIDUAL = 0.01
_CYL_GAP_DEG = 30.0
_CYL_MIN_LENGTH = 0.5
_CYL_INSET = 0.5  # the axis ends this many radii inside the surface's ends (docstring)


@dataclasses.dataclass(frozen=True)
class CaoModel:
    """What :func:`write_cao` wrote.

    Attributes:
      path: the .cao file.
      n_points: 3D points (the mesh's vertices, then the cylinders' axis ends).
      n_lines: tracked segments (merged crease edges).
      n_crease_edges: mesh edges above the crease angle.
      n_polygons: occluder polygons.
      n_cylinders: tracked cylinders (convex, straight, round surfaces).
    """

    path: Path
    n_points: int
    n_lines: int
    n_crease_edges: int
    n_polygons: int
    n_cylinders: int = 0


def _crease_segments(mesh: trimesh.Trimesh, crease_deg: float) -> tuple[list[tuple], int]:
    """Crease edges (dihedral angle above ``crease_deg``) with collinear runs merged: a list of
    vertex index pairs, and the number of crease edges before merging."""
    angles = np.degrees(np.asarray(mesh.face_adjacency_angles))
    keep = angles > max(float(crease_deg), 1e-3)  # coplanar within trimesh's tolerance: never
    edges = np.sort(np.asarray(mesh.face_adjacency_edges)[keep], axis=1)
    edges = np.unique(edges, axis=0)
    V = np.asarray(mesh.vertices, np.float64)
    incident: dict[int, list[int]] = {}
    for k, (a, b) in enumerate(edges):
        incident.setdefault(int(a), []).append(k)
        incident.setdefault(int(b), []).append(k)

    def other(k: int, v: int) -> int:
        a, b = edges[k]
        return int(b) if a == v else int(a)

    def through(v: int) -> bool:  # v is inside a straight run of exactly two crease edges
        ks = incident[v]
        if len(ks) != 2:
            return False
        d1 = V[other(ks[0], v)] - V[v]
        d2 = V[other(ks[1], v)] - V[v]
        n1, n2 = np.linalg.norm(d1), np.linalg.norm(d2)
        return np.dot(d1, d2) < 0 and np.linalg.norm(np.cross(d1, d2)) < _COLLINEAR * n1 * n2

    done = np.zeros(len(edges), bool)
    segments = []
    for k in range(len(edges)):
        if done[k]:
            continue
        done[k] = True
        ends = []
        for v in map(int, edges[k]):  # walk both ways from edge k
            e = k
            while through(v):
                e = next(j for j in incident[v] if j != e)
                if done[e]:  # a closed straight run cannot happen; guard anyway
                    break
                done[e] = True
                v = other(e, v)
            ends.append(v)
        segments.append((ends[0], ends[1]))
    return segments, len(edges)


def _boundary_loop(faces: np.ndarray) -> list[int] | None:
    """The boundary of a patch of consistently wound triangles (F, 3) as one loop of vertex
    indices in their winding order, or None when it is not a single simple loop (a hole, or a
    boundary that passes twice through a vertex)."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    inner = {(int(a), int(b)) for a, b in directed}
    boundary = [(int(a), int(b)) for a, b in directed if (int(b), int(a)) not in inner]
    nxt: dict[int, int] = {}
    for a, b in boundary:
        if a in nxt:
            return None
        nxt[a] = b
    start = boundary[0][0]
    loop, v = [start], nxt[start]
    while v != start and len(loop) <= len(boundary):
        loop.append(v)
        v = nxt.get(v, start)
    return loop if len(loop) == len(boundary) else None


def _patches(mesh: trimesh.Trimesh, occluder_deg: float) -> list[np.ndarray]:
    """Partition the faces into patches for the occluder polygons: connected faces whose normals
    are within ``occluder_deg`` of the patch's first (largest) face, grown from the largest
    faces; a patch whose boundary is not a single simple loop is split in two across its longest
    extent (connected parts kept apart) until it is. Returns arrays of face indices."""
    F = np.asarray(mesh.faces, np.int64)
    N = np.asarray(mesh.face_normals, np.float64)
    cos_max = np.cos(np.radians(max(float(occluder_deg), 1e-3)))
    neighbours: list[list[int]] = [[] for _ in range(len(F))]
    for a, b in np.asarray(mesh.face_adjacency):
        neighbours[a].append(int(b))
        neighbours[b].append(int(a))
    free = np.ones(len(F), bool)
    centroids = np.asarray(mesh.triangles_center, np.float64)
    out = []

    def components(idx: np.ndarray) -> list[np.ndarray]:
        member = set(map(int, idx))
        seen, parts = set(), []
        for f in map(int, idx):
            if f in seen:
                continue
            stack, part = [f], []
            seen.add(f)
            while stack:
                g = stack.pop()
                part.append(g)
                for h in neighbours[g]:
                    if h in member and h not in seen:
                        seen.add(h)
                        stack.append(h)
            parts.append(np.array(part))
        return parts

    def emit(idx: np.ndarray) -> None:
        if len(idx) == 1 or _boundary_loop(F[idx]) is not None:
            out.append(idx)
            return
        c = centroids[idx] - centroids[idx].mean(0)
        axis = np.linalg.svd(c, full_matrices=False)[2][0]
        s = c @ axis
        cut = s <= np.median(s)
        if cut.all() or not cut.any():  # pragma: no cover - cannot split: keep triangles
            out.extend(np.array([f]) for f in idx)
            return
        for half in (idx[cut], idx[~cut]):
            for part in components(half):
                emit(part)

    for seed in np.argsort(-np.asarray(mesh.area_faces), kind="stable"):
        if not free[seed]:
            continue
        free[seed] = False
        patch, stack = [int(seed)], [int(seed)]
        while stack:
            g = stack.pop()
            for h in neighbours[g]:
                if free[h] and N[h] @ N[seed] >= cos_max:
                    free[h] = False
                    patch.append(h)
                    stack.append(h)
        emit(np.array(patch))
    return out


def _cylinders(mesh: trimesh.Trimesh, crease_deg: float) -> list[tuple]:
    """The convex round surfaces of ``mesh`` that ViSP can track as cylinders.

    Faces joined by edges at most ``crease_deg`` make smooth regions; in each, the seams (edges
    above 0.5 degrees) are grouped by direction (parallel within 1 degree); a group of at least 8
    parallel seams whose ends lie on one circle (within 1 % of its radius ``r``), all around it
    (no gap over 30 degrees), on a surface facing away from the axis (convex: a bore is not), at
    least ``r / 2`` long, is a cylinder. Returns ``(P1 (3,), P2 (3,), r)`` per cylinder, m: the
    axis from ``r / 2`` inside one end of the surface to ``r / 2`` inside the other (ViSP boxes a
    cylinder in four polygons, for its visibility test, that would otherwise hide the rims at
    its ends).
    """
    V = np.asarray(mesh.vertices, np.float64)
    adj = np.asarray(mesh.face_adjacency)
    ang = np.degrees(np.asarray(mesh.face_adjacency_angles))
    E = np.asarray(mesh.face_adjacency_edges)
    N = np.asarray(mesh.face_normals, np.float64)
    smooth = ang <= crease_deg
    labels = trimesh.graph.connected_component_labels(adj[smooth], node_count=len(mesh.faces))
    cos_par = np.cos(np.radians(_CYL_PARALLEL_DEG))
    out = []
    for lab in np.unique(labels):
        idx = np.nonzero(smooth & (ang > _SEAM_DEG) & (labels[adj[:, 0]] == lab))[0]
        if len(idx) < 8:
            continue
        d = V[E[idx, 1]] - V[E[idx, 0]]
        length = np.linalg.norm(d, axis=1)
        d /= length[:, None]
        left = np.argsort(-length, kind="stable")
        while len(left):
            parallel = np.abs(d[left] @ d[left[0]]) > cos_par
            grp, left = left[parallel], left[~parallel]
            if len(grp) < 8:
                continue
            axis = np.linalg.eigh(d[grp].T @ d[grp])[1][:, -1]
            ends = np.concatenate([V[E[idx[grp], 0]], V[E[idx[grp], 1]]])
            u = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
            u /= np.linalg.norm(u)
            w = np.cross(axis, u)
            x, y = ends @ u, ends @ w
            A = np.stack([2 * x, 2 * y, np.ones_like(x)], 1)
            cx, cy, c = np.linalg.lstsq(A, x * x + y * y, rcond=None)[0]
            r = math.sqrt(max(c + cx * cx + cy * cy, 0.0))
            if r <= 0 or np.abs(np.hypot(x - cx, y - cy) - r).max() > _CYL_RESIDUAL * r:
                continue
            phi = np.sort(np.arctan2(y - cy, x - cx))
            if np.degrees(np.diff(np.r_[phi, phi[0] + 2 * np.pi]).max()) > _CYL_GAP_DEG:
                continue
            centre = cx * u + cy * w
            mid = 0.5 * (V[E[idx[grp], 0]] + V[E[idx[grp], 1]])
            radial = mid - centre - np.outer(mid @ axis, axis)
            if np.mean(np.sum(N[adj[idx[grp], 0]] * radial, 1) > 0) < 0.5:  # a bore
                continue
            t = ends @ axis
            lo, hi = t.min() + _CYL_INSET * r, t.max() - _CYL_INSET * r
            if t.max() - t.min() < _CYL_MIN_LENGTH * r or hi <= lo:
                continue
            out.append((centre + lo * axis, centre + hi * axis, r))
    return out


def write_cao(
    obj: objects.ObjectModel,
    path: str | Path,
    crease_deg: float = 30.0,
    occluder_deg: float = 10.0,
    cylinders: bool = True,
) -> CaoModel:
    """Write ``obj``'s mesh as a ViSP .cao model (V1) that tracks its crease edges only.

    Module docstring: occluder polygons (patches of faces, edge tracking off by the name
    ``occluder``) and tracked 3D lines (edges whose dihedral angle exceeds ``crease_deg``,
    collinear runs merged, named ``crease``). Coordinates in metres, object frame.

    Args:
      obj: the part.
      path: the .cao file to write (its folder is created).
      crease_deg: smallest dihedral angle of a tracked edge, degrees; 0 tracks every edge between
        non-coplanar faces (the seams of curved surfaces too).
      occluder_deg: largest angle, degrees, between the normals of the faces of one occluder
        patch and of its first face: 0 merges coplanar faces only; more merges the small facets
        of curved surfaces into fewer, slightly non-planar polygons (ViSP's scan-line test costs
        time in proportion to the number of polygons). At most ``crease_deg / 2``, so that no
        crease lies inside a patch.
      cylinders: also track the convex round surfaces found by :func:`_cylinders` as ViSP
        cylinders (their two occluding contours).

    Returns:
      A :class:`CaoModel` with the counts.

    Raises:
      ValueError: a negative angle, or ``occluder_deg > crease_deg / 2``.
    """
    if crease_deg < 0 or occluder_deg < 0 or occluder_deg > crease_deg / 2:
        raise ValueError(
            f"need 0 <= occluder_deg <= crease_deg / 2, got crease_deg={crease_deg}, "
            f"occluder_deg={occluder_deg}"
        )
    mesh = obj.mesh
    V = np.asarray(mesh.vertices, np.float64)
    F = np.asarray(mesh.faces, np.int64)
    segments, n_crease = _crease_segments(mesh, crease_deg)
    cyls = _cylinders(mesh, crease_deg) if cylinders else []
    polygons = []
    for patch in _patches(mesh, occluder_deg):
        loop = _boundary_loop(F[patch]) if len(patch) > 1 else F[patch[0]].tolist()
        polygons.append(loop)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    axis_points = [p for p1, p2, _ in cyls for p in (p1, p2)]
    lines = [f"V1\n# {obj.name}: {len(segments)} crease lines (dihedral > {crease_deg:g} deg), "
             f"{len(cyls)} cylinders, {len(polygons)} occluder polygons; metres\n"
             f"# 3D Points\n{len(V) + len(axis_points)}\n"]  # fmt: skip
    lines += [f"{x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in [*V, *axis_points]]
    lines.append(f"# 3D Lines\n{len(segments)}\n")
    lines += [f"{a} {b} name={CREASE}\n" for a, b in segments]
    lines.append("# Faces from 3D lines\n0\n# Faces from 3D points\n")
    lines.append(f"{len(polygons)}\n")
    lines += [f"{len(p)} {' '.join(map(str, p))} name={OCCLUDER}\n" for p in polygons]
    lines.append(f"# 3D cylinders\n{len(cyls)}\n")
    lines += [f"{len(V) + 2 * k} {len(V) + 2 * k + 1} {r:.9g} name={CYLINDER}\n"
              for k, (_, _, r) in enumerate(cyls)]  # fmt: skip
    lines.append("# 3D circles\n0\n")
    path.write_text("".join(lines))
    return CaoModel(path, len(V) + len(axis_points), len(segments), n_crease, len(polygons),
                    len(cyls))  # fmt: skip


def build(build_dir: str | Path) -> Path:
    """Configure and compile ``examples/visp_mbt`` in ``build_dir`` (``nice -n 10``, Release);
    return the executable. Needs ViSP's and nlohmann-json's development packages and cmake.

    Raises:
      RuntimeError: cmake failed (its output's tail in the message).
    """
    build_dir = Path(build_dir)
    for cmd in (
        ["nice", "-n", "10", "cmake", "-S", str(SOURCE), "-B", str(build_dir),
         "-DCMAKE_BUILD_TYPE=Release"],
        ["nice", "-n", "10", "cmake", "--build", str(build_dir)],
    ):  # fmt: skip
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        if out.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stdout[-2000:]}{out.stderr[-2000:]}")
    return build_dir / BINARY


def run_job(
    cases: Sequence[edge_cases.Case],
    obj: objects.ObjectModel,
    build_dir: str | Path,
    workdir: str | Path,
    track_calls: int = 1,
    *,
    crease_deg: float = 30.0,
    occluder_deg: float = 10.0,
    cylinders: bool = True,
    me: dict | None = None,
    fresh_tracker: bool = False,
    dump_sites: bool = False,
) -> list[dict]:
    """Run the ViSP program on ``cases``; return its per-image results (the fields that
    ``examples/visp_mbt/visp_mbt.cpp``'s header lists).

    Writes ``workdir/model.cao``, ``workdir/img_NNNN.png`` (RGB; ViSP converts to grey),
    ``workdir/job.json`` and reads ``workdir/out.json``. ``crease_deg``, ``occluder_deg`` and
    ``cylinders`` go to :func:`write_cao`; ``me`` overrides entries of :data:`ME`;
    ``fresh_tracker`` makes the program load the model anew for every image (the same results,
    slower); ``dump_sites`` adds each image's moving-edge sites (``sites``: (S, 3) array of u,
    v, state) for debugging.
    Each result holds ``T_co`` (4, 4) and ``T_co_calls`` (track_calls, 4, 4) as arrays, ``ms``
    (track_calls,) per-call wall times, ms, ``init_ms``, ``ok``, ``error``, ``n_features``,
    ``residual_px``.

    Raises:
      RuntimeError: the program failed (exit status not 0).
    """
    import cv2

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    cao = write_cao(obj, workdir / "model.cao", crease_deg, occluder_deg, cylinders)
    images = []
    for i, c in enumerate(cases):
        png = workdir / f"img_{i:04d}.png"
        if not cv2.imwrite(str(png), np.ascontiguousarray(c.rgb[..., ::-1])):
            raise RuntimeError(f"cannot write {png}")
        images.append({"path": str(png), "T_co": np.asarray(c.T_start, float).tolist()})
    K = np.asarray(cases[0].K, np.float64) if cases else np.eye(3)
    job = {
        "model": str(cao.path), "K": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        "untracked": [OCCLUDER], "me": {**ME, **(me or {})}, "near": 0.01, "far": 1.0,
        "scanline": True, "track_calls": int(track_calls), "fresh_tracker": bool(fresh_tracker),
        "dump_sites": bool(dump_sites), "images": images,
    }  # fmt: skip
    (workdir / "job.json").write_text(json.dumps(job))
    binary = Path(build_dir) / BINARY
    out = subprocess.run(
        [str(binary), str(workdir / "job.json"), str(workdir / "out.json")],
        capture_output=True, text=True, timeout=600 + 10 * len(images) * int(track_calls),
    )  # fmt: skip
    if out.returncode != 0:
        raise RuntimeError(f"{binary} failed ({out.returncode}): {out.stderr[-2000:]}")
    results = json.loads((workdir / "out.json").read_text())["results"]
    for r in results:
        r["T_co"] = np.asarray(r["T_co"], np.float64)
        r["T_co_calls"] = np.asarray(r["T_co_calls"], np.float64).reshape(-1, 4, 4)
        r["ms"] = np.asarray(r["ms"], np.float64)
        if "sites" in r:
            r["sites"] = np.asarray(r["sites"], np.float64).reshape(-1, 3)
    return results


def run(
    cases: Sequence[edge_cases.Case],
    obj: objects.ObjectModel,
    build_dir: str | Path,
    workdir: str | Path,
    track_calls: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """ViSP's poses and times on ``cases`` (:func:`run_job`).

    Returns:
      ``(poses (n, 4, 4), ms_per_track (n,))``: the pose after the last ``track()`` call (after
      a failed call, the tracker's pose then; before any, the start) and the mean wall time of
      one ``track()`` call, ms.
    """
    results = run_job(cases, obj, build_dir, workdir, track_calls)
    poses = np.stack([r["T_co"] for r in results]) if results else np.zeros((0, 4, 4))
    ms = np.array([r["ms"].mean() if r["ms"].size else np.nan for r in results])
    return poses, ms


def l_bracket(name: str = "l_bracket") -> objects.ObjectModel:
    """An L-profile bracket: legs of 60 and 40 mm (outer lengths), 6 mm thick, extruded 30 mm.

    The profile (x along the long leg, z up) is extruded along y, written to a temporary STL and
    read back with :func:`jaxvs.objects.load` (object frame and keypoints as for any user part).
    """
    prof = np.array([[0, 0], [60, 0], [60, 6], [6, 6], [6, 40], [0, 40]], np.float64)  # mm
    n = len(prof)
    v = np.concatenate([np.c_[prof[:, 0], np.zeros(n), prof[:, 1]],
                        np.c_[prof[:, 0], np.full(n, 30.0), prof[:, 1]]])  # fmt: skip
    fan = [[0, k, k + 1] for k in range(1, n - 1)]  # the profile is star-shaped from vertex 0
    faces = [[a, c, b] for a, b, c in fan] + [[a + n, b + n, c + n] for a, b, c in fan]
    for k in range(n):
        j = (k + 1) % n
        faces += [[k, j, j + n], [k, j + n, k + n]]
    mesh = trimesh.Trimesh(v, np.array(faces), process=True)
    mesh.fix_normals()
    with tempfile.TemporaryDirectory() as tmp:
        stl = Path(tmp) / f"{name}.stl"
        mesh.export(stl)
        return objects.load(stl, name, units="mm")


def load_part(name: str) -> objects.ObjectModel:
    """A built-in part by name, or ``l_bracket`` (:func:`l_bracket`)."""
    return l_bracket() if name == "l_bracket" else objects.get(name)


def summary(final_px: np.ndarray, start_px: np.ndarray, ms: np.ndarray) -> dict:
    """Median final and start keypoint error (px), % of cases under 1 px, median ms per call."""
    final_px = np.asarray(final_px, np.float64)
    return {
        "median_px": float(np.median(final_px)),
        "under_1px_pct": float(100 * np.mean(final_px < 1.0)),
        "median_start_px": float(np.median(start_px)),
        "median_ms": float(np.median(ms)),
    }


def _edges_refine(cases, obj):
    """``jaxvs.edges.refine`` on ``cases`` (jitted once): final poses (n, 4, 4), ms per call (n,),
    or None when ``jaxvs.edges`` has no ``refine``."""
    try:
        from jaxvs import edges
    except ImportError:
        return None
    if not hasattr(edges, "refine"):
        return None
    import jax

    em = edges.model(obj)
    K = np.asarray(cases[0].K, np.float64)
    f = jax.jit(lambda img, T: edges.refine(img, T, em, K))
    jax.block_until_ready(f(cases[0].rgb, cases[0].T_start))  # compile
    poses, ms = [], []
    for c in cases:
        t0 = time.perf_counter()
        T, _info = jax.block_until_ready(f(c.rgb, c.T_start))
        ms.append(1e3 * (time.perf_counter() - t0))
        poses.append(np.asarray(T, np.float64))
    return np.stack(poses), np.array(ms)


def main(argv: Sequence[str] | None = None) -> None:
    """Command line: ViSP (and ``jaxvs.edges.refine``) per part on held-out cases."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--parts", default="zigzag,pipe,gear,cat,connector,l_bracket",
                    help="comma-separated built-in parts and/or l_bracket")  # fmt: skip
    ap.add_argument("--n", type=int, default=40, help="cases per part")
    ap.add_argument("--occluded", action="store_true", help="occluders on every render")
    ap.add_argument("--seed", type=int, default=edge_cases.SEED)
    ap.add_argument("--start-px", type=float, nargs=2, default=(3.0, 8.0))
    ap.add_argument("--distance", type=float, nargs=2, default=None,
                    help="depth range, m (default 0.1 0.3; 0.15 0.3 for l_bracket)")  # fmt: skip
    ap.add_argument("--track-calls", type=int, default=1)
    ap.add_argument("--crease-deg", type=float, default=30.0)
    ap.add_argument("--occluder-deg", type=float, default=10.0)
    ap.add_argument("--no-cylinders", action="store_true", help="crease lines only")
    ap.add_argument("--build-dir", default=str(ROOT / "build" / "visp_mbt"))
    ap.add_argument("--workdir", default=None, help="default: a temporary folder")
    ap.add_argument("--no-edges", action="store_true", help="ViSP only")
    args = ap.parse_args(argv)

    binary = build(args.build_dir)
    shown = " ".join(sys.argv[1:] if argv is None else argv)
    print(f"command: python -m benchmarks.visp_mbt {shown}")
    print(f"binary: {binary}  load average: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    head = (f"{'part':<10} {'n':>3} {'start':>6} | {'ViSP px':>7} {'<1px%':>6} {'ms':>6} "
            f"{'fail':>4} | {'edges px':>8} {'<1px%':>6} {'ms':>6}")  # fmt: skip
    print(head)
    print("-" * len(head))
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.parts.split(","):
            obj = load_part(name)
            dist = tuple(args.distance) if args.distance else (
                (0.15, 0.3) if name == "l_bracket" else (0.1, 0.3))  # fmt: skip
            cs = edge_cases.cases(obj, args.n, occluded=args.occluded, seed=args.seed,
                                  start_px=tuple(args.start_px), distance=dist)  # fmt: skip
            X = np.asarray(obj.keypoints)
            start = np.array([c.start_px for c in cs])
            T_true = np.stack([c.T_true for c in cs])
            wd = Path(args.workdir) / name if args.workdir else Path(tmp) / name
            res = run_job(cs, obj, args.build_dir, wd, args.track_calls,
                          crease_deg=args.crease_deg, occluder_deg=args.occluder_deg,
                          cylinders=not args.no_cylinders)  # fmt: skip
            poses = np.stack([r["T_co"] for r in res])
            ms = np.array([r["ms"].mean() if r["ms"].size else np.nan for r in res])
            fails = sum(not r["ok"] for r in res)
            v = summary(edge_cases.keypoint_rms_px(poses, T_true, X, cs[0].K), start, ms)
            row = (f"{name:<10} {len(cs):>3} {v['median_start_px']:>6.2f} | "
                   f"{v['median_px']:>7.3f} {v['under_1px_pct']:>6.1f} {v['median_ms']:>6.2f}"
                   f" {fails:>4}")  # fmt: skip
            jx = None if args.no_edges else _edges_refine(cs, obj)
            if args.no_edges:
                row += f" | {'(skipped: --no-edges)':>22}"
            elif jx is not None:
                e = summary(edge_cases.keypoint_rms_px(jx[0], T_true, X, cs[0].K), start, jx[1])
                row += (
                    f" | {e['median_px']:>8.3f} {e['under_1px_pct']:>6.1f} {e['median_ms']:>6.2f}"
                )
            else:
                row += f" | {'(jaxvs.edges.refine not available)':>22}"
            print(row, flush=True)
    print("start/px: median start keypoint error; px: median final keypoint RMS error (all "
          "keypoints); <1px%: cases under 1 px; ms: median time of one track() / refine call; "
          "fail: ViSP track() exceptions")  # fmt: skip


if __name__ == "__main__":
    main()
