"""The ``jaxvs`` command line: simulate (``demo``, ``evaluate``), drive a robot (``serve``,
``keys``) and make the keypoint network (``render-keypoints``, ``train-keypoints``,
``eval-keypoints``). ``jaxvs COMMAND --help`` for each."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time

from jaxvs.interfaces.parts import (  # noqa: F401  (the command line's part options)
    add_part_arguments,
    check_user_part_name,
    enable_compilation_cache,
    part_flags,
    part_from_args,
    part_options,
)


def demo_keypoints():
    """Nine keypoints (N, 3), m, of an asymmetric 6 x 4 x 3 cm L-shaped part (8 corners-ish + centre).

    The part ``jaxvs demo`` servoes on, also used by benchmarks and tests:
    keypoints only, with no mesh, so not one of the :mod:`jaxvs.objects` parts (the servo needs
    only 2D-3D correspondences).
    """
    import numpy as np

    return np.array(
        [
            [-0.030, -0.020, 0.000],
            [0.030, -0.020, 0.000],
            [0.030, 0.020, 0.000],
            [-0.030, 0.020, 0.000],
            [-0.030, -0.020, 0.030],
            [-0.010, -0.020, 0.030],
            [-0.010, 0.020, 0.015],
            [0.020, 0.010, 0.010],
            [0.000, 0.000, 0.010],
        ]
    )


def _gain_error(gain: float) -> str | None:
    """Why ``--gain`` is refused (it must be a finite number > 0, 1/s), or None."""
    if not (math.isfinite(gain) and gain > 0):
        return f"--gain must be a finite number > 0 (1/s), got {gain}"
    return None


def cmd_demo(args) -> int:
    if args.steps < 1:
        print(f"error: --steps must be >= 1, got {args.steps}", file=sys.stderr)
        return 2
    if (why := _gain_error(args.gain)) is not None:
        print(f"error: {why}", file=sys.stderr)
        return 2
    enable_compilation_cache()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxvs.episodes import servo, trials, worlds
    from jaxvs.evaluation import metrics
    from jaxvs.sensing import camera, detector

    X_o = jnp.asarray(demo_keypoints(), jnp.float32)
    K = camera.intrinsics(615.0, 615.0, 320.0, 240.0)  # RealSense D435 colour, 640x480
    try:
        noise = detector.SyntheticNoise(
            sigma_px=args.noise_px, p_outlier=args.outlier_rate, p_dropout=args.dropout_rate
        )
    except ValueError as err:  # the message names the field: name the flag
        flags = {
            "sigma_px": "--noise-px",
            "p_outlier": "--outlier-rate",
            "p_dropout": "--dropout-rate",
        }
        msg = str(err)
        field = msg.split(" ", 1)[0]
        print(f"error: {flags.get(field, field)}{msg[len(field) :]}", file=sys.stderr)
        return 2
    cfg = servo.EpisodeConfig(steps=args.steps)
    key_trial, key_run = jax.random.split(jax.random.PRNGKey(args.seed))
    trial = trials.sample(key_trial, X_o, K)
    world = worlds.free_camera()
    from jaxvs import evaluation

    family, options = evaluation.METHODS[args.method]  # the preset jaxvs evaluate runs
    controller = servo.make_controller(family, X_o, K, cfg.dt, gain=args.gain, **options)

    def detect(k, T_co):
        return detector.synthetic(k, T_co, X_o, K, noise)

    run = jax.jit(lambda k, tr: servo.episode(k, tr, world, detect, controller, cfg))
    print(
        f"jaxvs demo: {args.method} on a free-flying camera, {args.steps} steps at 30 Hz, seed {args.seed}"
    )
    t0 = time.perf_counter()
    ep = jax.block_until_ready(run(key_run, trial))
    elapsed = time.perf_counter() - t0
    te0 = float(metrics.translation_error(trial.T_co, trial.T_cdo))
    re0 = float(np.rad2deg(metrics.rotation_error(trial.T_co, trial.T_cdo)))
    sc = servo.score(ep, trial, X_o, diameter=0.08, cfg=cfg)
    print(f"initial error:  translation {te0 * 1000:7.1f} mm   rotation {re0:6.1f} deg")
    print(
        f"final error:    translation {float(sc['te']) * 1000:7.2f} mm   rotation "
        f"{float(np.rad2deg(sc['re'])):6.2f} deg"
    )
    print(
        f"converged: {bool(sc['converged'])} after {int(sc['steps'])} steps   "
        f"path-length ratio {float(sc['lr']):.3f}   success: {bool(sc['success'])}"
    )
    print(f"(compile + run {elapsed:.1f} s)")
    if args.plot:
        _plot_episode(ep, trial, cfg, args.plot)
        print(f"plot written to {args.plot}")
    return 0


def _plot_episode(ep, trial, cfg, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from jaxvs.evaluation import metrics

    n = int(ep.steps_run)
    tt = np.arange(n) * cfg.dt
    te = np.asarray(metrics.translation_error(ep.T_co[:n], trial.T_cdo)) * 1000
    re = np.rad2deg(np.asarray(metrics.rotation_error(ep.T_co[:n], trial.T_cdo)))
    v = np.asarray(ep.v[:n])
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    ax[0].plot(tt, te, label="translation (mm)")
    ax[0].plot(tt, re, label="rotation (deg)")
    ax[0].set_xlabel("time (s)")
    ax[0].set_title("pose error")
    ax[0].legend()
    for i, name in enumerate(["vx", "vy", "vz", "wx", "wy", "wz"]):
        ax[1].plot(tt, v[:, i], label=name)
    ax[1].set_xlabel("time (s)")
    ax[1].set_title("camera velocity (m/s, rad/s)")
    ax[1].legend(ncol=2, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _names(text: str, flag: str, what: str, choices) -> list[str]:
    """A comma-separated list of known, distinct names (ValueError naming ``flag`` otherwise)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ValueError(f"{flag}: name at least one {what}; choose from {list(choices)}")
    for n in names:
        if n not in choices:
            raise ValueError(f"{flag}: unknown {what} {n!r}; choose from {list(choices)}")
    if len(set(names)) != len(names):
        raise ValueError(f"{flag}: {what}s given twice in {names}")
    return names


