"""The object library: the paper's five textureless parts as procedural meshes, and user CAD parts.

The paper servoes on five textureless parts, Zigzag, Pipe, Gear, Cat and Connector, whose CAD
models it does not publish. They are built here from a few lines of geometry each, in metres,
watertight and with outward normals, and none has a rotational symmetry (so a pose is defined) or a
mirror symmetry:

- ``zigzag``: a bar 7 mm wide and 9 mm high bent into four straight legs of unequal length
  (30, 20, 26, 14 mm) at +-45 degrees, with a wide chamfer along one top edge only.
- ``pipe``: a tube (outer radius 6 mm, bore 4 mm) with legs of 28 and 16 mm joined by a 90 degree
  bend, a flange on the long leg only, and one lug on the flange, out of the bend plane.
- ``gear``: a spur gear of 14 teeth with one tooth missing, a keyway in its bore at 100 degrees
  from the gap, and a hub with a set-screw boss on one face only.
- ``cat``: a sitting cat's silhouette (ears of different height, tail curled to one side) lying
  flat, in relief: tail 5 mm, body 8 mm, head 11 mm thick.
- ``connector``: a 4 x 2 housing of 9 mm cells with one lower corner (a keying step) and five pins
  in a pattern with no symmetry.

Object frame (all five and every mesh :func:`load` returns): the origin is the centre of the bottom
face of the axis-aligned bounding box, z up, so the part rests on the table plane ``z = 0`` with the
origin under its middle. Lengths in metres.

Keypoints follow PVNet (Peng et al. 2019): ``N`` points by farthest point sampling (FPS) over
10,000 points spread over the surface, starting from the point farthest from their centroid (the
centroid stays in the FPS distance, as PVNet's ``farthest_point_sampling(init_center=True)`` does),
then the centre of the bounding box, last: ``keypoints`` has shape ``(N + 1, 3)``. The surface
points
come from a low-discrepancy sequence (area-stratified triangle choice, R2 sequence inside each
triangle), not from a random generator, so keypoints are the same on every run and platform for
the same mesh. ``diameter`` is the largest distance between two vertices (BOP, LINEMOD).

A user's part travels as a :class:`UserPart`: its file and the :func:`load` options (units,
keypoint count, symmetry), frozen and hashable, so it can key caches and be stored as JSON
(:meth:`UserPart.to_json`, :func:`user_part`) next to whatever was made from it.

Wherever a part is asked for (``jaxvs evaluate --objects``, ``--object`` of the other commands,
:func:`jaxvs.evaluation.evaluate`), it is a built-in name or the path of the user's CAD file:
:func:`part` and :func:`parts` resolve either (:func:`is_path` says which a string is), and
:func:`part_source` says where a part comes from without loading it. A file's part is named by
the file's stem (``brackets/lbracket.stl`` is ``"lbracket"``), so that stem must differ from the
built-in names and from the other parts' names.

For MuJoCo, :meth:`ObjectModel.mjcf_asset` writes the mesh inline (``<mesh vertex=... face=...>``,
no file needed) or refers to a file from :meth:`ObjectModel.write_mesh`;
:meth:`ObjectModel.mjcf_body` writes a body with the mesh geom, and :meth:`ObjectModel.mjcf_model`
a complete model.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import trimesh

from jaxvs._checks import choice, int_at_least

__all__ = [
    "ObjectModel",
    "UserPart",
    "get",
    "is_path",
    "load",
    "names",
    "part",
    "part_source",
    "parts",
    "user_part",
]

_NAMES = ("zigzag", "pipe", "gear", "cat", "connector")
_FORMATS = (".stl", ".obj", ".ply")
_UNITS = ("m", "mm", "auto")
_DIAMETER_RANGE = (0.005, 1.0)  # m, what load() accepts
_N_SURFACE = 10_000  # surface points that FPS chooses from
_MM = 1e-3
_SEPARATORS = tuple(sep for sep in {"/", os.sep, os.altsep} if sep)
_DEFAULT_OPTIONS = {"units": "auto", "n_keypoints": 8, "symmetric": False}


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectModel:
    """A rigid part: its mesh in the object frame and what the servo loop needs of it.

    Attributes:
      name: identifier, also the default MuJoCo body name.
      mesh: watertight ``trimesh.Trimesh`` in metres, object frame (module docstring); treat it as
        read-only.
      diameter: largest distance between two vertices, metres.
      keypoints: ``(N + 1, 3)`` model keypoints ``X_o``: ``N`` FPS surface points, then the
        bounding-box centre (last). Read-only.
      symmetric: whether the part has a symmetry that makes its pose ambiguous (ADD-S instead of
        ADD); False for the five built-in parts.
    """

    name: str
    mesh: trimesh.Trimesh
    diameter: float
    keypoints: np.ndarray
    symmetric: bool = False

    def write_mesh(self, directory: str | Path, fmt: str = "stl") -> Path:
        """Write the mesh (metres) to ``directory/<name>.<fmt>``, ``fmt`` = stl | obj; return it."""
        choice(fmt, "fmt", ("stl", "obj"))
        path = Path(directory) / f"{self.name}.{fmt}"
        path.parent.mkdir(parents=True, exist_ok=True)
        self.mesh.export(path)
        return path

    def mjcf_asset(self, mesh_name: str | None = None, file: str | Path | None = None) -> str:
        """An MJCF ``<mesh>`` asset, the mesh inline or read from ``file`` (:meth:`write_mesh`).

        The mass properties are computed from the closed volume (``inertia="exact"``).
        """
        mesh_name = f"{self.name}_mesh" if mesh_name is None else mesh_name
        if file is not None:
            return (
                f'<mesh name={quoteattr(mesh_name)} file={quoteattr(str(file))} inertia="exact"/>'
            )
        vertex = " ".join(np.char.mod("%.9g", np.asarray(self.mesh.vertices).ravel()))
        face = " ".join(map(str, np.asarray(self.mesh.faces).ravel()))
        return (
            f'<mesh name={quoteattr(mesh_name)} inertia="exact" vertex="{vertex}" face="{face}"/>'
        )

    def mjcf_body(
        self,
        name: str | None = None,
        pos: Sequence[float] = (0.0, 0.0, 0.0),
        quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
        rgba: Sequence[float] = (0.75, 0.75, 0.72, 1.0),
        *,
        mesh_name: str | None = None,
        density: float = 1240.0,
        freejoint: bool = False,
    ) -> str:
        """An MJCF ``<body>`` holding the mesh geom, placed at ``pos`` with ``quat`` = (w, x, y, z).

        ``density`` (kg/m^3) defaults to a plastic (PLA); ``freejoint`` makes the
        part free to move (otherwise it is fixed to its parent). The body frame is the object frame.
        """
        name = self.name if name is None else name
        mesh_name = f"{self.name}_mesh" if mesh_name is None else mesh_name
        joint = f"<freejoint name={quoteattr(name + '_joint')}/>" if freejoint else ""
        return (
            f"<body name={quoteattr(name)} pos={_attr(pos, 3, 'pos')} "
            f"quat={_attr(quat, 4, 'quat')}>"
            f'{joint}<geom name={quoteattr(name + "_geom")} type="mesh" '
            f'mesh={quoteattr(mesh_name)} rgba={_attr(rgba, 4, "rgba")} density="{density:.9g}"/>'
            "</body>"
        )

    def mjcf_model(self, **body_kwargs) -> str:
        """A complete MJCF model with the part in the world body (for a quick look or a test)."""
        return (
            f"<mujoco model={quoteattr(self.name)}><asset>{self.mjcf_asset()}</asset>"
            f"<worldbody>{self.mjcf_body(**body_kwargs)}</worldbody></mujoco>"
        )


@dataclasses.dataclass(frozen=True)
class UserPart:
    """A user's CAD part as :func:`load` reads it: the file and the load options.

    Frozen and hashable (a cache key); :meth:`to_json` / :func:`user_part` store and restore it.
    The part's name is not part of it (the same file may be served under any name).

    Attributes:
      path: mesh file (STL, OBJ or PLY), as a string.
      units: ``"auto"``, ``"m"`` or ``"mm"`` (:func:`load`).
      n_keypoints: number ``N`` of FPS keypoints (the bounding-box centre is added).
      symmetric: the part has a pose-ambiguous symmetry (ADD-S instead of ADD).

    Raises:
      ValueError: an unknown ``units``, ``n_keypoints`` not an int >= 1, ``symmetric`` not a bool.
    """

    path: str
    units: str = "auto"
    n_keypoints: int = 8
    symmetric: bool = False

    def __post_init__(self):
        object.__setattr__(self, "path", os.fspath(self.path))
        n, sym = _load_options(self.units, self.n_keypoints, self.symmetric)
        object.__setattr__(self, "n_keypoints", n)
        object.__setattr__(self, "symmetric", sym)

    def load(self, name: str | None = None) -> ObjectModel:
        """The part as an :class:`ObjectModel` (:func:`load` with these options)."""
        return load(self.path, name, self.units, self.n_keypoints, self.symmetric)

    def resolved(self) -> UserPart:
        """The same part with an absolute, symlink-free path (one part, however it was named)."""
        return dataclasses.replace(self, path=str(Path(self.path).resolve()))

    def options(self) -> dict:
        """The load options: ``{"units", "n_keypoints", "symmetric"}``."""
        return {"units": self.units, "n_keypoints": self.n_keypoints, "symmetric": self.symmetric}

    def to_json(self) -> dict:
        """``{"path", "units", "n_keypoints", "symmetric"}``; :func:`user_part` reads it back."""
        return {"path": self.path, **self.options()}


def user_part(mesh) -> UserPart | None:
    """``mesh`` as a :class:`UserPart`: None stays None (a built-in part); a path (str or
    ``os.PathLike``) is that file with the default options; a :class:`UserPart` is returned as is;
    a dict is :meth:`UserPart.to_json`'s output.

    Raises:
      TypeError: anything else. ValueError: bad options (:class:`UserPart`).
    """
    if mesh is None or isinstance(mesh, UserPart):
        return mesh
    if isinstance(mesh, str | os.PathLike):
        return UserPart(os.fspath(mesh))
    if isinstance(mesh, dict):
        return UserPart(**mesh)
    raise TypeError(f"mesh must be a path, a UserPart or None, got {type(mesh).__name__}")


def names() -> tuple[str, ...]:
    """The built-in parts, in the paper's order."""
    return _NAMES


