"""Train second-stage (zoom-in crop) networks on the clock, resuming across runs.

``python -m keypoint_net.train_zoom --out DIR --objects gear zigzag [--resume DIR0] [--budget-s 480]``
``python -m keypoint_net.train_zoom --install DIR`` ships a run (:func:`install`)
``python -m keypoint_net.train_zoom --plot-curve PNG`` plots the shipped learning curve (:func:`plot_curve`)

For each part: camera-size renders (640x480 by default: training, calibration, and held-out
evaluation at the servo's range, normal and occluded), then training on jittered crops around the
part (:class:`keypoint_net.train.Zoom`) with the learning-rate schedule on a clock of
``--total-s`` seconds summed over every run, so that short runs add up: a run resumes the
optimiser, step and clock from ``--resume DIR0/<part>.ckpt`` (the half-precision checkpoint an
earlier run wrote, :func:`keypoint_net.train.save_checkpoint`) and trains for its share of
``--budget-s``. It writes, per part, ``DIR/<part>_zoom.npz`` (calibrated weights),
``DIR/<part>.ckpt`` (the optimiser state, step and clock the next run resumes, beside the
weights' parameters) and ``DIR/summary_zoom.json`` (the
held-out figures per window source, :func:`keypoint_net.zoom.evaluate`, and the learning curve:
each run's total steps and figures, carried over from ``DIR0``'s summary).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from pathlib import Path

from keypoint_net.zoom_manifest import curve_points, install, plot_curve

__all__ = ["main", "install", "curve_points", "plot_curve", "evaluate_weights"]

_SERVO_RANGE = (0.1, 0.3)


def _earlier(prev, names) -> dict:
    """Each part's record in an earlier run's output ``prev`` (``--resume``): its
    ``summary_zoom.json`` (also per part, ``prev/PART/``) or, for a shipped folder
    (:func:`install`), its ``manifest.json``; ``{}`` where there is none."""
    if prev is None:
        return {}
    old: dict = {}
    files = [prev / "summary_zoom.json", prev / "manifest.json"]
    files += [prev / n / "summary_zoom.json" for n in names]
    for f in files:
        if f.is_file():
            rec = json.loads(f.read_text())
            old.update({k: v for k, v in rec.items() if k in names and isinstance(v, dict)})
    return old


def evaluate_weights(paths: dict, count: int = 150, seed: int = 0, workers=None,
                     stage1: bool = True, progress: bool = False) -> dict:  # fmt: skip
    """Held-out figures of second-stage weights files ``paths`` (part name -> file) on
    ``count`` camera-size renders per condition (normal, occluded) at the servo's range
    (0.1-0.3 m), seed ``seed + EVAL_OFFSET`` (:func:`keypoint_net.zoom.evaluate`, beside the
    shipped full-frame network with ``stage1``): ``{part: {"steps_total", "normal",
    "occluded"}}``."""
    from keypoint_net import data, pipeline, render, weights, zoom

    out = {}
    for name, path in paths.items():
        w = weights.load(path)
        H, W = w.image_size
        cfg = render.RenderConfig(height=H, width=W, distance=_SERVO_RANGE)
        res = {"steps_total": w.info.get("steps_total"), "file": str(path)}
        w1 = weights.load(name) if stage1 else None
        for cond, occ in (("normal", False), ("occluded", True)):
            ds = pipeline.dataset(name, seed + pipeline.EVAL_OFFSET, count, cfg, occlude=occ,
                                  workers=workers, progress=progress)  # fmt: skip
            res[cond] = zoom.evaluate(w, ds, data.part(name), stage1=w1)
        out[name] = res
    return out


def _parser() -> argparse.ArgumentParser:
    """The command line: what to do (train, install, plot, evaluate) and the run's settings."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="output folder (required unless --install)")
    ap.add_argument("--install", default=None, metavar="DIR",
                    help="instead of training: ship DIR's second stages (weights, checkpoints, "
                    "manifest with the learning curve) into keypoint_net/weights/zoom")  # fmt: skip
    ap.add_argument("--plot-curve", default=None, metavar="PNG",
                    help="instead of training: plot the shipped second stages' learning curve "
                    "(keypoint_net/weights/zoom/manifest.json) into PNG")  # fmt: skip
    ap.add_argument("--evaluation", default=None, metavar="FILE",
                    help="with --install: held-out figures of the run's weights (the "
                    "eval_zoom.json --evaluate wrote) for a run trained with --no-eval")  # fmt: skip
    ap.add_argument("--evaluated-on", default=None, metavar="TEXT",
                    help="with --evaluation: where those figures were measured")  # fmt: skip
    ap.add_argument("--objects", nargs="+", default=None)
    ap.add_argument("--evaluate", nargs="+", default=None, metavar="FILE",
                    help="instead of training: held-out figures of these second-stage weights "
                    "files (PART_zoom.npz), beside the shipped first stage, into --out")  # fmt: skip
    ap.add_argument("--resume", default=None, metavar="DIR0",
                    help="an earlier run's --out (or a folder --install wrote, e.g. "
                    "keypoint_net/weights/zoom): resume from its checkpoints and curve; a part's "
                    "files are looked for in DIR0/PART/, else DIR0")  # fmt: skip
    _add_settings(ap)
    return ap


