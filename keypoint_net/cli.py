"""``jaxvs render-keypoints``, ``jaxvs train-keypoints`` and ``jaxvs eval-keypoints``.

Registered by ``jaxvs.cli`` through :func:`add_commands`.
"""

from __future__ import annotations

import json

__all__ = ["add_commands"]


def _objects():
    from jaxvs import objects

    return objects.names()


def _check_part(args, parser_name: str) -> None:
    """A built-in part, or a user's part with --mesh (``args.part``: its
    :class:`jaxvs.objects.UserPart`, with --units/--keypoints/--symmetric); a user's weights
    default to ./NAME.npz."""
    builtin = args.object in _objects()
    mesh = getattr(args, "mesh", None)
    if hasattr(args, "units"):
        from jaxvs.cli import part_from_args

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

    _check_part(args, "train")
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
    from keypoint_net import pipeline, weights

    _check_part(args, "eval")
    res = pipeline.eval_object(args.object, args.weights, args.count, args.seed, args.workers)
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
    from jaxvs.cli import add_part_arguments

    names = _objects()
    part = f"a built-in part ({', '.join(names)}) or, with --mesh, your part's name"
    mesh = "your part's CAD file (STL, OBJ or PLY; see jaxvs.objects.load)"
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

    p = sub.add_parser(
        "eval-keypoints",
        help="evaluate keypoint weights on held-out renders (a user's part: the mesh file and "
        "--units/--keypoints/--symmetric recorded in the weights)",
    )
    p.add_argument("--object", required=True, help=part)
    p.add_argument("--weights", default=None, help="weights file (default: shipped; ./NAME.npz)")
    p.add_argument("--count", type=int, default=100, help="renders per condition")
    p.add_argument("--seed", type=int, default=None, help="default: data seed + 20000")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--update-manifest", action="store_true")
    p.set_defaults(func=cmd_eval)
