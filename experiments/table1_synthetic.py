"""Table I with the synthetic measurement model: SR (Wilson 95 % CI), TE, RE, LR (successes
only) for IBVS, PBVS and EKF-PBVS, normal and adverse, side by side with the paper's numbers.

``--detector network`` runs the same trials in the rendered closed loop
(:mod:`keypoint_net.closed_loop`: every frame rendered with MuJoCo, keypoints and covariances
from the shipped network) and writes ``table1_network.json``; ``--trials`` and ``--steps``
shrink it (each frame of each trial is a render and a network pass).

The network table can also run in shards, for machines that limit a job's time:
``--run-objects gear zigzag`` runs those objects' trials only (the very trials of the whole
table: every object's trials are made, the others are not run) and writes
``table1_network_gear_zigzag.json`` with the per-trial scores; ``--merge SHARD...`` checks that
the shards are of one table and together ran every object once, and writes
``table1_network.json`` as one run would.

``--desired taught`` runs the same table with teach-by-showing (``jaxvs.servo.EpisodeConfig``:
each controller servos to its own estimate of the desired pose from 10 images taken there)
instead of the paper's given ``T_cdo``; its files are named ``..._taught`` and shards of the
two protocols do not merge. ``--covariance isotropic`` gives the network's keypoints one
covariance per frame (:func:`jaxvs.detector.isotropic`) instead of the voting's; its files are
named ``..._isotropic``, and shards of the two do not merge either.

``--world arm`` runs the same trials, methods and settings on the Panda arm with the pure-JAX
kinematic backend (:mod:`jaxvs.panda`: each trial's start reached by inverse kinematics, the
twist mapped to joint velocities through the arm's Jacobian under its joint position and
velocity limits, a first-order actuation lag) instead of the free-flying camera; ``--world mjx``
the arm stepped by ``mjx.step`` (milliseconds a step on a CPU: for an accelerator). Its files
are named ``..._arm`` (``..._mjx``), shards of two worlds do not merge, and the summary adds
``unreachable``: per condition, the trials whose initial pose the arm does not reach, per part,
and how many of them each method still brought home. The network detector takes it too (each
frame rendered at the camera pose the arm reached).
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys

import jax
import numpy as np
from jaxvs.detector import COVARIANCES

from experiments import _common as c
from jaxvs import edges, evaluation, servo

NAME = "table1_synthetic"
METHODS = ("ibvs", "pbvs", "ekf", "ekf-reinit", "mbt")
"""Every method this table may run, in its order; ``ekf-reinit`` (EKF-PBVS with the lockout
recovery, ``servo.ekf_controller(reinit_after=15)``) only when asked for (``--methods``)."""
DEFAULT_METHODS = ("ibvs", "pbvs", "ekf", "mbt")
"""What runs without ``--methods`` (``mbt`` with ``--detector network`` only: it needs images)."""
LABELS = {
    "ibvs": "IBVS",
    "pbvs": "PBVS",
    "ekf": "EKF-PBVS",
    "ekf-reinit": "EKF-PBVS+R",
    "mbt": "MBT-PBVS",
}


def _fmt(mean, std, scale=1.0):
    return "n/a" if mean is None else f"{mean * scale:.2f} ± {std * scale:.2f}"


def format_side_by_side(summary) -> str:
    """Our SR (ADD and camera-pose rules, Wilson 95 %), TE, RE, LR and the exact McNemar
    p-values against EKF-PBVS (ADD / camera; :func:`jaxvs.metrics.mcnemar`) beside the paper's
    Table I."""
    lines = [
        f"{'cond':<8} {'method':<9} | {'SR % [95% CI]':<20} {'SR cam %':<20} {'TE mm':<14} "
        f"{'RE deg':<13} "
        f"{'LR':<12} {'p vs EKF':<15} | paper: {'SR %':<6} {'TE mm':<12} {'RE deg':<12} {'LR':<11}"
    ]
    for cond, res in summary["results"].items():
        for m, s in res.items():
            sr = (
                "n/a"
                if s["sr"] is None
                else f"{100 * s['sr']:5.1f} [{100 * s['sr_ci'][0]:4.1f}, {100 * s['sr_ci'][1]:4.1f}]"
            )
            cam = (
                "n/a"
                if s.get("sr_camera") is None
                else f"{100 * s['sr_camera']:5.1f} [{100 * s['sr_camera_ci'][0]:4.1f}, "
                f"{100 * s['sr_camera_ci'][1]:4.1f}]"
            )
            p = c.PAPER_TABLE1[cond].get(m)  # the paper has no model-based tracker
            paper = (
                "n/a"
                if p is None
                else f"{100 * p['sr']:<12.1f} {_fmt(*p['te_mm']):<12} {_fmt(*p['re_deg']):<12} "
                f"{_fmt(*p['lr']):<11}"
            )
            test = s.get(f"mcnemar_vs_{evaluation.REFERENCE}", {})
            p_vs = " / ".join(
                f"{test[k]['p']:.2g}" if k in test else "n/a" for k in ("success", "success_camera")
            )
            lines.append(
                f"{cond:<8} {LABELS[m]:<10} | {sr:<20} {cam:<20} "
                f"{_fmt(s['te_mean'], s['te_std'], 1e3):<14} "
                f"{_fmt(s['re_mean'], s['re_std'], 180 / math.pi):<13} "
                f"{_fmt(s['lr_mean'], s['lr_std']):<12} {p_vs if test else '':<15} | {paper}"
            )
    return "\n".join(lines)


def _figure(summary, path, label="jaxvs (synthetic)"):
    plt = c.plt()
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for j, cond in enumerate(summary["results"]):
        res = summary["results"][cond]
        x = np.arange(len(res))
        ours = [100 * res[m]["sr"] for m in res]
        lo = [100 * (res[m]["sr"] - res[m]["sr_ci"][0]) for m in res]
        hi = [100 * (res[m]["sr_ci"][1] - res[m]["sr"]) for m in res]
        paper = [100 * c.PAPER_TABLE1[cond][m]["sr"] if m in c.PAPER_TABLE1[cond] else 0.0
                 for m in res]  # fmt: skip
        ax[j].bar(x - 0.2, ours, 0.4, yerr=[lo, hi], capsize=3, label=label)
        ax[j].bar(x + 0.2, paper, 0.4, label="paper (real robot)")
        ax[j].set_xticks(x, [LABELS[m] for m in res])
        ax[j].set_title(f"{cond}: success rate (95 % CI)")
        ax[j].set_ylim(0, 105)
    ax[0].set_ylabel("SR (%)")
    ax[0].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


SCORE_KEYS = (
    "success", "success_camera", "te", "re", "lr", "converged", "pearson_unc", "teach_ok"
)  # fmt: skip
"""The per-trial scores a shard keeps (what :func:`jaxvs.evaluation.summarize_scores` reads);
shards written before ``teach_ok`` existed lack it."""
MATMUL_PRECISION = "highest"
"""What a network run records as ``matmul_precision``: the filter's, PnP's and
the voting refit's float32 products are traced at full precision
(:func:`jaxvs.xla_options.full_precision`). Shards written before lack the key and merge as
``"default"``: on a GPU their products ran at XLA's default, TF32, which cost the PnP most of
its accuracy there; ``--merge`` does not mix the two."""
_SAME = (
    "desired",
    "covariance",
    "refine",
    "zoom",
    "te_max",
    "re_max_deg",
    "matmul_precision",
    "refine_config",
    "experiment",
    "objects",
    "conditions",
    "trials",
    "seed",
    "sizes",
    "world",
    "paper",
    "methods",
)


def variant_suffix(desired="given", covariance="reported", refine=None, zoom=False,
                   world="free", refine_paths="three") -> str:  # fmt: skip
    """The suffix of a table's files for its options: ``_taught``, ``_isotropic``, ``_edges``
    (``_edges_wide`` etc. for a preset of :data:`jaxvs.edges.PATHS` other than the defaults'
    ``"three"``), ``_zoom`` and ``_arm`` / ``_mjx`` (the free camera and the paper's other
    defaults add none), in that order."""
    suffix = "_taught" if desired == "taught" else ""
    suffix += "_isotropic" if covariance == "isotropic" else ""
    suffix += "_edges" if refine == "edges" else ""
    suffix += f"_{refine_paths}" if refine == "edges" and refine_paths != "three" else ""
    suffix += "_zoom" if zoom else ""
    return suffix + ("" if world == "free" else f"_{world}")


def unreachable(per_trial, reach, object_id, adverse, objects, conditions, ran=None) -> dict:
    """Per condition, the run trials whose initial camera pose the arm does not reach
    (``reach`` (B,) bool, :func:`jaxvs.evaluation.reachable`; they run from the closest pose
    the inverse kinematics found): ``trials``, ``per_object`` (their count per part) and, per
    method, ``success`` and ``success_camera`` (how many of them succeeded by each rule)."""
    reach, object_id = np.asarray(reach, bool), np.asarray(object_id)
    adverse = np.asarray(adverse, bool)
    ran = np.ones(reach.shape, bool) if ran is None else np.asarray(ran, bool)
    out = {}
    for cond in conditions:
        sel = ran & ~reach & (adverse == (cond == "adverse"))
        out[cond] = {
            "trials": int(sel.sum()),
            "per_object": {o: int(np.sum(sel & (object_id == i))) for i, o in enumerate(objects)},
            **{
                k: {m: int(np.sum(np.asarray(sc[k], bool)[sel])) for m, sc in per_trial.items()}
                for k in ("success", "success_camera")
            },
        }
    return out


_REFINE_IMPLIED = {"wide_path": False}
""":class:`jaxvs.edges.RefineConfig` fields a shard's ``refine_config`` may lack, and the value
every run whose record lacks them had (a record without the field ran with what it adds off)."""


def shard_refine_config(shard: dict) -> dict | None:
    """A shard's recorded refinement settings with the fields it lacks at the value it ran
    (:data:`_REFINE_IMPLIED`), comparable with :func:`refine_config`; None where none is
    recorded."""
    rec = shard.get("refine_config")
    return None if rec is None else {**_REFINE_IMPLIED, **rec}


def refine_config(paths: str = "three") -> dict:
    """The edge refinement's settings a network run used (:class:`jaxvs.edges.RefineConfig`:
    ``keypoint_net.closed_loop``'s defaults, or the preset :data:`jaxvs.edges.PATHS` names),
    JSON-ready: shards refined with other settings do not merge. Shards without the key merge
    only with each other."""
    from keypoint_net import closed_loop

    cfg = closed_loop.REFINE_CFG if paths == "three" else edges.PATHS[paths]
    return {k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(cfg).items()}  # fmt: skip


def _shard_scores(scores, batch, run_objects, objects, reach=None) -> dict:
    """The run trials' scores, JSON-ready: their indices into the whole table's batch, their
    objects and conditions, and per method the ``SCORE_KEYS`` arrays at those indices; with
    ``reach`` ((B,) bool, an arm world's), ``reachable``, each trial's."""
    obj_id = np.asarray(batch.object_id)
    idx = np.nonzero(np.isin(obj_id, [objects.index(o) for o in run_objects]))[0]
    first = next(iter(scores.values()))
    keys = [k for k in SCORE_KEYS if k in first]
    out = {
        "trial_index": idx.tolist(),
        "object_id": obj_id[idx].tolist(),
        "adverse": np.asarray(batch.adverse)[idx].tolist(),
        "scores": {
            m: {k: np.asarray(sc[k])[idx].tolist() for k in keys} for m, sc in scores.items()
        },
        "dtypes": {k: str(np.asarray(first[k]).dtype) for k in keys},
    }
    if reach is not None:
        out["reachable"] = np.asarray(reach, bool)[idx].tolist()
    return out


def merge(paths) -> dict:
    """One summary from shards written with ``--run-objects``: they must be of one table (same
    objects, conditions, trials, seed, sizes and options; a method that several shards ran
    with the same options) and together run every method on every object exactly once, each
    shard holding exactly its objects' trials. Shards may split the parts, the methods, or
    both (``--run-objects gear --methods ekf`` is one shard).

    Raises:
      ValueError: naming the shard file and what does not fit.
    """
    shards = []
    for path in paths:
        with open(path) as f:
            shards.append(json.load(f))
        shards[-1].setdefault("covariance", "reported")  # without the key: the voting's
        shards[-1].setdefault("zoom", False)
        shards[-1].setdefault("matmul_precision", "default")  # without the key: JAX's default
        shards[-1].setdefault("world", "free")  # without the key: evaluate's default world
        if shards[-1].get("refine_config") is not None:
            shards[-1]["refine_config"] = shard_refine_config(shards[-1])
    first = shards[0]
    method_opts: dict = {}
    for path, sh in zip(paths, shards, strict=True):
        if "per_trial" not in sh:
            raise ValueError(f"{path} is not a shard (written with --run-objects): no per_trial")
        for k in _SAME:
            if k != "methods" and sh.get(k) != first.get(k):
                raise ValueError(
                    f"{path} is of another table: {k} {sh.get(k)!r} != {first.get(k)!r}"
                )
        for m, opts in sh["methods"].items():
            if method_opts.setdefault(m, opts) != opts:
                raise ValueError(f"{path} ran {m} with other options: {opts!r}")
    objects, conditions, trials = first["objects"], first["conditions"], first["trials"]
    methods = [m for m in METHODS if m in method_opts]
    for m in methods:
        ran = [o for sh in shards if m in sh["per_trial"]["scores"] for o in sh["run_objects"]]
        if sorted(ran) != sorted(objects):
            raise ValueError(
                f"the shards must run {m} on every object of {objects} once, they ran it on {ran}"
            )
    # The whole table's layout (evaluation.make_batch: objects x conditions x trials).
    B = len(objects) * len(conditions) * trials
    object_id = np.repeat(np.arange(len(objects)), len(conditions) * trials)
    adverse = np.tile(np.repeat([cond == "adverse" for cond in conditions], trials), len(objects))
    dtypes = first["per_trial"]["dtypes"]  # the run's own: the summary is then the run's
    keys = list(dtypes)
    per_trial = {m: {k: np.zeros(B, dtypes[k]) for k in keys} for m in methods}
    reach = np.ones(B, bool)
    with_reach = all("reachable" in sh["per_trial"] for sh in shards)
    for path, sh in zip(paths, shards, strict=True):
        pt = sh["per_trial"]
        idx = np.asarray(pt["trial_index"], int)
        want = np.nonzero(np.isin(object_id, [objects.index(o) for o in sh["run_objects"]]))[0]
        if not (
            np.array_equal(idx, want)
            and np.array_equal(pt["object_id"], object_id[want])
            and np.array_equal(pt["adverse"], adverse[want])
        ):
            raise ValueError(
                f"{path}: per_trial must hold the trials {want[0]}..{want[-1]} of "
                f"{sh['run_objects']} in the table's order, it holds {len(idx)} others"
            )
        if sorted(pt["scores"]) != sorted(sh["methods"]):
            raise ValueError(f"{path}: scores of {sorted(pt['scores'])} != {sorted(sh['methods'])}")
        if list(pt["dtypes"]) != keys:
            raise ValueError(f"{path}: scores {list(pt['dtypes'])} != {keys}")
        for m in pt["scores"]:
            for k in keys:
                per_trial[m][k][idx] = pt["scores"][m][k]
        if with_reach:
            reach[idx] = pt["reachable"]
    # Reachability is a property of the trials, not of the method: once per object.
    reached: dict = {}
    for sh in shards:
        for o in sh["run_objects"]:
            reached.setdefault(o, {c: sh["reachable"][c] for c in conditions})
    summary = {k: first[k] for k in _SAME if k in first}
    summary.update(
        methods={m: method_opts[m] for m in methods},
        reachable={
            cond: sum(reached[o][cond] for o in objects) / len(objects) for cond in conditions
        },
        results=evaluation.summarize_scores(per_trial, object_id, adverse, objects, conditions),
        detector="; ".join(dict.fromkeys(sh["detector"] for sh in shards)),
        seconds=round(sum(sh["seconds"] for sh in shards), 1),
        shards=[
            {k: sh.get(k) for k in ("run_objects", "seconds", "weights_sha256")}
            | {k: sh[k] for k in ("zoom_weights_sha256",) if k in sh}
            | {"methods": list(sh["methods"])}
            for sh in shards
        ],
        note=first["note"],
    )
    if with_reach and summary["world"] != "free":
        summary["unreachable"] = unreachable(
            per_trial, reach, object_id, adverse, objects, conditions
        )
    return summary


def _label(detector: str, world: str) -> str:
    """The figure's legend for our bars: the detector, and the world unless the free camera."""
    return f"jaxvs ({detector}{'' if world == 'free' else ', ' + world})"


def _write(summary, out, name, label) -> None:
    print(format_side_by_side(summary))
    print(evaluation.format_table(summary))
    for cond, u in summary.get("unreachable", {}).items():
        won = ", ".join(f"{LABELS[m]} {n}" for m, n in u["success"].items())
        print(f"{cond}: {u['trials']} trials unreachable by the arm (successes: {won})")
    path = c.write_json(out, name, summary)
    _figure(summary, path.replace(".json", "_sr.png"), label)
    print(f"wrote {path} ({summary['seconds']} s)")


def main(argv=None) -> int:
    p = c.parser(NAME, __doc__.splitlines()[0])
    p.add_argument("--detector", choices=["synthetic", "network"], default="synthetic")
    p.add_argument("--trials", type=int, default=None, help="override trials per condition")
    p.add_argument("--steps", type=int, default=None, help="override the episode length")
    p.add_argument("--render-workers", type=int, default=1, help="--detector network only")
    p.add_argument(
        "--methods", nargs="+", choices=METHODS, default=None, metavar="METHOD",
        help=f"run these of {', '.join(METHODS)} only (default: ibvs pbvs ekf, and mbt with "
        "--detector network; shards to --merge together run each method on every part once)",
    )  # fmt: skip
    p.add_argument(
        "--run-objects", nargs="+", default=None, metavar="PART",
        help="--detector network: run these parts' trials only (a shard, for --merge)",
    )  # fmt: skip
    p.add_argument(
        "--merge", nargs="+", default=None, metavar="SHARD",
        help="write table1_network.json from shards (no episodes run)",
    )  # fmt: skip
    p.add_argument(
        "--covariance", choices=list(COVARIANCES), default="reported",
        help="--detector network: the voting's covariances (the paper's) or one per frame",
    )  # fmt: skip
    p.add_argument(
        "--refine", choices=["none", "edges"], default=None,
        help="--detector network: the keypoints of the edge refinement (jaxvs.edges) started "
        "from the network's and the filter's prior (edges, the default) or the network's (none)",
    )  # fmt: skip
    p.add_argument(
        "--refine-paths", choices=list(edges.PATHS), default="three",
        help="--refine edges: the refinement's settings, the defaults' three paths per start or "
        "a preset of jaxvs.edges.PATHS (files named ..._edges_NAME)",
    )  # fmt: skip
    p.add_argument(
        "--zoom", action="store_true",
        help="--detector network: the keypoints of each part's second stage (crops placed by "
        "the filter's prediction or the full-frame network; keypoint_net/weights/zoom)",
    )  # fmt: skip
    p.add_argument(
        "--desired", choices=servo.DESIRED, default="given",
        help="the trial's desired pose (given, the paper's) or teach-by-showing (taught)",
    )  # fmt: skip
    p.add_argument(
        "--world", choices=list(evaluation.WORLDS), default="free",
        help="the free-flying camera (the default), the Panda arm in pure JAX (arm) or in MJX "
        "(mjx, for an accelerator); files named ..._arm / ..._mjx",
    )  # fmt: skip
    args = p.parse_args(argv)
    if args.merge:
        if (
            args.run_objects
            or args.detector != "synthetic"
            or args.quick
            or args.methods is not None
            or args.world != "free"
        ):
            p.error(
                "--merge takes shard files only (no --run-objects, --detector, --quick, "
                "--methods, --world: the shards name their world)"
            )
        summary = merge(args.merge)
        paths = next((k for k in edges.PATHS if summary.get("refine_config") ==
                      refine_config(k)), "three")  # fmt: skip
        name = "table1_network" + variant_suffix(
            summary.get("desired"), summary.get("covariance"), summary.get("refine"),
            summary.get("zoom"), summary["world"], paths,
        )  # fmt: skip
        _write(summary, args.out, f"{name}.json", _label("network", summary["world"]))
        return 0
    sizes, timer = c.start(args)
    run = None if args.run_objects is None else list(args.run_objects)
    if run is not None and args.detector != "network":
        p.error("--run-objects is for --detector network")
    if args.covariance != "reported" and args.detector != "network":
        p.error("--covariance is for --detector network")
    if args.refine is not None and args.detector != "network":
        p.error("--refine is for --detector network")
    if args.zoom and args.detector != "network":
        p.error("--zoom is for --detector network")
    if args.detector == "network":
        args.refine = args.refine or "edges"
    if args.refine_paths != "three" and args.refine != "edges":
        p.error("--refine-paths is for --refine edges")
    if run is not None and (any(o not in sizes.objects for o in run) or len(set(run)) < len(run)):
        p.error(f"--run-objects must be distinct parts among {list(sizes.objects)}, got {run}")
    if args.trials is not None:
        sizes.trials = args.trials
    if args.steps is not None:
        sizes.cfg = dataclasses.replace(sizes.cfg, steps=args.steps)
    sizes.cfg = dataclasses.replace(sizes.cfg, desired=args.desired)
    if args.methods is not None and len(set(args.methods)) < len(args.methods):
        p.error(f"--methods must be distinct, got {args.methods}")
    if args.methods is not None and "mbt" in args.methods and args.detector != "network":
        p.error("--methods mbt is for --detector network")  # it needs images
    default = DEFAULT_METHODS if args.detector == "network" else DEFAULT_METHODS[:3]
    chosen = default if args.methods is None else args.methods
    methods = [m for m in METHODS if m in chosen]  # table order
    kw, detector = {}, "synthetic (jaxvs.detector.scene_detector; rates NORMAL / ADVERSE)"
    if args.detector == "network":
        from keypoint_net import closed_loop, weights

        names = sizes.objects if run is None else run
        dets, K = closed_loop.detectors(
            names, workers=args.render_workers, covariance=args.covariance,
            refine=args.refine, with_edges=args.refine == "edges" or "mbt" in methods,
            zoom=args.zoom, refine_cfg=edges.PATHS[args.refine_paths],
        )  # fmt: skip
        kw = dict(K=K, detectors=dets, run_objects=run)
        detector = "network (keypoint_net.closed_loop: MuJoCo renders, shipped weights: " + (
            ", ".join(f"{o} {weights.load(o).info.get('steps')} steps" for o in names) + ")"
        )
    summary, scores, _, batch = evaluation.evaluate(
        jax.random.PRNGKey(args.seed),
        sizes.objects,
        methods,
        list(c.CONDITIONS),
        sizes.trials,
        world=args.world,
        cfg=sizes.cfg,
        chunk=sizes.chunk,
        **kw,
    )
    if args.detector == "network":
        closed_loop.close_pools()
    if args.detector == "network":
        summary["covariance"] = args.covariance
        summary["refine"] = args.refine
        summary["zoom"] = bool(args.zoom)
        if args.zoom:
            summary["zoom_weights_sha256"] = {
                o: c.file_sha256(closed_loop.ZOOM_DIR / f"{o}_zoom.npz") for o in names
            }
        summary["matmul_precision"] = MATMUL_PRECISION
        if args.refine == "edges" or "mbt" in methods:
            summary["refine_config"] = refine_config(args.refine_paths)
    reach = None
    if args.world != "free":  # the trials the arm reaches (the same for every method)
        reach = evaluation.reachable(batch, args.world, sizes.cfg.dt)
        ran = (
            None
            if run is None
            else np.isin(np.asarray(batch.object_id), [sizes.objects.index(o) for o in run])
        )
        summary["unreachable"] = unreachable(
            scores, reach, batch.object_id, batch.adverse, list(sizes.objects),
            list(c.CONDITIONS), ran,
        )  # fmt: skip
    summary.update(
        experiment=NAME,
        desired=args.desired,
        detector=detector,
        world=args.world,
        methods={m: evaluation.METHODS[m][1] for m in methods},  # the options each ran with
        seed=args.seed,
        sizes=sizes.as_dict(),
        paper=c.PAPER_TABLE1,
        seconds=timer(),
        note="SR with its Wilson 95 % interval; TE (m), RE (rad), LR mean and std over the "
        "successful trials only. The paper's numbers are real-robot runs with PVNet keypoints.",
    )
    suffix = variant_suffix(args.desired, args.covariance, args.refine, args.zoom, args.world,
                            args.refine_paths)  # fmt: skip
    name = (
        f"table1{suffix}.json" if args.detector == "synthetic" else f"table1_network{suffix}.json"
    )
    if run is not None:
        summary["run_objects"] = run  # also when it is every part (evaluate omits it then)
        summary["weights_sha256"] = {o: c.weights_sha256(o) for o in run}
        summary["per_trial"] = _shard_scores(scores, batch, run, list(sizes.objects), reach)
        name = f"table1_network{suffix}_{'_'.join(run)}.json"
    _write(summary, args.out, name, _label(args.detector, args.world))
    return 0


if __name__ == "__main__":
    sys.exit(main())
