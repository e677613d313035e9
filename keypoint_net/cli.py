"""``jaxvs render-keypoints``, ``jaxvs train-keypoints`` and ``jaxvs eval-keypoints``.

Registered on ``jaxvs``'s command line by :func:`add_commands`, through the plugin
(:mod:`keypoint_net.plugin`).
"""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

__all__ = ["add_commands", "train_command"]


def _objects():
    from jaxvs import objects

    return objects.names()


def _fail(message: str):
    """One ``error:`` line on stderr and exit status 2 (as the other jaxvs commands)."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def train_command(name: str, part=None, weights=None) -> str:
    """The ``jaxvs train-keypoints`` command that writes the weights of part ``name``: the
    built-in part (``part`` None; the shipped file) or the user's part ``part`` (a
    :class:`jaxvs.objects.UserPart`: its file and load options; a string: the file; anything
    else, e.g. an :class:`jaxvs.objects.ObjectModel`: a placeholder for the file; the weights
    ``./NAME.npz``), with ``--weights`` where ``weights`` is another file than that default."""
    from jaxvs import objects

    cmd = ["jaxvs", "train-keypoints", "--object"]
    if part is None:
        cmd.append(name)
        default = name
    elif isinstance(part, objects.UserPart):
        cmd += [part.path] if Path(part.path).stem == name else [name, "--mesh", part.path]
        if part.units != "auto":
            cmd += ["--units", part.units]
        if part.n_keypoints != 8:
            cmd += ["--keypoints", str(part.n_keypoints)]
        if part.symmetric:
            cmd.append("--symmetric")
        default = f"{name}.npz"
    else:  # the file's path, or a part without one
        cmd += [name, "--mesh", part if isinstance(part, str) else "YOUR_CAD_FILE"]
        default = f"{name}.npz"
    if weights is not None and str(weights) != default:
        cmd += ["--weights", str(weights)]
    return shlex.join(cmd)


def _looked_for(spec) -> Path:
    """The weights file :func:`keypoint_net.weights.resolve` looks for: ``spec`` if it is a
    path (ends in ``.npz`` or holds a ``/``), else the shipped ``NAME.npz``; absolute."""
    from keypoint_net import weights

    s = str(spec)
    path = Path(s) if s.endswith(".npz") or "/" in s else weights.WEIGHTS_DIR / f"{s.lower()}.npz"
    return path.resolve()


def _weights_file(args, part=None) -> None:
    """Exit with one ``error:`` line (status 2) unless the weights the command reads exist:
    ``args.weights``, or the part's (shipped for a built-in part)."""
    from keypoint_net import weights

    spec = args.object if args.weights is None else args.weights
    try:
        weights.resolve(spec)
    except weights.WeightsNotFoundError:
        hint = ""
        if part is None and args.object not in _objects():
            part = "YOUR_CAD_FILE"  # a user's part named without its file
        if part is not None:
            hint = " (with the --units, --keypoints and --symmetric your part needs)"
        _fail(
            f"no keypoint weights for part {args.object!r}: {_looked_for(spec)} not found; make "
            f"them with `{train_command(args.object, part, args.weights)}`{hint}, or pass "
            "--weights FILE"
        )


def _same_part(args, part) -> None:
    """Exit with one ``error:`` line unless the weights were trained on the part in ``part``'s
    file (loaded with the options the weights record)."""
    from jaxvs import objects
    from keypoint_net import data, weights

    w = weights.load(args.object if args.weights is None else args.weights)
    recorded = data.mesh_of(w.info)
    if recorded is None:
        _fail(
            f"the weights {args.weights or args.object} are of the built-in part "
            f"{w.info.get('object')!r}, not of {part.path}"
        )
    try:
        obj = objects.UserPart(part.path, **recorded.options()).load(args.object)
        weights.check_keypoints(w, obj.keypoints, f"part {args.object!r} ({part.path})")
    except (ValueError, OSError) as err:
        _fail(str(err))


def _object_path(args) -> None:
    """``--object PATH`` (a CAD file, :func:`jaxvs.objects.is_path`) is ``--object STEM --mesh
    PATH``: the part named by the file's stem."""
    from jaxvs import objects

    if not objects.is_path(args.object):
        return
    if getattr(args, "mesh", None) is not None:
        _fail(
            f"--object {args.object} is a file and --mesh {args.mesh} another: give the part's "
            "file once, as --object PATH or as --object NAME --mesh PATH"
        )
    try:
        name, _ = objects.part_source(args.object)  # a missing file, a directory, a stem clash
    except (ValueError, OSError) as err:
        _fail(f"--object: {err}")
    args.mesh, args.object = args.object, name


