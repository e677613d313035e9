"""``jaxvs serve`` (the robot bridge, :mod:`jaxvs.bridge`) and ``jaxvs keys`` (CURVE keypairs)."""

from __future__ import annotations

import json
import os
import sys

from jaxvs.cache import enable_compilation_cache
from jaxvs.interfaces.parts import add_part_arguments, part_from_args


def add_commands(sub) -> None:
    """Register ``serve`` and ``keys`` on an argparse subparsers object."""
    s = sub.add_parser(
        "serve",
        help="the servo server a robot talks to over ZeroMQ (see PROTOCOL.md)",
        description="Serve camera velocities for keypoint (or image) frames over ZeroMQ. "
        "Loopback by default; any other address needs CURVE keys from `jaxvs keys`.",
    )
    _add_servo_arguments(s)
    _add_image_arguments(s)
    _add_process_arguments(s)
    s.set_defaults(func=cmd_serve)

    k = sub.add_parser(
        "keys",
        help="generate ZeroMQ CURVE keypairs for the server and its clients",
        description="Writes NAME.key (public, give it to the other side) and NAME.key_secret "
        "(keep it) for each name.",
    )
    k.add_argument("--dir", default="keys", help="output folder")
    k.add_argument("names", nargs="*", default=["server", "client"], help="keypair names")
    k.set_defaults(func=cmd_keys)


def _add_servo_arguments(s) -> None:
    """``serve``'s endpoint, part, method, camera and desired pose."""
    s.add_argument("--bind", default="tcp://127.0.0.1:5555", help="ZeroMQ endpoint")
    s.add_argument(
        "--object",
        default="gear",
        help="built-in part (jaxvs.objects.names()), the path of your part's CAD file (STL/OBJ/"
        "PLY; the part is named by its stem) or, with --mesh, your part's name",
    )
    s.add_argument(
        "--mesh", default=None, help="your part's CAD file (STL/OBJ/PLY; jaxvs.objects.load)"
    )
    add_part_arguments(s)  # --units, --keypoints, --symmetric: as in train-keypoints
    s.add_argument("--method", choices=["ekf", "pbvs", "ibvs"], default="ekf")
    s.add_argument(
        "--desired-pose",
        default=None,
        help="JSON file with T_cdo (4x4 list, or {'T_cdo': ...}); default: 15 cm above, looking down",
    )
    s.add_argument("--gain", type=float, default=1.0, help="control gain lambda, 1/s")
    s.add_argument(
        "--intrinsics",
        type=float,
        nargs=4,
        metavar=("FX", "FY", "CX", "CY"),
        default=(615.0, 615.0, 320.0, 240.0),
    )
    s.add_argument("--size", type=int, nargs=2, metavar=("WIDTH", "HEIGHT"), default=(640, 480))
    s.add_argument("--max-age", type=float, default=0.25, help="s; <= 0 disables the age check")
    s.add_argument("--curve-secret", default=None, help="server secret certificate (jaxvs keys)")
    s.add_argument("--curve-clients", default=None, help="folder of authorised client .key files")


def _add_image_arguments(s) -> None:
    """``serve``'s image frames: the detector's weights and the edge refinement."""
    s.add_argument("--keypoint-weights", default=None, help="keypoint_net weights for image frames")
    s.add_argument(
        "--refine",
        choices=("none", "edges"),  # jaxvs.bridge.REFINES (not imported here: the CLI starts fast)
        default="none",
        help="image frames: use the network's keypoints (none) or refine the pose on the image's "
        "edges first (edges: jaxvs.edges, from the servo's prediction and PnP; needs image "
        "frames, and images of --size taken with --intrinsics; see PROTOCOL.md)",
    )
    s.add_argument(
        "--refine-paths",
        choices=("three", "one", "tracking", "wide"),  # jaxvs.edges.PATHS
        default="three",
        help="--refine edges: refine each start along three paths (jaxvs.edges.RefineConfig's "
        "defaults), one (jaxvs.edges.SINGLE_PATH: faster from a start a few pixels off, "
        "converges less often) or three with the finest level's accepted where it hardly moves "
        "its start (jaxvs.edges.TRACKING: faster from a tracking prior, converges slightly less "
        "often) or four, the fourth from a coarser level (jaxvs.edges.WIDE: a wider basin, for "
        "one more path's time); BENCHMARKS.md, 'Edge refinement', has their times",
    )


def _add_process_arguments(s) -> None:
    """``serve``'s logging, CPU core and JAX dispatch."""
    s.add_argument(
        "--verbose",
        action="store_true",
        help="log a line per request and per change of a frame's status (default: warnings "
        "and errors only)",
    )
    s.add_argument("--quiet", action="store_true", help="warnings and errors only (the default)")
    s.add_argument(
        "--cpu",
        type=int,
        default=None,
        metavar="CORE",
        help="pin the server (all its threads) to this CPU core; on the CPU backend XLA then "
        "runs each step without cross-core hand-offs (see BENCHMARKS.md, Bridge)",
    )
    s.add_argument(
        "--dispatch",
        choices=("sync", "async"),
        default="sync",
        help="JAX's CPU dispatch: inline on the serving thread (default; "
        "jaxvs.xla_options.sync_dispatch) or JAX's asynchronous worker thread",
    )


def _read_pose(path: str):
    with open(path) as f:
        data = json.load(f)
    if isinstance(data, dict):
        if "T_cdo" not in data:
            raise ValueError(f"{path}: expected a 4x4 list or an object with 'T_cdo'")
        data = data["T_cdo"]
    return data


