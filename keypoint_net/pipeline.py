"""The whole recipe for one part: render, train, calibrate, save weights, evaluate.

Seeds: training renders use ``seed``; calibration renders ``seed + CALIB_OFFSET``; evaluation
renders ``seed + EVAL_OFFSET`` (never used for training or calibration).

A user's part (``mesh``: its CAD file, or a :class:`jaxvs.objects.UserPart` with the load options)
has its cached datasets and default training run keyed by :func:`part_key`, a digest of the
resolved file path, the options and the file's bytes: changing any of them renders anew.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from keypoint_net import calibrate, data, evaluate, model, render, train, voting, weights
from keypoint_net.model import ModelConfig
from keypoint_net.voting import VotingConfig

if TYPE_CHECKING:
    from jaxvs.objects import UserPart

__all__ = ["CALIB_OFFSET", "EVAL_OFFSET", "cache_dir", "dataset", "part_key", "spec",
           "train_object", "eval_object"]  # fmt: skip

CALIB_OFFSET = 10_000
EVAL_OFFSET = 20_000


def cache_dir() -> Path:
    """The renders' and runs' folder: ``$JAXVS_CACHE_DIR/keypoints`` (:mod:`jaxvs.cache`)."""
    from jaxvs import cache

    return cache.path("keypoints")


def _user_part(mesh):
    """``mesh`` (None, a path or a UserPart) as a UserPart with a resolved path, or None."""
    from jaxvs import objects

    part = objects.user_part(mesh)
    return None if part is None else part.resolved()  # one dataset, however the path is written


def part_key(mesh) -> str:
    """A short digest of a user's part: resolved path, load options and the file's content."""
    part = _user_part(mesh)
    h = hashlib.sha256(json.dumps(part.to_json(), sort_keys=True).encode())
    with open(part.path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:12]


def spec(name, seed, count, cfg, occlude=None, root=None, mesh=None) -> data.Spec:
    """The cache's dataset specification for these settings (a user's part: :func:`part_key`
    in the folder name, so a dataset of another file, content or options is never reused)."""
    tag = {None: "mix", True: "occ", False: "clear"}[occlude]
    part = _user_part(mesh)
    root = cache_dir() / "data" if root is None else Path(root)
    path = root / f"{name}_s{seed}_n{count}_{cfg.height}x{cfg.width}_{tag}"
    if part is not None:
        path = path.with_name(f"{path.name}_{part_key(part)}")
    return data.Spec(path, name, count, seed, cfg, occlude, mesh=part)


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
    mesh: str | Path | UserPart | None = None,
    init_from: str | Path | None = None,
) -> Path:
    """Train part ``name`` and write its weights file (calibrated); return the file's path.

    ``mesh``: a user's part named ``name`` instead of a built-in one: its CAD file (the default
    :func:`jaxvs.objects.load` options) or a :class:`jaxvs.objects.UserPart` (units, keypoint
    count, symmetry). The file, its options and the model keypoints are stored in the weights
    (:func:`keypoint_net.weights.object_model` rebuilds the part from them). With ``data_dir``,
    the part is the dataset's (``mesh``, if given, must be the same). The network's keypoint
    count is the dataset's (``model_cfg.n_keypoints`` is set to it). ``model_cfg.dtype`` is the
    training compute dtype (``"bfloat16"`` for a GPU); calibration and the saved
    weights use float32 compute, as inference does.

    ``init_from``: a weights file (or a built-in part's name: its shipped file) to train further
    instead of from a random initialisation (:func:`keypoint_net.train.train`'s
    ``init_params``; a fresh optimiser and schedule). It must be this part's, with the same
    keypoints; the network's architecture (widths, context) is the file's, and ``model_cfg``
    may only differ from it in ``dtype`` (or keep :data:`keypoint_net.model.DEFAULT`'s).
    The new file's ``info`` records the start (``init_from``) and ``steps_total``, the steps
    of the whole chain of runs.

    Raises:
      ValueError: ``init_from`` is another part's, or another architecture than ``model_cfg``.
    """
    part = _user_part(mesh)
    init = None if init_from is None else weights.load(init_from)
    owner = None if init is None else init.info.get("object")
    if owner is not None and owner != name:  # before any rendering
        raise ValueError(f"init_from={init_from!s} holds weights of part {owner!r}, not {name!r}")
    if init is not None:
        model_cfg = _init_model_cfg(init, init_from, model_cfg)
    if data_dir is not None:
        ds = data.load(data_dir)
        if ds.meta["object"] != name:
            raise ValueError(f"data_dir={data_dir} holds renders of {ds.meta['object']!r}")
        recorded = _user_part(data.mesh_of(ds.meta))
        if mesh is not None and recorded != part:
            raise ValueError(f"data_dir={data_dir} holds renders of {recorded}, not of mesh={part}")
        part = recorded
        seed = int(ds.meta["seed"])
        rc = ds.meta["render"]
        render_cfg = render.RenderConfig.from_dict(rc)
    else:
        ds = dataset(name, seed, count, render_cfg, workers=workers, progress=progress,
                     mesh=part)  # fmt: skip
    obj = data.part(name, part)
    if init is not None:
        weights.check_keypoints(init, obj.keypoints, f"part {name!r}")
    n_kp = int(ds.keypoints.shape[1])
    if n_kp != len(obj.keypoints):
        raise ValueError(
            f"the dataset has {n_kp} keypoints but part {name!r} has {len(obj.keypoints)}"
        )
    if model_cfg.n_keypoints not in (n_kp, model.DEFAULT.n_keypoints):
        raise ValueError(
            f"model_cfg.n_keypoints={model_cfg.n_keypoints} but the part has {n_kp} keypoints"
        )
    model_cfg = dataclasses.replace(model_cfg, n_keypoints=n_kp)
    tc = train_cfg or train.TrainConfig(steps=steps, seed=seed)
    run = name if part is None else f"{name}_{part_key(part)}"  # another part: another run
    out = cache_dir() / "runs" / run if out is None else Path(out)
    t0 = time.perf_counter()
    params, history = train.train(ds, out, tc, model_cfg, progress=progress,
                                  max_seconds=max_seconds,
                                  init_params=None if init is None else init.params)  # fmt: skip
    seconds = time.perf_counter() - t0
    done_steps = int(history[-1][0]) if history else tc.steps
    cal = dataset(name, seed + CALIB_OFFSET, calib_count, render_cfg, workers=workers,
                  progress=progress, mesh=part)  # fmt: skip
    model_cfg = dataclasses.replace(model_cfg, dtype="float32")
    raw = weights.Weights(params, model_cfg, vote_cfg, 1.0, ds.K, ds.rgb.shape[1:3], {})
    scale, calibrated = _calibrate(raw, cal)
    info = {
        "object": name,
        "mesh": None if part is None else part.path,
        **({} if part is None else {"mesh_options": part.options()}),
        "keypoints": np.asarray(obj.keypoints, np.float64).tolist(),
        "data_seed": seed,
        "n_train": len(ds),
        "steps": done_steps,
        "steps_total": done_steps + (0 if init is None else _steps_total(init.info)),
        **({} if init is None else {"init_from": _init_record(init_from, init.info)}),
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


def _calibrate(raw: weights.Weights, cal: data.Dataset) -> tuple[float, bool]:
    """The covariance scale of the uncalibrated weights ``raw`` on the held-out renders ``cal``
    (:func:`keypoint_net.calibrate.fit_scale`) and whether it was fitted: 1.0 and False where
    nothing was detected (an untrained network: the raw spread is left)."""
    vote_cfg = raw.vote_cfg
    kps = evaluate.predict(raw, cal.rgb, cov_scale=1.0)
    eye = np.eye(2) * vote_cfg.min_var
    try:
        scale = calibrate.fit_scale(
            kps.uv, kps.cov - eye, cal.keypoints, kps.ok, vote_cfg.min_var
        )  # fmt: skip
        calibrated = True
    except ValueError:  # nothing detected (an untrained network): leave the raw spread
        scale, calibrated = 1.0, False
    return scale, calibrated


def _steps_total(info: dict) -> int:
    """Optimiser steps behind a weights file, its own and those of the files it started from."""
    return int(info.get("steps_total", info.get("steps") or 0))


def _init_record(init_from, info: dict) -> dict:
    """What a run started from: the file (name and the first 16 hex digits of its SHA-256), its
    steps and data, so that a chain of runs is traceable."""
    path = weights.resolve(init_from)
    keys = ("steps", "train_seconds", "data_seed", "n_train", "device")
    rec = {k: info[k] for k in keys if k in info}
    sha = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    return {"file": path.name, "sha256": sha, **rec, "steps_total": _steps_total(info)}


def _init_model_cfg(init, init_from, model_cfg) -> ModelConfig:
    """``model_cfg`` with ``init``'s architecture (before any rendering; the keypoint count is
    checked against the part's by ``weights.check_keypoints``), or a ValueError where the widths
    or context blocks conflict."""
    arch = ("widths", "context")
    mine = {k: getattr(model_cfg, k) for k in arch}
    theirs = {k: getattr(init.model_cfg, k) for k in arch}
    default = {k: getattr(model.DEFAULT, k) for k in arch}
    if mine not in (theirs, default):
        raise ValueError(
            f"init_from={init_from!s} is a network with {theirs}, but model_cfg asks for {mine}; "
            "leave model_cfg's architecture at its default to train the file's"
        )
    return dataclasses.replace(init.model_cfg, dtype=model_cfg.dtype)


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
    """Metrics of part ``name``'s weights on held-out renders, normal and occluded.

    The part is the one the weights were trained for (:func:`keypoint_net.weights.object_model`:
    for a user's part, its recorded file and load options); a symmetric part is scored by ADD-S.
    """
    w = weights.load(name if weights_path is None else weights_path)
    mesh = data.mesh_of(w.info)
    obj = weights.object_model(w, name)
    rc = w.info.get("render")
    cfg = render.RenderConfig.from_dict(rc) if rc else None
    cfg = cfg or render.RenderConfig()
    seed = int(w.info.get("data_seed", 0)) + EVAL_OFFSET if seed is None else int(seed)
    out = {"eval_seed": seed, "count": count}
    for cond, occ in (("normal", False), ("occluded", True)):
        ds = dataset(name, seed, count, cfg, occlude=occ, workers=workers, progress=progress,
                     mesh=mesh)  # fmt: skip
        out[cond] = evaluate.evaluate(w, ds, obj)
    return out