def _check_part(args, parser_name: str) -> None:
    """A built-in part, or a user's part with --mesh PATH or as --object PATH (``args.part``: its
    :class:`jaxvs.objects.UserPart`, with --units/--keypoints/--symmetric); a user's weights
    default to ./NAME.npz."""
    _object_path(args)
    builtin = args.object in _objects()
    mesh = getattr(args, "mesh", None)
    from jaxvs.parts import check_user_part_name

    try:
        check_user_part_name(args.object, mesh)
    except ValueError as err:
        _fail(str(err))
    if hasattr(args, "units"):
        from jaxvs.parts import part_from_args

        try:
            args.part = part_from_args(args)
        except ValueError as err:
            raise SystemExit(f"error: {err}") from None
    if not builtin and mesh is None and parser_name != "eval":
        raise SystemExit(
            f"error: --object {args.object!r} is not a built-in part {list(_objects())}; "
            "give its CAD file with --mesh PATH"
        )
    if not builtin and getattr(args, "weights", None) is None:
        args.weights = f"{args.object}.npz"


def cmd_render(args) -> int:
    from keypoint_net import data, render

    _check_part(args, "render")
    try:
        cfg = render.RenderConfig(height=args.height, width=args.width)
    except ValueError as err:  # names the field: --height or --width
        raise SystemExit(f"error: {err}") from None
    occ = {"mix": None, "on": True, "off": False}[args.occlude]
    data.generate(args.out, args.object, args.count, args.seed, cfg, shard_size=args.shard_size,
                  workers=args.workers, occlude=occ, mesh=args.part)  # fmt: skip
    print(f"dataset of {args.count} renders of {args.object} in {args.out}")
    return 0


def cmd_train(args) -> int:
    from keypoint_net import pipeline, train
    from keypoint_net import weights as _weights

    _check_part(args, "train")
    if args.init_from is not None:
        try:
            _weights.resolve(args.init_from)
        except _weights.WeightsNotFoundError:
            s = str(args.init_from)
            shipped = not (s.endswith(".npz") or "/" in s)
            make = train_command(s) if shipped else train_command(args.object, args.part, s)
            _fail(f"--init-from: no keypoint weights at {_looked_for(s)}; make them with `{make}`")
    crop = tuple(args.crop) if args.crop else None
    if args.seconds is not None and args.seconds <= 0:
        raise SystemExit(f"error: --seconds must be > 0, got {args.seconds}")
    if args.steps is None:  # 2000 by default; a cap far away when training on the clock
        steps = 2000 if args.seconds is None else 10**7
    else:
        steps = args.steps
    try:
        tc = train.TrainConfig(steps=steps, batch_size=args.batch, lr=args.lr, seed=args.seed,
                               crop=crop, seconds=args.seconds)  # fmt: skip
    except ValueError as err:  # names the field (batch_size: --batch)
        raise SystemExit(f"error: {err}") from None
    path = pipeline.train_object(
        args.object, steps=steps, count=args.count, seed=args.seed, data_dir=args.data,
        out=args.out, weights_path=args.weights, train_cfg=tc, workers=args.workers,
        mesh=args.part, calib_count=args.calib_count,
        model_cfg=pipeline.ModelConfig(dtype=args.dtype), init_from=args.init_from,
    )  # fmt: skip
    print(f"weights written to {path}")
    return 0


def cmd_eval(args) -> int:
    from jaxvs import objects
    from keypoint_net import pipeline, weights

    _check_part(args, "eval")
    part = None if args.mesh is None else objects.UserPart(args.mesh)
    _weights_file(args, part)
    if part is not None:
        _same_part(args, part)
    try:
        res = pipeline.eval_object(args.object, args.weights, args.count, args.seed, args.workers)
    except FileNotFoundError as err:  # the mesh file the weights record is gone
        _fail(str(err))
    print(json.dumps(res, indent=1))
    for cond in ("normal", "occluded"):
        r = res[cond]
        print(
            f"{args.object:10s} {cond:9s} ADD-0.1d {100 * r['add_01d']:5.1f} %  "
            f"2D-proj<5px {100 * r['proj2d_5px']:5.1f} %  kp err {r['kp_err_px']:6.2f} px  "
            f"coverage95 {100 * r['coverage95']:5.1f} %  detected {100 * r['detect_rate']:5.1f} %"
        )
        iso = r["isotropic"]
        print(" " * 21 + f"one covariance per image: ADD-0.1d {100 * iso['add_01d']:5.1f} %  "
              f"2D-proj<5px {100 * iso['proj2d_5px']:5.1f} %  median ADD "
              f"{iso['add_median_mm']:.1f} mm (voting's: {r['add_median_mm']:.1f} mm)")  # fmt: skip
        bins = r["add_01d_by_distance"]
        e, a = bins["edges_m"], bins["add_01d"]
        print(" " * 21 + "ADD-0.1d by depth: " + ", ".join(
            f"{e[i]:.2f}-{e[i + 1]:.2f} m {'-' if x is None else f'{100 * x:.1f} %'} ({n})"
            for i, (x, n) in enumerate(zip(a, bins["count"], strict=True))
        ))  # fmt: skip
    if args.update_manifest:
        w = weights.load(args.object if args.weights is None else args.weights)
        entry = {
            "file": f"{args.object}.npz",
            **{k: w.info.get(k) for k in ("data_seed", "steps", "n_train", "batch_size")},
            "device": w.info.get("device", "unknown"),
            "cov_scale": w.cov_scale,
            "metrics": res,
            "command": f"jaxvs eval-keypoints --object {args.object} --count {args.count}",
        }
        print("manifest:", weights.update_manifest(args.object, entry))
    return 0