def _parts(text: str, options: dict) -> list:
    """``--objects``: comma-separated built-in names and CAD file paths, mixed; the paths as
    :class:`jaxvs.objects.UserPart` s with ``options`` (:func:`part_options`), the names as given
    (:func:`jaxvs.objects.is_path` tells them apart).

    Raises:
      ValueError: options without a path among the parts.
    """
    from jaxvs.sensing import objects

    specs = [s.strip() for s in text.split(",") if s.strip()]
    paths = [objects.is_path(s) for s in specs]
    if options and not any(paths):
        raise ValueError(
            f"{part_flags(options)} only to your own parts: give their CAD files' paths in "
            "--objects (a built-in part's units and keypoints are fixed)"
        )
    return [
        objects.UserPart(os.path.expanduser(s), **options) if is_path else s
        for s, is_path in zip(specs, paths, strict=True)
    ]


def cmd_evaluate(args) -> int:
    enable_compilation_cache()
    import json

    import jax
    from tqdm import tqdm

    from jaxvs import evaluation
    from jaxvs.episodes import servo
    from jaxvs.evaluation import plots
    from jaxvs.sensing import objects as objlib

    try:
        parts = _parts(args.objects, part_options(args))
        models = evaluation.resolve_parts(parts, what="--objects")  # loaded once, here
        objects_ = [m.name for m in models]
        if any(m.symmetric for m in models):
            raise ValueError(
                "--symmetric: jaxvs evaluate scores success by ADD, which a symmetric part's "
                "equivalent poses fail, not by ADD-S; score a symmetric part's keypoints by "
                "ADD-S with jaxvs eval-keypoints"
            )
        methods = _names(args.methods, "--methods", "method", evaluation.METHODS)
        conditions = _names(args.conditions, "--conditions", "condition", ("normal", "adverse"))
    except (ValueError, OSError) as err:  # OSError: a path that is no file
        print(f"error: {err}", file=sys.stderr)
        return 2
    for flag, value in (
        ("--trials", args.trials),
        ("--steps", args.steps),
        ("--chunk", args.chunk),
    ):
        if value < 1:
            print(f"error: {flag} must be >= 1, got {value}", file=sys.stderr)
            return 2
    if (why := _gain_error(args.gain)) is not None:
        print(f"error: {why}", file=sys.stderr)
        return 2
    world = args.world or evaluation.default_world()
    if args.v_tol_lin is not None and not args.v_tol_lin > 0:
        print(f"error: --v-tol-lin must be > 0 m/s, got {args.v_tol_lin}", file=sys.stderr)
        return 2
    if not (math.isfinite(args.te_max) and args.te_max > 0):
        print(
            f"error: --te-max must be a finite number > 0 (m), got {args.te_max}", file=sys.stderr
        )
        return 2
    if not 0 < args.re_max <= 180:
        print(f"error: --re-max must be in (0, 180] degrees, got {args.re_max}", file=sys.stderr)
        return 2
    cfg = servo.EpisodeConfig(steps=args.steps, desired=args.desired)
    if args.v_tol_lin is not None:
        cfg = dataclasses.replace(cfg, v_tol_lin=float(args.v_tol_lin))
    K, detectors, detector = evaluation.D435_K, None, None
    if not 0.0 <= args.persistent <= 1.0:
        print(f"error: --persistent must be in [0, 1], got {args.persistent}", file=sys.stderr)
        return 2
    if args.persistent and args.detector != "synthetic":
        print("error: --persistent applies to --detector synthetic only", file=sys.stderr)
        return 2
    if args.render_workers is not None and args.detector != "network":
        print("error: --render-workers applies to --detector network only", file=sys.stderr)
        return 2
    if args.covariance is not None and args.detector != "network":
        print("error: --covariance applies to --detector network only", file=sys.stderr)
        return 2
    if args.refine is not None and args.detector != "network":
        print("error: --refine applies to --detector network only", file=sys.stderr)
        return 2
    if args.zoom and args.detector != "network":
        print("error: --zoom applies to --detector network only", file=sys.stderr)
        return 2
    modal = [m for m in methods if m in evaluation.DETECTOR_MODES]
    if modal and args.detector != "network":
        print(
            f"error: --methods {','.join(modal)} needs --detector network (the edge tracker is "
            "initialised by the keypoint network and tracks the rendered images)",
            file=sys.stderr,
        )
        return 2
    refine = "edges" if args.refine is None else args.refine
    if args.persistent:
        detector = evaluation.SceneDetector(persistent=args.persistent)
    if args.detector == "network":
        try:
            from keypoint_net import closed_loop
            from keypoint_net.weights import WeightsNotFoundError
        except ModuleNotFoundError as err:
            print(f"error: --detector network needs keypoint_net ({err})", file=sys.stderr)
            return 2
        try:
            workers = 1 if args.render_workers is None else args.render_workers
            cov = "reported" if args.covariance is None else args.covariance
            detectors, K = closed_loop.detectors(
                parts, workers=workers, covariance=cov, refine=refine,
                with_edges=refine == "edges" or bool(modal), zoom=args.zoom,
            )  # fmt: skip
        except (WeightsNotFoundError, ValueError) as err:
            print(f"error: --detector network: {err}", file=sys.stderr)
            return 2
    total = len(objects_) * len(conditions) * args.trials * len(methods)
    print(
        f"jaxvs evaluate: {len(objects_)} objects x {len(conditions)} conditions x {args.trials} trials, "
        f"methods {methods}, world {world}, detector {args.detector}, "
        f"backend {jax.default_backend()} ({len(jax.devices())} devices)"
    )
    t0 = time.perf_counter()
    with tqdm(total=total, unit="trial", disable=args.quiet) as bar:
        summary, scores, examples, batch = evaluation.evaluate(
            jax.random.PRNGKey(args.seed),
            models,
            methods,
            conditions,
            args.trials,
            world=world,
            cfg=cfg,
            gain=args.gain,
            chunk=args.chunk,
            progress=bar.update,
            K=K,
            detectors=detectors,
            detector=detector,
            te_max=args.te_max,
            re_max_deg=args.re_max,
        )
    elapsed = time.perf_counter() - t0
    if detectors is not None:
        closed_loop.close_pools()
    summary.update(
        seed=args.seed,
        world=world,
        detector=args.detector,
        refine=refine if args.detector == "network" else None,
        zoom=bool(args.zoom),
        persistent=args.persistent,
        steps=args.steps,
        v_tol_lin=cfg.v_tol_lin,
        desired=cfg.desired,
        gain=args.gain,
        seconds=round(elapsed, 1),
    )
    user = {m.name: p.resolved().to_json() for m, p in zip(models, parts, strict=True)
            if isinstance(p, objlib.UserPart)}  # fmt: skip
    if user:  # the files and load options of the parts given as paths
        summary["user_parts"] = user
    print(evaluation.format_table(summary))
    from jaxvs.evaluation import report

    os.makedirs(args.out, exist_ok=True)
    summary_path = os.path.join(args.out, "summary.json")
    with open(summary_path, "w") as f:
        json.dump(summary, f, indent=2)
    figures = []
    if not args.no_plots:
        names = summary["objects"]
        paths = plots.all_figures(examples, scores, batch, cfg.dt, args.out, objects=names)
        captions = plots.captions(batch, names)
        figures = [(p, captions.get(os.path.basename(p), "")) for p in paths]
    page = report.write_report(summary, figures, args.out)
    print(f"wrote {summary_path} ({elapsed:.1f} s)")
    for path, _ in figures:
        print(f"wrote {path}")
    print(f"wrote {page}")
    return 0


