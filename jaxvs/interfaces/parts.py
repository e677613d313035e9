"""The command line's part options, shared by every ``jaxvs`` command that takes a part
(``evaluate``, ``serve``, ``train-keypoints``): ``--units``, ``--keypoints``, ``--symmetric``
for a part given as a CAD file, read back as :class:`jaxvs.objects.UserPart`'s options."""

from __future__ import annotations

__all__ = [
    "add_part_arguments",
    "part_options",
    "part_from_args",
    "check_user_part_name",
    "part_flags",
]

# jaxvs.objects.UserPart's options -> (argparse dest, flag) of add_part_arguments
_PART_FLAGS = {
    "units": ("units", "--units"),
    "n_keypoints": ("keypoints", "--keypoints"),
    "symmetric": ("symmetric", "--symmetric"),
}


def add_part_arguments(parser) -> None:
    """``--units``, ``--keypoints`` and ``--symmetric``: how a part given as a CAD file (a path
    as the part, or ``--mesh PATH``) is loaded (:func:`jaxvs.objects.load`); read back by
    :func:`part_options` and :func:`part_from_args`."""
    parser.add_argument(
        "--units",
        choices=("auto", "m", "mm"),
        default=None,
        help="your part's CAD file: its length unit (default auto: more than 1 unit across is mm)",
    )
    parser.add_argument(
        "--keypoints",
        type=int,
        default=None,
        metavar="N",
        help="your part's CAD file: N surface keypoints by FPS, plus the centre (default 8)",
    )
    parser.add_argument(
        "--symmetric",
        action="store_true",
        help="your part's CAD file: the part has a pose-ambiguous symmetry (scored by ADD-S)",
    )


def part_options(args) -> dict:
    """The options of :func:`add_part_arguments` given on the command line, as
    :class:`jaxvs.objects.UserPart`'s keywords (``units``, ``n_keypoints``, ``symmetric``).

    Raises:
      ValueError: ``--keypoints`` below 1.
    """
    values = {k: getattr(args, dest) for k, (dest, _) in _PART_FLAGS.items()}
    given = {k: v for k, v in values.items() if v is not None and v is not False}
    if given.get("n_keypoints", 1) < 1:
        raise ValueError(f"--keypoints must be >= 1, got {args.keypoints}")
    return given


def part_flags(given: dict) -> str:
    """``"--units applies"``, ``"--keypoints and --symmetric apply"``."""
    flags = " and ".join(_PART_FLAGS[k][1] for k in given)
    return f"{flags} {'applies' if len(given) == 1 else 'apply'}"


def part_from_args(args):
    """The :class:`jaxvs.objects.UserPart` of ``--mesh`` with the options of
    :func:`add_part_arguments`, or None without ``--mesh``.

    Raises:
      ValueError: an option given without ``--mesh`` (a built-in part's keypoints are fixed), or
        ``--keypoints`` below 1.
    """
    values = {k: getattr(args, dest) for k, (dest, _) in _PART_FLAGS.items()}
    given = {k: v for k, v in values.items() if v is not None and v is not False}
    if getattr(args, "mesh", None) is None:
        if given:
            raise ValueError(
                f"{part_flags(given)} only to your own part: give its CAD file with --mesh PATH "
                "or as --object PATH (a built-in part's units and keypoints are fixed)"
            )
        return None
    given = part_options(args)
    from jaxvs.sensing import objects

    check_user_part_name(args.object, args.mesh)
    return objects.UserPart(args.mesh, **given)


def check_user_part_name(name: str, mesh) -> None:
    """A user's part (``--mesh PATH``) may not take a built-in part's name: it would read, or
    overwrite, that part's shipped weights.

    Raises:
      ValueError: ``name`` is a built-in part and ``mesh`` is given, naming ``--object``.
    """
    from jaxvs.sensing import objects

    if mesh is not None and name in objects.names():
        raise ValueError(
            f"--object {name} is a built-in part; name your part otherwise "
            f"(e.g. --object my_{name} --mesh {mesh})"
        )
