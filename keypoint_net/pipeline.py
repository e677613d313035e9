"""The whole recipe for one part: render, train, calibrate, save weights, evaluate.

Seeds: training renders use ``seed``; calibration renders ``seed + CALIB_OFFSET``; evaluation
renders ``seed + EVAL_OFFSET`` (never used for training or calibration).
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from keypoint_net import calibrate, data, evaluate, model, render, train, voting, weights
from keypoint_net.model import ModelConfig
from keypoint_net.voting import VotingConfig

__all__ = ["CALIB_OFFSET", "EVAL_OFFSET", "cache_dir", "dataset", "train_object", "eval_object"]

CALIB_OFFSET = 10_000
EVAL_OFFSET = 20_000


def cache_dir() -> Path:
    """``$JAXVS_KEYPOINT_CACHE`` or ``~/.cache/jaxvs/keypoints``."""
    default = Path.home() / ".cache" / "jaxvs" / "keypoints"
    return Path(os.environ.get("JAXVS_KEYPOINT_CACHE", default))


def spec(name, seed, count, cfg, occlude=None, root=None, mesh=None) -> data.Spec:
    """The cache's dataset specification for these settings."""
    tag = {None: "mix", True: "occ", False: "clear"}[occlude]
    mesh = None if mesh is None else str(Path(mesh).resolve())  # one dataset, however named
    root = cache_dir() / "data" if root is None else Path(root)
    path = root / f"{name}_s{seed}_n{count}_{cfg.height}x{cfg.width}_{tag}"
    return data.Spec(path, name, count, seed, cfg, occlude, mesh=mesh)


def dataset(
    name, seed, count, cfg, root=None, occlude=None, workers=None, progress=True, mesh=None
):  # fmt: skip
    """Render (or reuse, resuming) and load a dataset in the cache."""
    s = spec(name, seed, count, cfg, occlude, root, mesh)
    data.generate_many([s], workers, progress)
    return data.load(s.out)


def train_object(
    name: str,
    *,
    steps: int = 2000,
    count: int = 2000,
    seed: int = 0,
    data_dir: str | Path | None = None,
    out: str | Path | None = None,
    weights_path: str | Path | None = None,
    render_cfg: render.RenderConfig = render.DEFAULT,
    model_cfg: ModelConfig = model.DEFAULT,
    vote_cfg: VotingConfig = voting.DEFAULT,
    train_cfg: train.TrainConfig | None = None,
    calib_count: int = 100,
    workers: int | None = None,
    max_seconds: float | None = None,
    progress: bool = True,
    mesh: str | Path | None = None,
) -> Path:
    """Train part ``name`` and write its weights file (calibrated); return the file's path.

    ``mesh``: a user's CAD file (:func:`jaxvs.objects.load`) named ``name``, instead of a
    built-in part; its path is stored in the weights for evaluation. ``model_cfg.dtype`` is the
    training compute dtype (``"bfloat16"`` halves a GPU step); calibration and the saved
    weights use float32 compute, as inference does.
    """
    mesh = None if mesh is None else str(Path(mesh).resolve())
    if data_dir is not None:
        ds = data.load(data_dir)
        if ds.meta["object"] != name:
            raise ValueError(f"data_dir={data_dir} holds renders of {ds.meta['object']!r}")
        seed = int(ds.meta["seed"])
        rc = ds.meta["render"]
        render_cfg = render.RenderConfig(**{**rc, "distance": tuple(rc["distance"])})
    else:
        ds = dataset(name, seed, count, render_cfg, workers=workers, progress=progress,
                     mesh=mesh)  # fmt: skip
    tc = train_cfg or train.TrainConfig(steps=steps, seed=seed)
    out = cache_dir() / "runs" / name if out is None else Path(out)
    t0 = time.perf_counter()
    params, history = train.train(ds, out, tc, model_cfg, progress=progress,
                                  max_seconds=max_seconds)  # fmt: skip
    seconds = time.perf_counter() - t0
    done_steps = int(history[-1][0]) if history else tc.steps
    cal = dataset(name, seed + CALIB_OFFSET, calib_count, render_cfg, workers=workers,
                  progress=progress, mesh=mesh)  # fmt: skip
    model_cfg = dataclasses.replace(model_cfg, dtype="float32")
    raw = weights.Weights(params, model_cfg, vote_cfg, 1.0, ds.K, ds.rgb.shape[1:3], {})
    kps = evaluate.predict(raw, cal.rgb, cov_scale=1.0)
    eye = np.eye(2) * vote_cfg.min_var
    try:
        scale = calibrate.fit_scale(
            kps.uv, kps.cov - eye, cal.keypoints, kps.ok, vote_cfg.min_var
        )  # fmt: skip
        calibrated = True
    except ValueError:  # nothing detected (an untrained network): leave the raw spread
        scale, calibrated = 1.0, False
    info = {
        "object": name,
        "mesh": mesh,
        "data_seed": seed,
        "n_train": len(ds),
        "steps": done_steps,
        "batch_size": tc.batch_size,
        "lr": tc.lr,
        "train_seconds": round(seconds, 1),
        "final_loss": history[-1][1] if history else None,
        "calib_seed": seed + CALIB_OFFSET,
        "calib_count": calib_count,
        "calibrated": calibrated,
        "crop": list(tc.crop) if tc.crop else None,
        "device": _device(),
        "render": {**dataclasses.asdict(render_cfg), "distance": list(render_cfg.distance)},
    }
    path = weights.WEIGHTS_DIR / f"{name}.npz" if weights_path is None else Path(weights_path)
    weights.save(path, params, model_cfg, vote_cfg, scale, ds.K, ds.rgb.shape[1:3], info)
    return path


def _device() -> str:
    import jax

    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


def eval_object(
    name: str,
    weights_path: str | Path | None = None,
    count: int = 100,
    seed: int | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> dict:
    """Metrics of part ``name``'s weights on held-out renders, normal and occluded."""
    w = weights.load(name if weights_path is None else weights_path)
    mesh = w.info.get("mesh")
    obj = data.part(name, mesh)
    rc = w.info.get("render")
    cfg = render.RenderConfig(**{**rc, "distance": tuple(rc["distance"])}) if rc else None
    cfg = cfg or render.RenderConfig()
    seed = int(w.info.get("data_seed", 0)) + EVAL_OFFSET if seed is None else int(seed)
    out = {"eval_seed": seed, "count": count}
    for cond, occ in (("normal", False), ("occluded", True)):
        ds = dataset(name, seed, count, cfg, occlude=occ, workers=workers, progress=progress,
                     mesh=mesh)  # fmt: skip
        out[cond] = evaluate.evaluate(w, ds, obj)
    return out