def _refine_cfg(paths: str):
    """``--refine-paths``: None (the defaults, three paths) or the preset
    :data:`jaxvs.edges.PATHS` names."""
    if paths == "three":
        return None
    from jaxvs.estimation import edges

    return edges.PATHS[paths]


def configure_logging(verbose: bool) -> None:
    """``jaxvs serve``'s logging: warnings and errors only (jax's own INFO lines, such as the
    backends it could not start, stay out), and with ``verbose`` the bridge's INFO line per
    request (:class:`jaxvs.bridge.Server`)."""
    import logging

    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("jaxvs.bridge").setLevel(logging.INFO if verbose else logging.NOTSET)


class _Refused(Exception):
    """A ``serve`` invocation refused before it starts: one ``error:`` line, status 2."""


def _curve(args):
    """The :class:`jaxvs.bridge.Curve` of ``--curve-secret``/``--curve-clients`` (None without),
    refused where both are missing on a non-loopback ``--bind``."""
    from jaxvs.interfaces import bridge

    if (args.curve_secret is None) != (args.curve_clients is None):
        raise _Refused("--curve-secret and --curve-clients go together")
    curve = None
    if args.curve_secret is not None:
        curve = bridge.Curve(server_secret=args.curve_secret, clients=args.curve_clients)
    if curve is None and not bridge.is_local_endpoint(args.bind):
        raise _Refused(
            f"--bind {args.bind} is not a loopback address: serving the network needs "
            "CURVE authentication; run `jaxvs keys --dir keys server robot`, then pass "
            "--curve-secret keys/server.key_secret --curve-clients DIR (holding robot.key)"
        )
    return curve


def _set_up_process(args) -> None:
    """``--cpu`` (before JAX starts its thread pool) and ``--dispatch`` (before JAX's first
    computation)."""
    if args.cpu is not None:
        cores = sorted(os.sched_getaffinity(0))
        if args.cpu not in cores:
            raise _Refused(f"--cpu {args.cpu} is not one of this process's cores {cores}")
        os.sched_setaffinity(0, {args.cpu})
    from jaxvs import xla_options

    try:
        xla_options.sync_dispatch(args.dispatch == "sync")
    except RuntimeError as err:  # serve called in a process that has computed already
        print(f"warning: --dispatch {args.dispatch} not applied: {err}", file=sys.stderr)


def _part_file(args) -> None:
    """``--object PATH``: the same as ``--object STEM --mesh PATH`` (``args`` rewritten)."""
    from jaxvs.sensing import objects

    if not objects.is_path(args.object):
        return
    if args.mesh is not None:
        raise _Refused(
            f"--object {args.object} is a file and --mesh {args.mesh} another: give "
            "the part's file once, as --object PATH or as --object NAME --mesh PATH"
        )
    try:
        name, _ = objects.part_source(args.object)  # a missing file, a directory, a clash
    except (OSError, ValueError) as err:
        raise _Refused(f"--object: {err}") from None
    args.mesh, args.object = args.object, name


def _config(args):
    """The :class:`jaxvs.bridge.ServoConfig` of the command line, checked as a ``configure``
    request is (:func:`jaxvs.bridge.parse_configure`)."""
    from jaxvs.interfaces import bridge

    fx, fy, cx, cy = args.intrinsics
    fields = {
        "object": args.object,
        "method": args.method,
        "gain": args.gain,
        "K": [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
        "width": args.size[0],
        "height": args.size[1],
        "max_age": args.max_age if args.max_age > 0 else None,
    }
    try:
        if args.desired_pose is not None:
            fields["T_cdo"] = _read_pose(args.desired_pose)
        base = bridge.ServoConfig()
        part = part_from_args(args)
        if part is not None:
            part = part.resolved()  # an absolute path: the server may change directory
            part.load(args.object)  # a clear error now, not at compile time
            base = bridge.ServoConfig(object=args.object, mesh=part)
        return bridge.parse_configure({"type": "configure", **fields}, base)
    except (OSError, ValueError) as err:  # ProtocolError is a ValueError naming the field
        raise _Refused(str(err)) from None


def cmd_serve(args) -> int:
    """``jaxvs serve``: compile, bind, answer requests until interrupted (status 2: refused)."""
    from jaxvs.interfaces import bridge

    configure_logging(args.verbose and not args.quiet)
    try:
        curve = _curve(args)
        _set_up_process(args)
        _part_file(args)
        cfg = _config(args)
    except _Refused as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    enable_compilation_cache()
    print(f"jaxvs serve: compiling {cfg.method} for {cfg.object!r} ...", flush=True)
    try:
        server = bridge.Server(
            cfg,
            bind=args.bind,
            curve=curve,
            keypoint_weights=args.keypoint_weights,
            refine=args.refine,
            refine_cfg=_refine_cfg(args.refine_paths),
        )
        endpoint = server.start()
    except Exception as err:  # zmq.ZMQError (address in use), bad keys
        print(f"error: {err}", file=sys.stderr)
        return 2
    auth = "CURVE" if curve is not None else "loopback only, no authentication"
    images = "yes" if callable(server.servo.image_detector) else server.servo.image_detector
    if server.refine != "none":
        images += f", refined on the {server.refine}"
    print(f"jaxvs serve: listening on {endpoint} ({auth}); image frames: {images}", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0


def cmd_keys(args) -> int:
    """``jaxvs keys``: a CURVE keypair per name."""
    from jaxvs.interfaces import bridge

    for name in args.names:
        public, secret = bridge.generate_keys(args.dir, name)
        print(f"{name}: public {public}, secret {secret}")
    print(
        f"server side: --curve-secret {os.path.join(args.dir, 'server.key_secret')} "
        "--curve-clients <folder with the clients' .key files>"
    )
    return 0
