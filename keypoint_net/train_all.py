"""Train, calibrate and evaluate several parts in one go (the recipe behind the shipped weights).

``python -m keypoint_net.train_all --out DIR [--objects gear pipe ...] [--budget-s 520]``

Renders every part's training, calibration and evaluation sets first (all CPU cores), then
spreads the remaining wall-clock budget over the parts: each trains for its share of seconds
with the learning-rate schedule on the clock (``TrainConfig.seconds``), so the budget holds
however fast the steps turn out (several such processes can share one GPU). After each part
it writes ``DIR/<part>.npz`` (weights) and updates ``DIR/summary.json`` (``--summary``) with
the evaluation metrics and the loss log, so an interrupted run still leaves finished parts
behind. ``--install DIR`` ships a finished run (:func:`install`).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="output folder (required unless --install)")
    ap.add_argument(
        "--install",
        default=None,
        metavar="DIR",
        help="instead of training: copy DIR/<part>.npz into keypoint_net/weights and record "
        "DIR/summary*.json's training and evaluation in the manifest; print the shipped-weights table rows",
    )
    ap.add_argument("--objects", nargs="+", default=None)
    ap.add_argument("--summary", default="summary.json", help="file name under --out")
    ap.add_argument("--count", type=int, default=3000)
    ap.add_argument("--calib-count", type=int, default=150)
    ap.add_argument("--eval-count", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--crop", type=int, nargs=2, default=(160, 192))
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--steps", type=int, default=None, help="fixed steps (default: the budget)")
    ap.add_argument("--budget-s", type=float, default=520.0, help="wall-clock budget, all in")
    ap.add_argument("--reserve-s", type=float, default=25.0, help="per part: calib, eval, save")
    ap.add_argument(
        "--compile-s",
        type=float,
        default=10.0,
        help="per part: compiling the training step (not on the training clock; on a GPU, "
        "with autotuning and several processes, allow 45 or more)",
    )
    ap.add_argument(
        "--progress", action="store_true", help="progress bars of training and calibration"
    )
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--widths", type=int, nargs=5, default=None,
                    help="network channels at strides 1-16 (default: ModelConfig's)")  # fmt: skip
    ap.add_argument("--context", type=int, nargs="+", default=None,
                    help="dilations of the stride-16 context blocks (default: ModelConfig's)")  # fmt: skip
    ap.add_argument(
        "--init-from",
        default=None,
        metavar="DIR",
        help="train further from DIR/<part>.npz ('shipped': keypoint_net/weights) instead of "
        "a random initialisation; the network's architecture is the file's (--widths and "
        "--context must match it or be left out)",
    )
    ap.add_argument(
        "--dtype",
        default="float32",
        choices=("float32", "bfloat16"),
        help="training compute dtype (weights are float32 either way)",
    )
    return ap


def main(argv=None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.install is not None:
        for row in install(args.install, args.objects):
            print(row)
        return 0
    if args.out is None:
        ap.error("--out is required (or --install DIR)")
    t_start = time.perf_counter()

    import jax

    from jaxvs import objects
    from keypoint_net import pipeline, render

    names = args.objects or list(objects.names())
    init_dir = _init_dir(ap, args, names)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict = {"device": str(jax.devices()[0].device_kind), "args": vars(args)}

    def dump():
        (out / args.summary).write_text(json.dumps(summary, indent=1, default=str))

    _render(args, names, render.RenderConfig(), summary)
    crop = tuple(args.crop) if args.crop else None
    arch = {k: tuple(v) for k, v in (("widths", args.widths), ("context", args.context)) if v}
    mcfg = pipeline.ModelConfig(dtype=args.dtype, **arch)
    summary["steps"] = args.steps
    dump()
    for i, name in enumerate(names):
        seconds = _share(args, name, len(names) - i, time.perf_counter() - t_start)
        init = None if init_dir is None else init_dir / f"{name}.npz"
        summary[name] = _train_part(args, name, seconds, crop, mcfg, init, out)
        dump()
        for cond in ("normal", "occluded"):
            r = summary[name]["metrics"][cond]
            print(f"{name} {cond}: ADD-0.1d {r['add_01d']:.3f} proj5 {r['proj2d_5px']:.3f} "
                  f"kp {r['kp_err_px']:.2f}px cov95 {r['coverage95']:.3f}", flush=True)  # fmt: skip
    summary["total_seconds"] = time.perf_counter() - t_start
    dump()
    return 0


def _init_dir(ap, args, names) -> Path | None:
    """The folder of ``--init-from`` (exits with a usage error, before any rendering, where a
    part's file is missing), or None."""
    from keypoint_net import weights

    if args.init_from is None:
        return None
    init_dir = weights.WEIGHTS_DIR if args.init_from == "shipped" else Path(args.init_from)
    missing = [n for n in names if not (init_dir / f"{n}.npz").is_file()]
    if missing:  # before any rendering
        ap.error(
            f"--init-from {args.init_from}: no {', '.join(m + '.npz' for m in missing)} in {init_dir}"
        )
    return init_dir


def _render(args, names, cfg, summary: dict) -> None:
    """Render every part's training, calibration and evaluation sets (all CPU cores) and record
    the time it took in ``summary``."""
    from keypoint_net import data, pipeline

    t = time.perf_counter()
    specs = []
    for name in names:
        s = args.seed
        specs.append(pipeline.spec(name, s, args.count, cfg))
        specs.append(pipeline.spec(name, s + pipeline.CALIB_OFFSET, args.calib_count, cfg))
        for occ in (False, True):
            specs.append(pipeline.spec(name, s + pipeline.EVAL_OFFSET, args.eval_count, cfg, occ))
    data.generate_many(specs, args.workers, progress=True)
    n_rendered = len(names) * (args.count + args.calib_count + 2 * args.eval_count)
    summary["render_seconds"] = time.perf_counter() - t
    summary["render_fps"] = n_rendered / summary["render_seconds"]


def _share(args, name: str, parts_left: int, elapsed: float) -> float | None:
    """Training seconds of the next part: the budget left, shared by the ``parts_left`` parts
    still to train, less the per-part reserves (at least 5 s); None with ``--steps``."""
    if args.steps is not None:
        return None
    left = args.budget_s - elapsed
    seconds = left / parts_left - args.reserve_s - args.compile_s
    if seconds < 5.0:
        print(f"{name}: WARNING: only {seconds:.0f} s of the budget left for training; "
              "training 5 s", flush=True)  # fmt: skip
        seconds = 5.0
    return seconds


def _train_part(args, name: str, seconds, crop, mcfg, init_from, out: Path) -> dict:
    """Train and calibrate part ``name`` into ``out/NAME.npz`` and evaluate it on held-out
    renders; return its summary entry (metrics, covariance scale, the weights' record, seconds,
    loss log)."""
    from keypoint_net import pipeline, train, weights

    t = time.perf_counter()
    print(f"{name}: training for {seconds} s" if seconds else f"{name}: training", flush=True)
    tc = train.TrainConfig(steps=args.steps or 10**7, batch_size=args.batch, lr=args.lr,
                           seed=args.seed, crop=crop, log_every=50, ckpt_every=10**9,
                           seconds=seconds)  # fmt: skip
    run_dir = pipeline.cache_dir() / "runs" / name
    shutil.rmtree(run_dir, ignore_errors=True)
    path = pipeline.train_object(
        name, count=args.count, seed=args.seed, train_cfg=tc, out=run_dir,
        weights_path=out / f"{name}.npz", calib_count=args.calib_count,
        workers=args.workers, progress=args.progress, model_cfg=mcfg, init_from=init_from,
    )  # fmt: skip
    loss_log = (run_dir / "loss_log.csv").read_text()
    rows = loss_log.strip().splitlines()
    last = rows[-1] if len(rows) > 1 else "none (fewer steps than one log interval)"
    print(f"{name}: trained and calibrated after {time.perf_counter() - t:.0f} s "
          f"(last loss-log row: {last})", flush=True)  # fmt: skip
    res = pipeline.eval_object(name, path, args.eval_count, workers=args.workers,
                               progress=False)  # fmt: skip
    w = weights.load(path)
    return {"metrics": res, "cov_scale": w.cov_scale, "info": w.info,
            "seconds": time.perf_counter() - t, "loss_log": loss_log}  # fmt: skip


def install(src, names=None, directory=None) -> list[str]:
    """Copy the weights a run wrote into ``src`` into the shipped folder (``directory``, default
    :data:`keypoint_net.weights.WEIGHTS_DIR`) and merge each part's record (training settings,
    device, the run's held-out metrics) into the manifest; return the rows of the shipped-weights
    table (docs/keypoint-network.md).

    ``names``: the parts to install (default: every part with a summary entry and a file).

    Raises:
      FileNotFoundError: a named part has no weights file or no summary entry in ``src``.
    """
    from keypoint_net import weights

    src = Path(src)
    directory = weights.WEIGHTS_DIR if directory is None else Path(directory)
    found: dict = {}
    for f in sorted(src.glob("summary*.json")):
        summ = json.loads(f.read_text())
        for k, v in summ.items():
            if isinstance(v, dict) and "metrics" in v:
                found[k] = (v, summ.get("args", {}))
    names = [n for n in found if (src / f"{n}.npz").exists()] if names is None else names
    rows = []
    for name in names:
        if name not in found or not (src / f"{name}.npz").exists():
            raise FileNotFoundError(f"{src} has no weights file and summary entry for {name!r}")
        rec, args = found[name]
        w = weights.load(src / f"{name}.npz")  # checks the file
        info = rec["info"]
        directory.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src / f"{name}.npz", directory / f"{name}.npz")
        flags = " ".join(
            f"--{k.replace('_', '-')}"
            + ("" if v is True else f" {' '.join(map(str, v)) if isinstance(v, list) else v}")
            for k, v in args.items()
            if v is not None
            and v is not False
            and k not in ("out", "objects", "summary", "install", "workers", "progress")
        )
        entry = {
            "file": f"{name}.npz",
            **{k: info.get(k) for k in ("data_seed", "steps", "n_train", "batch_size", "lr")},
            "steps_total": info.get("steps_total", info.get("steps")),
            "init_from": info.get("init_from"),  # None replaces an earlier file's record
            **{k: info.get(k) for k in ("train_seconds", "crop", "calib_count")},
            "device": info.get("device", "unknown"),
            "model": {"widths": list(w.model_cfg.widths), "context": list(w.model_cfg.context)},
            "cov_scale": w.cov_scale,
            "metrics": rec["metrics"],
            "command": f"python -m keypoint_net.train_all --objects {name} {flags}",
            # On the clock (--budget-s) the steps depend on the machine: "steps" is what ran.
        }
        weights.update_manifest(name, entry, directory)
        steps = info.get("steps")
        if entry["init_from"] is not None:  # the chain's steps, and this run's
            steps = f"{entry['steps_total']} ({steps} from {entry['init_from']['file']})"
        for cond in ("normal", "occluded"):
            r = rec["metrics"][cond]
            rows.append(
                f"| {name} | {steps} ({entry['device'].split(':')[-1]}) | {cond} "
                f"({r['n_images']}) | {100 * r['add_01d']:.1f} % | {100 * r['proj2d_5px']:.1f} % "
                f"| {r['kp_err_px']:.1f} / {r['kp_err_median_px']:.1f} | "
                f"{100 * r['coverage95']:.1f} % | {100 * r['detect_rate']:.0f} % |"
            )
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