def _add_settings(ap) -> None:
    """The run's data, crop, network, schedule and budget options."""
    ap.add_argument("--count", type=int, default=4000)
    ap.add_argument("--calib-count", type=int, default=150)
    ap.add_argument("--eval-count", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--size", type=int, default=128, help="crop side, px")
    ap.add_argument("--fill", type=float, default=0.75)
    ap.add_argument("--image", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    ap.add_argument("--distance", type=float, nargs=2, default=(0.1, 0.4))
    ap.add_argument("--budget-s", type=float, default=480.0, help="this run's wall clock, all in")
    ap.add_argument("--total-s", type=float, default=3600.0,
                    help="training seconds of the whole schedule, over all runs")  # fmt: skip
    ap.add_argument("--reserve-s", type=float, default=40.0, help="per part: calib, eval, save")
    ap.add_argument("--compile-s", type=float, default=30.0)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--dtype", default="bfloat16", choices=("float32", "bfloat16"))
    ap.add_argument(
        "--widths",
        type=int,
        nargs=5,
        default=(16, 24, 32, 64, 128),
        help="channels at strides 1-16 (a crop needs less than a full frame)",
    )
    ap.add_argument(
        "--context",
        type=int,
        nargs="+",
        default=(2,),
        help="dilations of the stride-16 blocks (a 128 px crop needs one)",
    )
    ap.add_argument("--stage1", action="store_true",
                    help="also evaluate on the first stage's windows (the shipped weights)")  # fmt: skip
    ap.add_argument("--no-eval", action="store_true",
                    help="skip the held-out evaluation (evaluate the weights elsewhere)")  # fmt: skip
    ap.add_argument("--progress", action="store_true")


def main(argv=None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.plot_curve is not None:
        if args.install is not None:
            ap.error("--plot-curve plots the shipped curve; install with --install first")
        from keypoint_net import closed_loop

        plot_curve(closed_loop.ZOOM_DIR / "manifest.json", args.plot_curve)
        print(f"wrote {args.plot_curve}")
        return 0
    if args.install is not None:
        ev = json.loads(Path(args.evaluation).read_text()) if args.evaluation else None
        for row in install(args.install, args.objects, evaluation=ev,
                           evaluated_on=args.evaluated_on):  # fmt: skip
            print(row)
        return 0
    if args.out is None:
        ap.error("--out is required (or --install DIR)")
    if args.evaluate is not None:
        _evaluate_files(args)
        return 0
    _train(args)
    return 0


def _evaluate_files(args) -> None:
    """``--evaluate FILE ...``: their held-out figures into ``--out/eval_zoom.json``, printed."""
    paths = {Path(f).name.removesuffix("_zoom.npz"): f for f in args.evaluate}
    res = evaluate_weights(paths, args.eval_count, args.seed, args.workers,
                           progress=args.progress)  # fmt: skip
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "eval_zoom.json").write_text(json.dumps(res, indent=1))
    for name, r in res.items():
        for cond in ("normal", "occluded"):
            line = ", ".join(f"{k} {r[cond][k]['median_px']:.2f}/{r[cond][k]['p90_px']:.2f}"
                             for k in ("first_stage", "stage1", "prior", "true"))  # fmt: skip
            print(f"{name} {cond} ({r['steps_total']} steps) median/p90 px: {line}")


@dataclasses.dataclass
class _Run:
    """What every part of one training run shares (:func:`_train`)."""

    args: argparse.Namespace
    out: Path
    prev: Path | None
    old: dict
    cfg: object
    ccfg: object
    zcfg: object
    mcfg: object
    summary: dict

    def dump(self) -> None:
        (self.out / "summary_zoom.json").write_text(json.dumps(self.summary, indent=1, default=str))


def _train(args) -> None:
    """Render every part's sets, then train, calibrate and evaluate each part in turn, its share
    of ``--budget-s`` (the summary written after each)."""
    t_start = time.perf_counter()

    import jax

    from jaxvs import objects
    from keypoint_net import crop, data, pipeline, render, train

    names = args.objects or list(objects.names())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    prev = Path(args.resume) if args.resume else None
    H, W = args.image
    cfg = render.RenderConfig(height=H, width=W, distance=tuple(args.distance))
    eval_cfg = render.RenderConfig(height=H, width=W, distance=_SERVO_RANGE)
    ccfg = crop.CropConfig(size=args.size, fill=args.fill)
    zcfg = train.Zoom(crop=ccfg)
    old = _earlier(prev, names)
    summary: dict = {"device": str(jax.devices()[0].device_kind), "args": vars(args)}
    run = _Run(args, out, prev, old, cfg, ccfg, zcfg, None, summary)

    t = time.perf_counter()
    s = args.seed
    specs = []
    for name in names:
        specs.append(pipeline.spec(name, s, args.count, cfg))
        specs.append(pipeline.spec(name, s + pipeline.CALIB_OFFSET, args.calib_count, cfg))
        for occ in (False, True):
            specs.append(pipeline.spec(name, s + pipeline.EVAL_OFFSET, args.eval_count,
                                       eval_cfg, occ))  # fmt: skip
    todo = [sp for i, sp in enumerate(specs) if not (args.no_eval and i % 4 >= 2)]
    data.generate_many(todo, args.workers, progress=args.progress)
    summary["render_seconds"] = round(time.perf_counter() - t, 1)
    run.mcfg = pipeline.ModelConfig(dtype=args.dtype, widths=tuple(args.widths),
                                    context=tuple(args.context))  # fmt: skip
    run.dump()

    for i, name in enumerate(names):
        t = time.perf_counter()
        left = args.budget_s - (t - t_start)
        seconds_now = left / (len(names) - i) - args.reserve_s - args.compile_s
        _train_part(run, name, specs[4 * i : 4 * i + 4], seconds_now)
    summary["total_seconds"] = round(time.perf_counter() - t_start, 1)
    run.dump()


def _train_part(run: _Run, name: str, specs, seconds_now: float) -> None:
    """Train part ``name`` on its renders ``specs`` (training, calibration, normal and occluded
    evaluation) for ``seconds_now`` (resuming ``--resume``'s checkpoint), write its weights and
    checkpoint, calibrate and evaluate them, and record them in the run's summary."""
    import jax.numpy as jnp

    from keypoint_net import data, pipeline, train, voting, weights, zoom

    args, out, prev, old, s = run.args, run.out, run.prev, run.old, run.args.seed
    t = time.perf_counter()
    obj = data.part(name)
    ds = data.load(specs[0].out)
    tc = train.TrainConfig(steps=10**8, batch_size=args.batch, lr=args.lr, seed=s,
                           log_every=50, ckpt_every=10**9, seconds=args.total_s,
                           zoom=run.zcfg)  # fmt: skip
    run_dir = pipeline.cache_dir() / "runs" / f"{name}_zoom"
    shutil.rmtree(run_dir, ignore_errors=True)
    where = None if prev is None else (prev / name if (prev / name).is_dir() else prev)
    ckpt = None if where is None else where / f"{name}.ckpt"
    resume = ckpt if ckpt is not None and ckpt.is_file() else None
    # The checkpoint holds the optimiser and clock; the parameters are the weights file's.
    init = weights.load(where / f"{name}_zoom.npz").params if resume else None
    wins = zoom.true_windows(ds.T_co, obj, ds.K)
    mcfg_n = dataclasses.replace(run.mcfg, n_keypoints=int(ds.keypoints.shape[1]))
    # This run's share: stop when it is spent (the schedule spans --total-s over all runs).
    params, history = train.train(
        ds, run_dir, tc, mcfg_n, progress=args.progress, max_seconds=max(seconds_now, 5.0),
        windows=wins, resume_from=resume, init_params=init,
    )  # fmt: skip
    like = train.init_state(params, train.make_optimizer(tc))
    state, _ = train.load_checkpoint(run_dir / "checkpoint.msgpack", like)
    steps_total = int(state.step)
    cal = data.load(specs[1].out)  # calibration: crops from a tracking filter's predictions
    info = _record(run, name, obj, ds, state, steps_total)
    mfloat = dataclasses.replace(mcfg_n, dtype="float32")
    H, W = args.image
    raw = weights.Weights(params, mfloat, voting.DEFAULT, 1.0, ds.K, (H, W), info)
    path = out / f"{name}_zoom.npz"
    # The parameters reach the disk first (uncalibrated), then the checkpoint that needs
    # them: a run cut short between the two still leaves a pair the next run resumes.
    weights.save(path, params, mfloat, raw.vote_cfg, 1.0, ds.K, (H, W),
                 {**info, "calibrated": False})  # fmt: skip
    train.save_checkpoint(out / f"{name}.ckpt", state, train.run_record(tc, s), jnp.bfloat16,
                          with_params=False)  # fmt: skip
    scale = _calibrate(raw, cal, obj, run.ccfg, s, info)
    weights.save(path, params, mfloat, raw.vote_cfg, scale, ds.K, (H, W), info)
    w = weights.load(path)
    res = _evaluate_part(run, name, w, obj, specs[2:])
    curve = list(old.get(name, {}).get("curve", []))
    curve.append({"steps_total": steps_total, "train_seconds_total": float(state.seconds),
                  **{f"{c}_{src}_median_px": res[c][src]["median_px"]
                     for c in res for src in ("prior", "stage1") if src in res[c]}})  # fmt: skip
    run.summary[name] = {"metrics": res, "cov_scale": w.cov_scale, "info": info, "curve": curve,
                         "seconds": round(time.perf_counter() - t, 1),
                         "resumed_from_steps": None if resume is None else int(
                             old.get(name, {}).get("info", old.get(name, {}))
                             .get("steps_total") or 0)}  # fmt: skip
    run.dump()
    for cond in res:
        r = res[cond]["prior"]
        print(f"{name} {cond} (prior windows): median {r['median_px']:.2f} px, p90 "
              f"{r['p90_px']:.2f}, gross {100 * r['gross_rate']:.1f} %, cov95 "
              f"{100 * r['coverage95']:.1f} %, steps {steps_total}", flush=True)  # fmt: skip


def _record(run: _Run, name: str, obj, ds, state, steps_total: int) -> dict:
    """The weights' ``info`` of part ``name`` after training: the part's keypoints, the data,
    the schedule and clock, the device, the crop and the renders."""
    import numpy as np

    from keypoint_net import pipeline

    args, s, ccfg, zcfg, cfg = run.args, run.args.seed, run.ccfg, run.zcfg, run.cfg
    return {"object": name, "keypoints": np.asarray(obj.keypoints).tolist(),
            "data_seed": s, "n_train": len(ds), "steps": steps_total,
            "steps_total": steps_total, "train_seconds_total": float(state.seconds),
            "batch_size": args.batch, "lr": args.lr, "calib_seed": s + pipeline.CALIB_OFFSET,
            "calib_count": args.calib_count, "device": run.summary["device"],
            "zoom": {"crop": dataclasses.asdict(ccfg),
                     "sigma_centre": zcfg.sigma_centre, "sigma_scale": zcfg.sigma_scale,
                     "total_s": args.total_s},
            "render": {**dataclasses.asdict(cfg), "distance": list(cfg.distance)}}  # fmt: skip


def _calibrate(raw, cal, obj, ccfg, seed: int, info: dict) -> float:
    """The covariance scale of the uncalibrated weights ``raw`` on crops from a tracking
    filter's predictions of the held-out renders ``cal`` (1.0, and ``info["calibrated"]``
    False, where nothing was detected)."""
    import jax
    import numpy as np

    from keypoint_net import calibrate, zoom

    key = jax.random.PRNGKey(seed + 1)
    wins_c = zoom.windows_from_poses(zoom.perturbed_poses(key, cal.T_co), obj, cal.K, ccfg)
    kps = zoom.predict(raw, cal.rgb, wins_c, cov_scale=1.0)
    eye = np.eye(2) * raw.vote_cfg.min_var
    try:
        scale = calibrate.fit_scale(kps.uv, kps.cov - eye, cal.keypoints, kps.ok,
                                    raw.vote_cfg.min_var)  # fmt: skip
        info["calibrated"] = True
    except ValueError:
        scale, info["calibrated"] = 1.0, False
    return scale


def _evaluate_part(run: _Run, name: str, w, obj, specs) -> dict:
    """Held-out figures of the calibrated weights ``w`` on the normal and occluded renders
    ``specs`` (beside the shipped first stage with ``--stage1``); ``{}`` with ``--no-eval``."""
    from keypoint_net import data, weights, zoom

    H, W = run.args.image
    stage1 = weights.load(name) if run.args.stage1 else None
    if stage1 is not None and (H % stage1.image_size[0] or W % stage1.image_size[1]):
        stage1 = None  # the first stage sees an integer fraction of the camera image
    res = {}
    for cond, spec in (("normal", specs[0]), ("occluded", specs[1])):
        if not run.args.no_eval:
            res[cond] = zoom.evaluate(w, data.load(spec.out), obj, stage1=stage1)
    return res


if __name__ == "__main__":
    raise SystemExit(main())