def get(name: str) -> ObjectModel:
    """The built-in part ``name`` (case-insensitive): one of :func:`names`."""
    key = choice(str(name).lower(), "name", _NAMES)
    model = _builtin(key)
    return dataclasses.replace(model, mesh=model.mesh.copy())


def load(
    path: str | Path,
    name: str | None = None,
    units: str = "auto",
    n_keypoints: int = 8,
    symmetric: bool = False,
) -> ObjectModel:
    """Load a user's CAD part (STL, OBJ or PLY) as an :class:`ObjectModel`.

    The mesh is checked (readable, closed, enclosing a volume, a plausible size), turned outward if
    it was inside out, moved into the object frame of the module docstring, and given keypoints and
    a diameter exactly as the built-in parts are.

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


def is_path(spec) -> bool:
    """Whether :func:`part` takes ``spec`` as the path of a CAD file (rather than a built-in name).

    An ``os.PathLike`` always is one. A string is one unless it is a built-in name (any case, so
    a file ``gear`` without a suffix in the working directory is still the built-in gear) and
    then only if it ends in a mesh suffix (``.stl``, ``.obj``, ``.ply``, any case), or holds a
    path separator (``parts/bracket``, ``./bracket``), or names something that exists (a file
    with another suffix, a directory: :func:`part` then says what is wrong with it). Anything
    else (a :class:`UserPart`, an :class:`ObjectModel`, another string) is not.
    """
    if isinstance(spec, os.PathLike):
        return True
    if not isinstance(spec, str) or spec.lower() in _NAMES:
        return False
    return (
        Path(spec).suffix.lower() in _FORMATS
        or any(sep in spec for sep in _SEPARATORS)
        or os.path.exists(os.path.expanduser(spec))
    )


def part_source(
    spec, units: str = "auto", n_keypoints: int = 8, symmetric: bool = False
) -> tuple[str, UserPart | None]:
    """Where the part ``spec`` comes from, without loading its mesh: ``(name, None)`` for a
    built-in part, ``(stem, UserPart)`` for a CAD file.

    Args:
      spec: a built-in name (case-insensitive: ``"Gear"`` is ``"gear"``), the path of a CAD file
        (a string that :func:`is_path` takes as one, or an ``os.PathLike``; ``~`` is expanded),
        or a :class:`UserPart` (its own options).
      units, n_keypoints, symmetric: :func:`load`'s options for a path (a built-in part's
        keypoints are fixed, and a :class:`UserPart` carries its own: other values than the
        defaults are refused for them).

    Raises:
      ValueError: an unknown name (neither built-in nor a path); a file whose stem is a
        built-in name (``gear.stl``: rename or copy it, e.g. ``my_gear.stl``); an unsupported
        suffix; options given for a built-in part or a :class:`UserPart`; bad options.
      FileNotFoundError: no file at the path. IsADirectoryError: the path is a directory.
      TypeError: ``spec`` is none of the above (an :class:`ObjectModel` is loaded already).
    """
    given = _given_options(units, n_keypoints, symmetric)
    if isinstance(spec, UserPart):
        user = spec
    elif is_path(spec):
        user = UserPart(os.path.expanduser(os.fspath(spec)), units, n_keypoints, symmetric)
        given = {}
    elif isinstance(spec, str):
        name = spec.lower()
        if name not in _NAMES:
            raise ValueError(
                f"unknown object {spec!r}: choose from {list(_NAMES)} or give a path to an "
                "STL/OBJ/PLY file"
            )
        if given:
            raise ValueError(
                f"{_options_text(given)} only to a part given as a CAD file, not to the "
                f"built-in part {name!r} (its units and keypoints are fixed)"
            )
        return name, None
    else:
        raise TypeError(
            "a part is a built-in name, the path of a CAD file or a UserPart, got "
            f"{type(spec).__name__}"
        )
    if given:
        raise ValueError(
            f"{_options_text(given)} only to a part given as a path: {user} carries its own"
        )
    path = Path(user.path)
    if path.is_dir():
        raise IsADirectoryError(
            f"{path} is a directory, not a mesh file: give the STL, OBJ or PLY file of the part"
        )
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    if path.suffix.lower() not in _FORMATS:
        raise ValueError(
            f"unsupported mesh format {path.suffix!r} for {path}: expected one of {list(_FORMATS)}"
        )
    if path.stem.lower() in _NAMES:
        raise ValueError(
            f"{path} would be named {path.stem!r} (its file's stem), the name of the built-in "
            f"part {path.stem.lower()!r}: copy or rename the file, e.g. to {_renamed(path)}"
        )
    return path.stem, user


def part(spec, units: str = "auto", n_keypoints: int = 8, symmetric: bool = False) -> ObjectModel:
    """The part ``spec``: a built-in name (case-insensitive), the path of a CAD file (see
    :func:`is_path`; loaded by :func:`load` with ``units``, ``n_keypoints`` and ``symmetric`` and
    named by its stem), a :class:`UserPart` (loaded with its options, named by its file's stem)
    or an :class:`ObjectModel` (returned as it is).

    Raises:
      As :func:`part_source` (unknown name, missing file, directory, a stem that is a built-in
      name, options for a built-in part), and as :func:`load` (a mesh that is not a solid of a
      plausible size). Options other than the defaults are refused for an :class:`ObjectModel`.
    """
    if isinstance(spec, ObjectModel):
        if given := _given_options(units, n_keypoints, symmetric):
            raise ValueError(
                f"{_options_text(given)} only to a part given as a path: the part "
                f"{spec.name!r} is loaded already"
            )
        return spec
    name, user = part_source(spec, units, n_keypoints, symmetric)
    return get(name) if user is None else user.load(name)


def parts(
    specs,
    units: str = "auto",
    n_keypoints: int = 8,
    symmetric: bool = False,
    *,
    what: str = "parts",
) -> list[ObjectModel]:
    """The parts ``specs`` (each as :func:`part` takes it), in order, with distinct names.

    ``units``, ``n_keypoints`` and ``symmetric`` apply to the specs given as paths
    (:func:`is_path`) only, so built-in names and CAD files mix: ``parts(["gear",
    "lbracket.stl"], units="mm")``. Names are compared case-insensitively. ``what`` names the
    argument in the messages (e.g. ``"--objects"``).

    Raises:
      ValueError: no part; a name given twice; a file whose stem is another part's name
        (built-in or not: copy or rename the file, e.g. ``my_gear.stl``); and what :func:`part`
        raises (the message starts with ``what``; FileNotFoundError and IsADirectoryError keep
        their type).
      TypeError: ``specs`` is a single part rather than a sequence of them.
    """
    if isinstance(specs, str | os.PathLike | UserPart | ObjectModel):
        raise TypeError(f"{what} must be a sequence of parts, got the single part {specs!r}")
    given = list(specs)
    if not given:
        raise ValueError(f"{what} must name at least one, got {given}")
    options = {"units": units, "n_keypoints": n_keypoints, "symmetric": symmetric}
    sources = []
    for spec in given:
        try:
            if isinstance(spec, ObjectModel):
                sources.append((spec.name, None))
            else:
                sources.append(part_source(spec, **options if is_path(spec) else {}))
        except (ValueError, OSError) as err:
            raise type(err)(f"{what}: {err}") from None
    names_ = [name.lower() for name, _ in sources]
    twice = sorted({n for n in names_ if names_.count(n) > 1})
    if twice:
        first = names_.index(twice[0])
        second = names_.index(twice[0], first + 1)
        a, b = sources[first][1], sources[second][1]
        same = a is not None and b is not None and Path(a.path).resolve() == Path(b.path).resolve()
        if (a is None and b is None) or same:
            raise ValueError(f"{what} must not repeat a name, got {given} ({twice} repeated)")
        path, other = (b.path, first) if b is not None else (a.path, second)
        path = Path(path)
        raise ValueError(
            f"{what}: {path} would be named {path.stem!r} (its file's stem), as "
            f"{_label(given[other], *sources[other])} is: each part needs a name of its own, "
            f"so copy or rename the file, e.g. to {_renamed(path)}"
        )
    out = []
    for spec, (name, user) in zip(given, sources, strict=True):
        if isinstance(spec, ObjectModel):
            out.append(spec)
            continue
        try:
            out.append(get(name) if user is None else user.load(name))
        except (ValueError, OSError) as err:
            raise type(err)(f"{what}: {err}") from None
    return out


def _given_options(units, n_keypoints, symmetric) -> dict:
    """The load options that differ from :func:`load`'s defaults."""
    options = {"units": units, "n_keypoints": n_keypoints, "symmetric": symmetric}
    return {k: v for k, v in options.items() if v != _DEFAULT_OPTIONS[k]}


def _options_text(given: dict) -> str:
    """``"units applies"``, ``"units and symmetric apply"``: the options' names and verb."""
    return " and ".join(given) + (" applies" if len(given) == 1 else " apply")


def _label(spec, name: str, user: UserPart | None) -> str:
    """A part as the messages name it: its file, or the (built-in) part's name."""
    if user is not None:
        return str(user.path)
    if isinstance(spec, ObjectModel):
        return f"the part {name!r}"
    return f"the built-in part {name!r}"


def _renamed(path: Path) -> Path:
    """``path`` with ``my_`` before its name: the example of a rename in the messages."""
    return path.with_name(f"my_{path.name}")


# ---------------------------------------------------------------------------------------------
# Checks, frame, keypoints, diameter


def _load_options(units, n_keypoints, symmetric) -> tuple[int, bool]:
    """The options of :func:`load` and :class:`UserPart`, checked in one place: ``units`` one of
    ``_UNITS``, ``n_keypoints`` an int >= 1 (NumPy integers too, booleans not), ``symmetric`` a
    bool (or ``np.bool_``); return ``(int(n_keypoints), bool(symmetric))``."""
    choice(units, "units", _UNITS)
    n = int_at_least(n_keypoints, "n_keypoints", 1)
    if not isinstance(symmetric, bool | np.bool_):
        raise ValueError(f"symmetric must be a bool, got {symmetric!r}")
    return n, bool(symmetric)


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


def _attr(values: Sequence[float], n: int, what: str) -> str:
    values = np.asarray(values, dtype=np.float64).ravel()
    if values.shape != (n,):
        raise ValueError(f"{what} must have {n} numbers, got {values.size}")
    return '"' + " ".join(f"{v:.9g}" for v in values) + '"'


# ---------------------------------------------------------------------------------------------
# Mesh building blocks. Each returns (vertices, faces); _solid merges coincident vertices,
# checks the result is closed and turns it outward.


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


# ---------------------------------------------------------------------------------------------
# The five parts (dimensions in mm, converted at the end)


def _zigzag() -> trimesh.Trimesh:
    lengths, angle = (30.0, 20.0, 26.0, 14.0), np.radians(45.0)
    width, height, chamfer = 7.0, 9.0, 4.5
    heading = np.array([angle if i % 2 == 0 else -angle for i in range(len(lengths))])
    step = np.stack([np.cos(heading), np.sin(heading)], 1) * np.asarray(lengths)[:, None]
    path = np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    normal = np.stack([-np.sin(heading), np.cos(heading)], 1)  # left of each leg
    # Mitred joints: the cross-section at a joint lies along the bisector, stretched.
    miter = np.concatenate([normal[:1], normal[:-1] + normal[1:], normal[-1:]])
    miter /= np.linalg.norm(miter, axis=1, keepdims=True)
    miter /= np.sum(miter * np.concatenate([normal[:1], normal]), axis=1, keepdims=True)
    half = width / 2
    profile = np.array(  # (u along the left normal, z), chamfer on the left top edge only
        [
            [-half, 0.0],
            [half, 0.0],
            [half, height - chamfer],
            [half - chamfer, height],
            [-half, height],
        ]
    )
    xy = path[None, :, :] + profile[:, None, :1] * miter[None, :, :]
    z = np.broadcast_to(profile[:, None, 1:], xy.shape[:2] + (1,))
    return _solid([_sweep(np.concatenate([xy, z], axis=-1) * _MM, closed=False)], "zigzag")


def _pipe() -> trimesh.Trimesh:
    leg_a, leg_b, bend, bend_angle = 28.0, 16.0, 14.0, np.pi / 2
    r_out, r_in, r_flange, t_flange = 6.0, 4.0, 10.0, 3.0
    lug, lug_at, lug_half_width = 5.0, np.radians(60.0), np.radians(35.0)
    arc = bend * bend_angle
    length = leg_a + arc + leg_b
    s = np.unique(
        np.concatenate([[0.0, t_flange, leg_a, length], leg_a + np.linspace(0.0, arc, 13)])
    )
    theta = np.arange(64) * (2 * np.pi / 64)  # around the tube, 0 = left of the path, pi/2 = up
    dtheta = np.angle(np.exp(1j * (theta - lug_at)))
    r_f = r_flange + lug * np.where(
        np.abs(dtheta) < lug_half_width, 0.5 + 0.5 * np.cos(np.pi * dtheta / lug_half_width), 0.0
    )
    # Profile loop in (arc length, radius): flange face, outer wall, far end, bore, near end.
    outer_s = s[s > t_flange]
    loop_s = np.concatenate([[0.0, t_flange, t_flange], outer_s, s[::-1]])
    n = len(loop_s)
    loop_r = np.empty((n, len(theta)))
    loop_r[0] = loop_r[1] = r_f
    loop_r[2 : 3 + len(outer_s)] = r_out
    loop_r[3 + len(outer_s) :] = r_in

    def centre_and_left(si):
        phi = np.clip((si - leg_a) / bend, 0.0, bend_angle)
        c = np.array([leg_a + bend * np.sin(phi), bend * (1 - np.cos(phi))])
        c = c + np.array([min(si, leg_a) - leg_a, 0.0])
        c = c + max(si - leg_a - arc, 0.0) * np.array([np.cos(phi), np.sin(phi)])
        return c, np.array([-np.sin(phi), np.cos(phi)])

    frames = [centre_and_left(si) for si in loop_s]
    c = np.array([f[0] for f in frames])[:, None, :]
    left = np.array([f[1] for f in frames])[:, None, :]
    xy = c + loop_r[..., None] * np.cos(theta)[None, :, None] * left
    z = loop_r * np.sin(theta)[None, :]
    grid = np.concatenate([xy, z[..., None]], axis=-1)
    return _solid([_sweep(grid * _MM, closed=True)], "pipe")


def _gear() -> trimesh.Trimesh:
    teeth, r_root, r_tip = 14, 21.0, 25.0
    r_bore, key_width, key_depth, key_at = 5.0, 2.4, 1.8, np.radians(100.0)
    r_hub, thickness, hub_height = 9.0, 8.0, 5.0
    boss_r, boss_at = 13.5, np.radians(40.0)  # a set-screw boss on the hub
    pitch = 2 * np.pi / teeth
    centres = np.arange(1, teeth) * pitch  # tooth 0 is missing
    frac = np.array([-0.3, -0.12, 0.12, 0.3])
    out_at = (centres[:, None] + frac * pitch).ravel()
    out_r = np.tile([r_root, r_tip, r_tip, r_root], teeth - 1)
    half = key_width / 2
    bottom = r_bore + key_depth
    edge, corner = math.asin(half / r_bore), math.atan2(half, bottom)
    in_at = key_at + np.array([-edge, -corner, corner, edge])
    in_r = np.array([r_bore, math.hypot(bottom, half), math.hypot(bottom, half), r_bore])
    hub_at = boss_at + np.radians([-18.0, -10.0, 10.0, 18.0])
    hub_r = np.array([r_hub, boss_r, boss_r, r_hub])
    theta = _angles(np.concatenate([out_at, in_at, hub_at]), np.radians(3.75))
    ro = _interp_periodic(theta, out_at, out_r)
    ri = _interp_periodic(
        theta, np.concatenate([in_at, [key_at + np.pi]]), np.concatenate([in_r, [r_bore]])
    )
    ri = np.where(np.abs(np.angle(np.exp(1j * (theta - key_at)))) < edge, ri, r_bore)
    rh = _interp_periodic(
        theta, np.concatenate([hub_at, [boss_at + np.pi]]), np.concatenate([hub_r, [r_hub]])
    )
    top = thickness + hub_height
    profile = [(ri, 0.0), (ro, 0.0), (ro, thickness), (rh, thickness), (rh, top), (ri, top)]
    grid = np.stack([_polar(r, theta, np.full_like(theta, zz)) for r, zz in profile])
    return _solid([_sweep(grid * _MM, closed=True)], "gear")


# fmt: off
_CAT_OUTLINE = np.array(  # a sitting cat, mm, x right, y up, counter-clockwise from the paws
    [
        [-14.0, 0.0], [16.0, 0.0], [24.0, 1.5], [30.0, 5.5], [33.0, 12.0], [32.5, 19.0],
        [29.5, 23.5], [27.0, 21.5], [28.5, 15.0], [27.0, 9.5], [22.0, 6.5], [17.5, 7.0],
        [18.5, 15.0], [17.0, 23.0], [12.5, 30.0], [14.5, 35.0], [15.0, 41.0], [14.0, 45.5],
        [15.5, 54.0], [8.5, 49.0], [2.0, 50.0], [-4.0, 50.0], [-9.5, 49.5], [-13.0, 58.0],
        [-15.0, 46.0], [-15.5, 40.0], [-13.5, 34.5], [-11.0, 30.5], [-15.0, 24.0],
        [-17.0, 16.0], [-16.5, 8.0],
    ]
)
# fmt: on


def _cat() -> trimesh.Trimesh:
    # A relief: tail 5 mm, body 8 mm, head and ears 11 mm thick, cut along the tail's root (1-11)
    # and the neck (14-27).
    n = len(_CAT_OUTLINE)
    tail = list(range(1, 12))
    head = list(range(14, 28))
    body = [*range(27, n), 0, 1, 11, 12, 13, 14]
    parts = _terraces(_CAT_OUTLINE, [(tail, 5.0), (body, 8.0), (head, 11.0)])
    return _solid([(v * _MM, f) for v, f in parts], "cat")


def _connector() -> trimesh.Trimesh:
    cell, k = 9.0, 16  # cell size; boundary samples per cell, at 2 pi i / k (corners included)
    heights = {(i, j): 10.0 for i in range(4) for j in range(2)}
    heights[(3, 1)] = 5.0  # keying step
    pins = {(0, 0), (1, 0), (2, 0), (0, 1), (2, 1)}
    pin_radius, pin_height = 1.8, 6.0
    levels = sorted({0.0, *heights.values()})
    theta = np.arange(k) * (2 * np.pi / k)
    square = np.stack([np.cos(theta), np.sin(theta)], 1)
    square = square / np.abs(square).max(axis=1, keepdims=True) * (cell / 2)
    circle = np.stack([np.cos(theta), np.sin(theta)], 1) * pin_radius
    q = k // 4
    sides = {  # (neighbour offset, boundary indices along that side, counter-clockwise)
        (1, 0): np.arange(-q // 2, q // 2 + 1) % k,
        (0, 1): np.arange(q // 2, q // 2 + q + 1) % k,
        (-1, 0): np.arange(q // 2 + q, q // 2 + 2 * q + 1) % k,
        (0, -1): np.arange(q // 2 + 2 * q, q // 2 + 3 * q + 1) % k,
    }
    ring = np.arange(k)
    nxt = (ring + 1) % k
    parts = []

    def lift(xy, zz):
        return np.concatenate([xy, np.full((len(xy), 1), zz)], axis=1)

    for (i, j), h in heights.items():
        c = (np.array([i, j]) + 0.5) * cell
        edge = c + square
        centre = np.zeros_like(ring)  # fan centre is vertex 0 of its part
        parts.append(
            (
                np.concatenate([lift(c[None], 0.0), lift(edge, 0.0)]),
                np.stack([centre, nxt + 1, ring + 1], 1),
            )
        )
        if (i, j) in pins:
            top_z = h + pin_height
            v = np.concatenate(
                [lift(c[None], top_z), lift(edge, h), lift(c + circle, h), lift(c + circle, top_z)]
            )
            e, p, t = 1 + ring, 1 + k + ring, 1 + 2 * k + ring
            e1, p1, t1 = 1 + nxt, 1 + k + nxt, 1 + 2 * k + nxt
            f = [
                np.stack([e, e1, p1], 1),
                np.stack([e, p1, p], 1),  # annulus around the pin
                np.stack([p, p1, t1], 1),
                np.stack([p, t1, t], 1),  # pin wall
                np.stack([centre, t, t1], 1),
            ]  # pin top
            parts.append((v, np.concatenate(f)))
        else:
            parts.append(
                (
                    np.concatenate([lift(c[None], h), lift(edge, h)]),
                    np.stack([centre, ring + 1, nxt + 1], 1),
                )
            )
        for (di, dj), idx in sides.items():
            z_lo = heights.get((i + di, j + dj), 0.0)
            zs = [zz for zz in levels if z_lo <= zz <= h]
            if len(zs) < 2:
                continue
            wall = np.stack([lift(edge[idx], zz) for zz in zs], axis=1)  # (points, levels, 3)
            parts.append((wall.reshape(-1, 3), _grid_faces(len(idx), len(zs), False, False)))
    return _solid([(v * _MM, f) for v, f in parts], "connector")


_BUILDERS = {
    "zigzag": _zigzag,
    "pipe": _pipe,
    "gear": _gear,
    "cat": _cat,
    "connector": _connector,
}


@functools.cache
def _builtin(name: str) -> ObjectModel:
    return _model(name, _BUILDERS[name](), 8, False)
