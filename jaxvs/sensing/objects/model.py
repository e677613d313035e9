"""A part as the servo loop sees it (:class:`ObjectModel`, with its MuJoCo text) and a user's
CAD part as it is stored and loaded (:class:`UserPart`): the package docstring
(:mod:`jaxvs.sensing.objects`) describes the object frame and the keypoints."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import trimesh

from jaxvs._checks import choice, int_at_least

_UNITS = ("m", "mm", "auto")


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectModel:
    """A rigid part: its mesh in the object frame and what the servo loop needs of it.

    Attributes:
      name: identifier, also the default MuJoCo body name.
      mesh: watertight ``trimesh.Trimesh`` in metres, object frame (:mod:`jaxvs.sensing.objects`);
        treat it as read-only.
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
        from jaxvs.sensing.objects.cad import load  # cad builds on this module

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


def _load_options(units, n_keypoints, symmetric) -> tuple[int, bool]:
    """The options of :func:`load` and :class:`UserPart`, checked in one place: ``units`` one of
    ``_UNITS``, ``n_keypoints`` an int >= 1 (NumPy integers too, booleans not), ``symmetric`` a
    bool (or ``np.bool_``); return ``(int(n_keypoints), bool(symmetric))``."""
    choice(units, "units", _UNITS)
    n = int_at_least(n_keypoints, "n_keypoints", 1)
    if not isinstance(symmetric, bool | np.bool_):
        raise ValueError(f"symmetric must be a bool, got {symmetric!r}")
    return n, bool(symmetric)


def _attr(values: Sequence[float], n: int, what: str) -> str:
    values = np.asarray(values, dtype=np.float64).ravel()
    if values.shape != (n,):
        raise ValueError(f"{what} must have {n} numbers, got {values.size}")
    return '"' + " ".join(f"{v:.9g}" for v in values) + '"'
