"""``jaxvs evaluate``: the batched Monte-Carlo evaluation (:func:`jaxvs.evaluation.evaluate`)
from the command line, written as ``summary.json``, figures and ``report.html`` under ``--out``.

The library checks the values it takes (:func:`jaxvs.evaluation.check_arguments`,
:class:`jaxvs.servo.EpisodeConfig`, :class:`jaxvs.evaluation.SceneDetector`); this module
parses the flags, checks only how they combine, and names the flag in each refusal.
"""

from __future__ import annotations

import dataclasses
import os
import time

from jaxvs import evaluation
from jaxvs.episodes import scenarios, servo
from jaxvs.interfaces.cli.common import CommandError, flagged, names
from jaxvs.interfaces.parts import add_part_arguments, part_flags, part_options
from jaxvs.sensing import detector as detector_lib

__all__ = ["add_command", "cmd_evaluate"]

# The library's argument names -> the flags of jaxvs evaluate (for its error messages).
_FLAGS = {
    "methods": "--methods",
    "conditions": "--conditions",
    "trials": "--trials",
    "world": "--world",
    "gain": "--gain",
    "chunk": "--chunk",
    "te_max": "--te-max",
    "re_max_deg": "--re-max",
    "steps": "--steps",
    "v_tol_lin": "--v-tol-lin",
    "desired": "--desired",
    "persistent": "--persistent",
}
# Options of the network detector: (argparse dest, flag).
_NETWORK_ONLY = (
    ("render_workers", "--render-workers"),
    ("covariance", "--covariance"),
    ("refine", "--refine"),
    ("zoom", "--zoom"),
)
# The network detector's refinements, as the keypoint-network plugin names them; listed here,
# since jaxvs does not import its plugins to build a parser.
_REFINES = ("none", "edges")


def add_command(sub) -> None:
    """Register ``jaxvs evaluate`` on an argparse subparsers object."""
    e = sub.add_parser(
        "evaluate",
        help="batched Monte-Carlo evaluation (the paper's Table I)",
        description="Batched Monte-Carlo evaluation of servo strategies: the paper's Table I "
        "(success rate, final errors and more, with 95 % intervals) over objects, "
        "conditions and trials, vmapped; writes JSON and plots under --out.",
    )
    _add_trial_arguments(e)
    _add_detector_arguments(e)
    _add_episode_arguments(e)
    e.add_argument("--seed", type=int, default=0, help="seed of the trials and their noise")
    e.add_argument("--chunk", type=int, default=1024, help="trials per jitted call")
    e.add_argument("--out", default="results", help="folder for the JSON and plots")
    e.add_argument("--no-plots", action="store_true", help="JSON only")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=cmd_evaluate)


def _add_trial_arguments(e) -> None:
    """What is evaluated: the parts, the methods, the conditions, the trials, the world."""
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
        "--conditions",
        default=",".join(scenarios.CONDITIONS),
        help=f"{' and/or '.join(scenarios.CONDITIONS)} (comma-separated)",
    )
    e.add_argument("--trials", type=int, default=30, help="trials per object and condition")
    e.add_argument(
        "--world",
        choices=evaluation.WORLDS,
        default=None,
        help="free camera, Panda arm (pure-JAX kinematic) or Panda in MJX; default: mjx on an "
        "accelerator, free on the CPU",
    )