def add_commands(sub) -> None:
    """Register the keypoint commands on an argparse subparsers object."""
    names = _objects()
    part = (
        f"a built-in part ({', '.join(names)}), the path of your part's CAD file (STL, OBJ or "
        "PLY: the part is named by its stem), or with --mesh your part's name"
    )
    mesh = "your part's CAD file (STL, OBJ or PLY; see jaxvs.objects.load)"
    _add_render(sub, part, mesh)
    _add_train(sub, part, mesh)
    _add_eval(sub, part, mesh)


def _add_render(sub, part: str, mesh: str) -> None:
    """``jaxvs render-keypoints`` (``part``, ``mesh``: the help of --object and --mesh)."""
    from jaxvs.parts import add_part_arguments

    p = sub.add_parser("render-keypoints", help="render a synthetic keypoint dataset")
    p.add_argument("--object", required=True, help=part)
    p.add_argument("--mesh", default=None, help=mesh)
    add_part_arguments(p)
    p.add_argument("--out", required=True, help="dataset folder (resumes if present)")
    p.add_argument("--count", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--shard-size", type=int, default=64)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--occlude", choices=("mix", "on", "off"), default="mix")
    p.set_defaults(func=cmd_render)


def _add_train(sub, part: str, mesh: str) -> None:
    """``jaxvs train-keypoints`` (``part``, ``mesh``: the help of --object and --mesh)."""
    from jaxvs.parts import add_part_arguments

    p = sub.add_parser("train-keypoints", help="train the keypoint network for one part")
    p.add_argument("--object", required=True, help=part)
    p.add_argument("--mesh", default=None, help=mesh)
    add_part_arguments(p)
    p.add_argument("--steps", type=int, default=None, help="optimiser steps (default 2000)")
    p.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="train for this wall-clock time, the learning-rate decay on the clock (--steps is "
        "then only a cap; default none)",
    )
    p.add_argument("--data", default=None, help="dataset folder (default: render into cache)")
    p.add_argument("--count", type=int, default=2000, help="renders when --data is not given")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="checkpoint and loss-log folder (resumes)")
    p.add_argument(
        "--weights", default=None, help="weights file to write (default: shipped; ./NAME.npz)"
    )
    p.add_argument("--workers", type=int, default=None)
    p.add_argument(
        "--crop",
        type=int,
        nargs=2,
        default=None,
        metavar=("H", "W"),
        help="train on random H x W crops around the part (multiples of 16)",
    )
    p.add_argument(
        "--calib-count",
        type=int,
        default=100,
        help="held-out renders for the covariance calibration",
    )
    p.add_argument(
        "--dtype",
        default="float32",
        choices=("float32", "bfloat16"),
        help="training compute dtype (bfloat16 on a GPU); weights are float32",
    )
    p.add_argument(
        "--init-from",
        default=None,
        metavar="WEIGHTS",
        help="train further from this weights file (or a built-in part's name: its shipped "
        "weights) instead of a random initialisation: its architecture, a fresh optimiser "
        "and schedule",
    )
    p.set_defaults(func=cmd_train)


def _add_eval(sub, part: str, mesh: str) -> None:
    """``jaxvs eval-keypoints`` (``part``, ``mesh``: the help of --object and --mesh)."""
    p = sub.add_parser(
        "eval-keypoints",
        help="evaluate keypoint weights on held-out renders (a user's part: the mesh file and "
        "--units/--keypoints/--symmetric recorded in the weights)",
    )
    p.add_argument("--object", required=True, help=part)
    p.add_argument(
        "--mesh",
        default=None,
        help=mesh + "; the weights record its load options (and are checked against it)",
    )
    p.add_argument("--weights", default=None, help="weights file (default: shipped; ./NAME.npz)")
    p.add_argument("--count", type=int, default=100, help="renders per condition")
    p.add_argument("--seed", type=int, default=None, help="default: data seed + 20000")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--update-manifest", action="store_true")
    p.set_defaults(func=cmd_eval)
