"""A part wherever one is asked for (``jaxvs evaluate --objects``, ``--object``,
:func:`jaxvs.evaluation.evaluate`): a built-in name or the path of a user's CAD file, told apart
by :func:`is_path`, resolved by :func:`part` and :func:`parts`, or only located by
:func:`part_source`."""

from __future__ import annotations

import os
from pathlib import Path

from jaxvs.sensing.objects.builtin import _NAMES, get
from jaxvs.sensing.objects.cad import _FORMATS
from jaxvs.sensing.objects.model import ObjectModel, UserPart

_SEPARATORS = tuple(sep for sep in {"/", os.sep, os.altsep} if sep)
_DEFAULT_OPTIONS = {"units": "auto", "n_keypoints": 8, "symmetric": False}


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