def cmd_cache(args) -> int:
    from jaxvs import cache

    if args.clear is not None:
        try:
            gone = cache.clear(args.clear or cache.KINDS)
        except ValueError as err:
            print(f"error: --clear: {err}", file=sys.stderr)
            return 2
        for folder in gone:
            print(f"deleted {folder}")
        if not gone:
            print("nothing to delete")
        return 0
    print(f"{cache.root()} (${cache.ENV})")
    what = {"xla": "compiled programs", "keypoints": "keypoint renders and training runs"}
    for kind, size in cache.usage().items():
        print(f"  {kind + '/':<11} {size / 2**20:9.1f} MiB  {what[kind]}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxvs", description=__doc__.replace("``", ""))
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser(
        "demo",
        help="one closed-loop episode on a free-flying camera",
        description="One closed-loop episode on a kinematic free-flying camera (like ViSP's "
        "vpSimulatorCamera) with noisy synthetic keypoints; prints the final translation and "
        "rotation errors.",
    )
    d.add_argument(
        "--method",
        choices=["ekf", "pbvs", "ibvs"],
        default="ekf",
        help="EKF-PBVS (the paper's), PBVS on per-frame PnP, or IBVS",
    )
    d.add_argument("--seed", type=int, default=0, help="seed of the trial and its noise")
    d.add_argument("--steps", type=int, default=300, help="frames at 30 Hz")
    d.add_argument("--gain", type=float, default=1.0, help="control gain lambda, 1/s")
    d.add_argument("--noise-px", type=float, default=1.0, help="keypoint noise std, px")
    d.add_argument(
        "--outlier-rate", type=float, default=0.0, help="fraction of keypoints that are outliers"
    )
    d.add_argument(
        "--dropout-rate", type=float, default=0.0, help="fraction of keypoints not detected"
    )
    d.add_argument("--plot", default=None, help="write pose error and velocity to this PNG")
    d.set_defaults(func=cmd_demo)

    e = sub.add_parser(
        "evaluate",
        help="batched Monte-Carlo evaluation (the paper's Table I)",
        description="Batched Monte-Carlo evaluation of servo strategies: the paper's Table I "
        "(success rate, final errors and more, with 95 % intervals) over objects, "
        "conditions and trials, vmapped; writes JSON and plots under --out.",
    )
    e.add_argument(
        "--objects",
        default="zigzag,pipe,gear,cat,connector",
        help="comma-separated parts, each a built-in name (zigzag, pipe, gear, cat, connector) "
        "or the path of your part's CAD file (STL, OBJ or PLY, e.g. gear,./bracket.stl; named "
        "by its stem, which must differ from the other parts' names; loaded with --units, "
        "--keypoints, --symmetric)",
    )
    add_part_arguments(e)
    e.add_argument(
        "--methods",
        default="ibvs,pbvs,ekf",
        help="comma-separated names of jaxvs.evaluation.METHODS, e.g. ekf-plain-init, "
        "pbvs-cauchy, mbt (PBVS on a model-based edge tracker initialised by the network; "
        "--detector network only) (an unknown name lists them all; default: Table I's three)",
    )
    e.add_argument(
        "--conditions", default="normal,adverse", help="normal and/or adverse (comma-separated)"
    )
    e.add_argument("--trials", type=int, default=30, help="trials per object and condition")
    e.add_argument(
        "--world",
        choices=["free", "arm", "mjx"],
        default=None,
        help="free camera, Panda arm (pure-JAX kinematic) or Panda in MJX; default: mjx on an "
        "accelerator, free on the CPU",
    )
    e.add_argument(
        "--detector",
        choices=["synthetic", "network"],
        default="synthetic",
        help="synthetic: the scene model of keypoint noise, occlusion and outliers; network: "
        "render every frame (MuJoCo) and detect with the shipped keypoint network",
    )
    e.add_argument(
        "--persistent",
        type=float,
        default=0.0,
        help="synthetic detector: fraction of the keypoint noise that stays the same over an "
        "episode (0: new every frame, Table I's model; 1: a network's error at one view)",
    )
    e.add_argument(
        "--render-workers",
        type=int,
        default=None,
        help="render processes for --detector network (default 1: a thread of this process)",
    )
    e.add_argument(
        "--covariance",
        choices=["reported", "isotropic"],  # jaxvs.detector.COVARIANCES (no jax import here)
        default=None,
        help="--detector network: the keypoints' covariances, the voting's (reported: the "
        "paper's) or one per frame (jaxvs.detector.isotropic)",
    )
    e.add_argument(
        "--refine",
        choices=["none", "edges"],  # keypoint_net.closed_loop.REFINES (no jax import here)
        default=None,
        help="--detector network: refine the pose on the image's edges from the controller's "
        "prediction and PnP on the network's keypoints and report the refined pose's keypoints "
        "(edges, the default: jaxvs.edges.refine), or report the network's keypoints (none)",
    )
    e.add_argument(
        "--zoom",
        action="store_true",
        help="--detector network: the keypoints of each part's second stage, a network on a "
        "crop around the part placed by the filter's prediction or the full-frame network "
        "(keypoint_net/weights/zoom; keypoint_net.train_zoom trains one)",
    )
    e.add_argument("--steps", type=int, default=300, help="frames per episode at 30 Hz")
    e.add_argument(
        "--v-tol-lin",
        type=float,
        default=None,
        help="stop tolerance on the twist's linear part averaged over the last frames, m/s "
        "(default: jaxvs.metrics.V_TOL_LIN, 5 mm/s; the stop leaves up to about tol / gain, m)",
    )
    e.add_argument(
        "--desired",
        choices=("given", "taught"),  # servo.DESIRED (not imported for a fast --help)
        default="given",
        help="the controllers' target: the trial's desired pose (given, the paper's protocol) "
        "or teach-by-showing (taught: each controller's own estimate from 10 images taken at "
        "the desired pose, servo.EpisodeConfig.teach_frames; it cancels a detector's error that "
        "repeats at the same view); success is judged against the given pose either way",
    )
    e.add_argument(
        "--te-max",
        type=float,
        default=0.010,
        help="camera-pose success (SR cam, beside the paper's ADD rule): the final camera's "
        "largest distance from the desired one, m (default 0.010)",
    )
    e.add_argument(
        "--re-max",
        type=float,
        default=5.0,
        help="camera-pose success: the final camera's largest rotation from the desired one, "
        "degrees in (0, 180] (default 5)",
    )
    e.add_argument("--gain", type=float, default=1.0, help="control gain lambda, 1/s")
    e.add_argument("--seed", type=int, default=0, help="seed of the trials and their noise")
    e.add_argument("--chunk", type=int, default=1024, help="trials per jitted call")
    e.add_argument("--out", default="results", help="folder for the JSON and plots")
    e.add_argument("--no-plots", action="store_true", help="JSON only")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=cmd_evaluate)
    c = sub.add_parser(
        "cache",
        help="show or clear the cache of compiled programs and keypoint renders",
        description="The cache's folder ($JAXVS_CACHE_DIR, default ~/.cache/jaxvs) and what "
        "each part holds; --clear deletes it (everything in it is rebuilt on demand).",
    )
    c.add_argument(
        "--clear", nargs="*", default=None, metavar="KIND",
        help="delete these parts (xla, keypoints; none named: both)",
    )  # fmt: skip
    c.set_defaults(func=cmd_cache)
    _add_plugin_commands(sub)
    return p


def _add_plugin_commands(sub) -> None:
    """Subcommands that live with their packages: ``serve``/``keys`` (:mod:`jaxvs.bridge_cli`) and
    ``train-keypoints``/``eval-keypoints`` (``keypoint_net.cli``, when that package is installed).

    Each module exposes ``add_commands(sub)``; imports are lazy so ``jaxvs demo`` stays light.
    """
    import importlib

    for module in ("jaxvs.bridge_cli", "keypoint_net.cli"):
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name not in (module, module.split(".")[0]):
                raise
            continue
        mod.add_commands(sub)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