def _add_detector_arguments(e) -> None:
    """The detector: synthetic (with its persistent noise) or the keypoint network's options."""
    e.add_argument(
        "--detector",
        choices=["synthetic", "network"],
        default="synthetic",
        help="synthetic: the scene model of keypoint noise, occlusion and outliers; network: "
        "render every frame (MuJoCo) and detect with the shipped keypoint network (a "
        "keypoint-network plugin: keypoint_net)",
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
        choices=detector_lib.COVARIANCES,
        default=None,
        help="--detector network: the keypoints' covariances, the voting's (reported: the "
        "paper's) or one per frame (jaxvs.detector.isotropic)",
    )
    e.add_argument(
        "--refine",
        choices=_REFINES,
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


def _add_episode_arguments(e) -> None:
    """The episode: its length, stop rule, target, success rule and gain."""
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
        choices=servo.DESIRED,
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


@dataclasses.dataclass(frozen=True)
class _Plan:
    """The checked settings of one ``jaxvs evaluate``."""

    parts: list  # as given: names and jaxvs.objects.UserPart s
    models: list  # the parts loaded (jaxvs.objects.ObjectModel)
    methods: list[str]
    conditions: list[str]
    world: str
    cfg: servo.EpisodeConfig
    detector: object  # the synthetic detector's factory, or None for the default
    refine: str
    modal: list[str]  # the methods whose detector runs in a mode of its own


def _parts(text: str, options: dict) -> list:
    """``--objects``: comma-separated built-in names and CAD file paths, mixed; the paths as
    :class:`jaxvs.objects.UserPart` s with ``options`` (:func:`jaxvs.interfaces.parts.part_options`),
    the names as given (:func:`jaxvs.objects.is_path` tells them apart).

    Raises:
      ValueError: options without a path among the parts.
    """
    from jaxvs.sensing import objects

    specs = names(text)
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


def _combinations(args, methods: list[str]) -> list[str]:
    """Refuse options given to the detector that does not take them; returns the methods of
    :data:`jaxvs.evaluation.DETECTOR_MODES` among ``methods``."""
    for dest, flag in _NETWORK_ONLY:
        if getattr(args, dest) not in (None, False) and args.detector != "network":
            raise CommandError(f"{flag} applies to --detector network only")
    if args.persistent and args.detector != "synthetic":
        raise CommandError("--persistent applies to --detector synthetic only")
    modal = [m for m in methods if m in evaluation.DETECTOR_MODES]
    if modal and args.detector != "network":
        raise CommandError(
            f"--methods {','.join(modal)} needs --detector network (the edge tracker is "
            "initialised by the keypoint network and tracks the rendered images)"
        )
    return modal


def _plan(args) -> _Plan:
    """The settings of ``args``, each checked where the library checks it (one error line
    naming the flag otherwise), before anything is loaded or run."""
    try:
        parts = _parts(args.objects, part_options(args))
        models = evaluation.resolve_parts(parts, what="--objects")  # loaded once, here
    except (ValueError, OSError) as err:  # OSError: a path that is no file
        raise CommandError(str(err)) from None
    if any(m.symmetric for m in models):
        raise CommandError(
            "--symmetric: jaxvs evaluate scores success by ADD, which a symmetric part's "
            "equivalent poses fail, not by ADD-S; score a symmetric part's keypoints by "
            "ADD-S with jaxvs eval-keypoints"
        )
    methods, conditions = names(args.methods), names(args.conditions)
    modal = _combinations(args, methods)
    world = args.world or evaluation.default_world()
    tol = {} if args.v_tol_lin is None else {"v_tol_lin": float(args.v_tol_lin)}
    try:
        evaluation.check_arguments(methods, conditions, args.trials, world=world,
                                   gain=args.gain, chunk=args.chunk, te_max=args.te_max,
                                   re_max_deg=args.re_max)  # fmt: skip
        cfg = servo.EpisodeConfig(steps=args.steps, desired=args.desired, **tol)
        detector = evaluation.SceneDetector(persistent=args.persistent) if args.persistent else None
    except ValueError as err:
        raise flagged(err, _FLAGS) from None
    refine = "edges" if args.refine is None else args.refine
    return _Plan(parts, models, methods, conditions, world, cfg, detector, refine, modal)


def _network_detectors(plan: _Plan, args):
    """``(plugin, detectors, K)``: the rendered-scene detectors of the keypoint-network plugin
    (:mod:`jaxvs.plugins`, ``scene_detectors``) for the parts, and their camera."""
    from jaxvs import plugins

    try:
        plugin = plugins.provider("scene_detectors")
    except plugins.PluginUnavailable as err:
        raise CommandError(f"--detector network needs a keypoint-network plugin ({err})") from None
    workers = 1 if args.render_workers is None else args.render_workers
    cov = "reported" if args.covariance is None else args.covariance
    try:
        detectors, K = plugin.scene_detectors(
            plan.parts, workers=workers, covariance=cov, refine=plan.refine,
            with_edges=plan.refine == "edges" or bool(plan.modal), zoom=args.zoom,
        )  # fmt: skip
    except (*plugin.errors, ValueError) as err:
        _close(plugin)
        raise CommandError(f"--detector network: {err}") from None
    return plugin, detectors, K


def _close(plugin) -> None:
    if plugin is not None and plugin.close is not None:
        plugin.close()


def cmd_evaluate(args) -> int:
    from jaxvs import cache

    cache.enable_compilation_cache()
    import jax

    plan = _plan(args)
    plugin, detectors, K = None, None, evaluation.D435_K
    if args.detector == "network":
        plugin, detectors, K = _network_detectors(plan, args)
    n_obj, n_cond = len(plan.models), len(plan.conditions)
    print(
        f"jaxvs evaluate: {n_obj} objects x {n_cond} conditions x {args.trials} trials, "
        f"methods {plan.methods}, world {plan.world}, detector {args.detector}, "
        f"backend {jax.default_backend()} ({len(jax.devices())} devices)"
    )
    t0 = time.perf_counter()
    try:
        summary, scores, examples, batch = _run(args, plan, detectors, K)
        elapsed = time.perf_counter() - t0
    finally:
        _close(plugin)
    summary.update(
        seed=args.seed,
        world=plan.world,
        detector=args.detector,
        refine=plan.refine if args.detector == "network" else None,
        zoom=bool(args.zoom),
        persistent=args.persistent,
        steps=args.steps,
        v_tol_lin=plan.cfg.v_tol_lin,
        desired=plan.cfg.desired,
        gain=args.gain,
        seconds=round(elapsed, 1),
    )
    _write(args, plan, summary, scores, examples, batch, elapsed)
    return 0


def _run(args, plan: _Plan, detectors, K):
    """:func:`jaxvs.evaluation.evaluate` of the plan, with a progress bar."""
    import jax
    from tqdm import tqdm

    total = len(plan.models) * len(plan.conditions) * args.trials * len(plan.methods)
    with tqdm(total=total, unit="trial", disable=args.quiet) as bar:
        try:
            return evaluation.evaluate(
                jax.random.PRNGKey(args.seed),
                plan.models,
                plan.methods,
                plan.conditions,
                args.trials,
                world=plan.world,
                cfg=plan.cfg,
                gain=args.gain,
                chunk=args.chunk,
                progress=bar.update,
                K=K,
                detectors=detectors,
                detector=plan.detector,
                te_max=args.te_max,
                re_max_deg=args.re_max,
            )
        except ValueError as err:  # what the library refuses, named by its flag
            raise flagged(err, _FLAGS) from None


def _write(args, plan: _Plan, summary, scores, examples, batch, elapsed) -> None:
    """Print Table I and write ``summary.json``, the figures and the report under ``--out``."""
    import json

    from jaxvs.evaluation import plots, report
    from jaxvs.sensing import objects

    user = {m.name: p.resolved().to_json() for m, p in zip(plan.models, plan.parts, strict=True)
            if isinstance(p, objects.UserPart)}  # fmt: skip
    if user:  # the files and load options of the parts given as paths
        summary["user_parts"] = user
    print(evaluation.format_table(summary))
    os.makedirs(args.out, exist_ok=True)
    summary_path = os.path.join(args.out, "summary.json")
    with open(summary_path, "w") as f:
        json.dump(summary, f, indent=2)
    figures = []
    if not args.no_plots:
        parts = summary["objects"]
        paths = plots.all_figures(examples, scores, batch, plan.cfg.dt, args.out, objects=parts)
        captions = plots.captions(batch, parts)
        figures = [(p, captions.get(os.path.basename(p), "")) for p in paths]
    page = report.write_report(summary, figures, args.out)
    print(f"wrote {summary_path} ({elapsed:.1f} s)")
    for path, _ in figures:
        print(f"wrote {path}")
    print(f"wrote {page}")
