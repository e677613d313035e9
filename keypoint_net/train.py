"""Training: PVNet's losses, optax Adam with warm-up and cosine decay, checkpoints and a loss log.

Loss (PVNet): per pixel of the true visible mask, smooth-L1 (beta 1) between the predicted
vectors and the unit vectors to the true keypoints, averaged over mask pixels and the 2K
channels; plus the binary cross-entropy of the mask logits over all pixels.

The dataset sits on the device as uint8 and batches are drawn inside the jitted step, so a step
is one XLA call. A batch is whole images, random crops of them (``TrainConfig.crop``) or
zoom-in crops around the part (``TrainConfig.zoom``, :class:`Zoom`: the second stage).
``train`` writes into ``out``: ``checkpoint.msgpack`` (parameters, optimiser state, step,
training clock and the run's record, every ``ckpt_every`` steps and at the end; a later call
with the same ``out`` resumes from it) and ``loss_log.csv`` (step, loss, seg, vec, lr,
seconds). :func:`save_checkpoint` and :func:`load_checkpoint` carry a run to another machine
(half precision, optionally without the parameters that the weights file beside it holds).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
import time
from pathlib import Path
from typing import NamedTuple

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax

from keypoint_net import _checks
from keypoint_net import crop as _crop
from keypoint_net import model as _model
from keypoint_net._io import atomic_write

__all__ = [
    "Zoom",
    "TrainConfig",
    "TrainState",
    "init_state",
    "learning_rate",
    "loss_fn",
    "make_step",
    "zoom_crops",
    "run_record",
    "save_checkpoint",
    "load_checkpoint",
    "train",
]


@dataclasses.dataclass(frozen=True)
class Zoom:
    """Training on zoom-in crops (the second stage, :mod:`keypoint_net.crop`): each sample is
    cropped around the part's true window (its projected centre and image radius), jittered as
    a filter's prediction or a first stage's detection would place it, and resampled to
    ``crop.size`` square.

    Attributes:
      crop: the :class:`keypoint_net.crop.CropConfig` (size, fill, pyramid levels).
      sigma_centre: standard deviation of the window's centre shift, per axis, as a share of
        the part's image radius.
      sigma_scale: standard deviation of the window's log-scale.
    """

    crop: _crop.CropConfig = _crop.CropConfig()
    sigma_centre: float = 0.1
    sigma_scale: float = 0.15

    def __post_init__(self):
        if not isinstance(self.crop, _crop.CropConfig):
            raise ValueError(f"crop must be a CropConfig, got {type(self.crop).__name__}")
        _checks.real(self.sigma_centre, "sigma_centre", 0.0)
        _checks.real(self.sigma_scale, "sigma_scale", 0.0)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training settings.

    Attributes:
      steps: optimiser steps in total (a resumed run continues up to this count).
      batch_size: images per step.
      lr: peak learning rate (after ``warmup`` steps; cosine decay to ``lr * final_lr_ratio``).
      seg_weight: weight of the segmentation loss.
      seg_balance: class-balanced segmentation loss (see :func:`loss_fn`).
      seed: initialisation and batch-sampling seed.
      log_every, ckpt_every: steps between loss-log rows and between checkpoints.
      crop: (h, w) random crops (multiples of 16) containing the part's centre keypoint, or
        None for whole images. The network is fully convolutional and the vector targets
        translation-equivariant, so crops train the same function at a fraction of the cost.
      seconds: train for this wall-clock time instead of a step count: the cosine decay runs
        over the elapsed training time (the warm-up still over the first ``warmup`` steps) and
        ``steps`` is only a cap. A budget that holds whatever the step time turns out to be
        (another process sharing the GPU, a slower card); resuming continues the clock.
      zoom: a :class:`Zoom` to train the second stage on crops around the part (the dataset's
        windows: :func:`train`'s ``windows``), or None; not with ``crop``.
    """

    steps: int = 2000
    batch_size: int = 16
    lr: float = 2e-3
    warmup: int = 100
    final_lr_ratio: float = 0.02
    seg_weight: float = 1.0
    seg_balance: bool = True
    weight_decay: float = 1e-5
    seed: int = 0
    log_every: int = 25
    ckpt_every: int = 500
    crop: tuple[int, int] | None = None
    seconds: float | None = None
    zoom: Zoom | None = None

    def __post_init__(self):
        _checks.integer(self.steps, "steps", 0)
        _checks.integer(self.batch_size, "batch_size", 1)
        _checks.real(self.lr, "lr", 0.0)
        _checks.integer(self.warmup, "warmup", 0)
        _checks.real(self.final_lr_ratio, "final_lr_ratio", 0.0, 1.0)
        _checks.real(self.seg_weight, "seg_weight", 0.0)
        if not isinstance(self.seg_balance, bool | np.bool_):
            raise ValueError(f"seg_balance must be True or False, got {self.seg_balance!r}")
        _checks.real(self.weight_decay, "weight_decay", 0.0)
        _checks.integer(self.seed, "seed", 0)
        _checks.integer(self.log_every, "log_every", 1)
        _checks.integer(self.ckpt_every, "ckpt_every", 1)
        if self.crop is not None:
            c, s = self.crop, _model.STRIDE
            if not (isinstance(c, tuple) and len(c) == 2):
                raise ValueError(f"crop must be None or an (h, w) tuple, got {c!r}")
            for i, x in enumerate(c):
                _checks.integer(x, f"crop[{i}]", s)
                if x % s:
                    raise ValueError(f"crop[{i}] must be a multiple of {s} (the stride), got {x}")
        if self.seconds is not None:
            _checks.real(self.seconds, "seconds", 0.0, lo_open=True)
        if self.zoom is not None:
            if not isinstance(self.zoom, Zoom):
                raise ValueError(f"zoom must be None or a Zoom, got {type(self.zoom).__name__}")
            if self.crop is not None:
                raise ValueError("crop and zoom exclude each other: zoom crops around the part")


class TrainState(NamedTuple):
    """Parameters, optimiser state, steps done and training seconds so far (float32)."""

    params: dict
    opt_state: optax.OptState
    step: jax.Array
    seconds: jax.Array


def init_state(params, opt) -> TrainState:
    """A fresh :class:`TrainState` for ``params`` and optimiser ``opt``."""
    return TrainState(
        params, opt.init(params), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.float32)
    )


def target_vectors(kp, h: int, w: int):
    """Unit vectors (B, H, W, K, 2) from each pixel ``(u, v) = (col, row)`` to keypoints (B, K, 2)."""
    yy, xx = jnp.mgrid[0:h, 0:w]
    p = jnp.stack([xx, yy], -1).astype(jnp.float32)  # (H, W, 2)
    v = kp[:, None, None, :, :] - p[None, :, :, None, :]
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), 1e-6)


def loss_fn(
    params, rgb, mask, kp, model_cfg: _model.ModelConfig, seg_weight: float = 1.0,
    seg_balance: bool = True,
):  # fmt: skip
    """PVNet loss of a batch: rgb (B, H, W, 3) uint8, mask (B, H, W) bool, kp (B, K, 2).

    ``seg_balance``: average the cross-entropy over the part's pixels and over the background
    separately and add the halves (the part covers a few % of an image; plain averaging, as
    PVNet does, learns "all background" first and needs many more steps).
    Returns ``(loss, (seg_loss, vec_loss))``.
    """
    out = _model.apply(params, rgb, model_cfg)
    m = mask.astype(jnp.float32)
    ce = optax.sigmoid_binary_cross_entropy(out.seg, m)
    if seg_balance:
        fg = jnp.sum(ce * m) / jnp.maximum(jnp.sum(m), 1.0)
        bg = jnp.sum(ce * (1 - m)) / jnp.maximum(jnp.sum(1 - m), 1.0)
        seg_loss = 0.5 * (fg + bg)
    else:
        seg_loss = jnp.mean(ce)
    b, h, w = mask.shape
    tgt = target_vectors(kp, h, w)
    err = optax.huber_loss(out.vectors, tgt, delta=1.0)  # smooth-L1 with beta 1
    k = kp.shape[1]
    vec_loss = jnp.sum(err * m[..., None, None]) / (jnp.maximum(jnp.sum(m), 1.0) * 2 * k)
    return vec_loss + seg_weight * seg_loss, (seg_loss, vec_loss)


def random_crop(key, rgb, mask, kp, size):
    """Random (h, w) crops of a batch, each containing its last keypoint (the part's centre)
    where the image allows; keypoints are shifted into the crop's pixels."""
    h, w = size
    H, W = rgb.shape[1:3]
    if h > H or w > W:
        raise ValueError(f"crop {size} is larger than the images ({H}, {W})")
    centre = kp[:, -1, :]  # (B, 2) = (u, v)
    u = jax.random.uniform(key, (rgb.shape[0], 2), minval=0.15, maxval=0.85)
    x0 = jnp.clip(jnp.round(centre[:, 0] - u[:, 0] * w), 0, W - w).astype(jnp.int32)
    y0 = jnp.clip(jnp.round(centre[:, 1] - u[:, 1] * h), 0, H - h).astype(jnp.int32)

    def one(img, msk, k, x, y):
        img = jax.lax.dynamic_slice(img, (y, x, jnp.zeros_like(x)), (h, w, 3))
        msk = jax.lax.dynamic_slice(msk, (y, x), (h, w))
        return img, msk, k - jnp.stack([x, y]).astype(k.dtype)

    return jax.vmap(one)(rgb, mask, kp, x0, y0)


def zoom_crops(key, rgb, mask, kp, centre, radius, zoom: Zoom):
    """Jittered zoom-in crops of a batch: ``rgb`` (B, H, W, 3) uint8, ``mask`` (B, H, W) bool,
    ``kp`` (B, K, 2) px, the true windows ``centre`` (B, 2) px and ``radius`` (B,) px; returns
    ``(rgb (B, S, S, 3), mask (B, S, S), kp (B, K, 2))`` in crop pixels (``S = zoom.crop.size``)."""
    cfg = zoom.crop

    def one(k, img, msk, kpi, c, r):
        win = _crop.window(c, r, cfg)
        win = _crop.jitter(k, win, zoom.sigma_centre, zoom.sigma_scale, cfg=cfg)
        return (
            _crop.sample(img, win, cfg),
            _crop.sample_mask(msk, win, cfg),
            _crop.to_crop(kpi, win).astype(kpi.dtype),
        )

    keys = jax.random.split(key, rgb.shape[0])
    return jax.vmap(one)(keys, rgb, mask, kp, centre, radius)


def learning_rate(cfg: TrainConfig, step: int, seconds: float = 0.0) -> float:
    """The learning rate of step ``step`` (0-based) after ``seconds`` of training.

    Linear warm-up from 0 over ``cfg.warmup`` steps, then cosine decay from ``cfg.lr`` to
    ``cfg.lr * cfg.final_lr_ratio``: over the steps after the warm-up, or, with
    ``cfg.seconds``, over the elapsed time (``min(step / warmup, 1)`` times the cosine of
    ``seconds / cfg.seconds``).
    """
    lo, hi = cfg.lr * cfg.final_lr_ratio, cfg.lr
    warm = max(min(cfg.warmup, cfg.steps - 1), 1)
    ramp = min(step / warm, 1.0)
    if cfg.seconds is not None:
        f = min(max(seconds / cfg.seconds, 0.0), 1.0)
    elif step < warm:
        return hi * ramp
    else:
        f = min((step - warm) / max(cfg.steps - warm, 1), 1.0)
    return ramp * (lo + (hi - lo) * 0.5 * (1.0 + math.cos(math.pi * f)))


def make_optimizer(cfg: TrainConfig):
    """Adam(W) at unit learning rate after gradient clipping at norm 1; the step scales the
    update by :func:`learning_rate` (passed in, so the schedule can follow the clock)."""
    return optax.chain(
        optax.clip_by_global_norm(1.0), optax.adamw(1.0, weight_decay=cfg.weight_decay)
    )


# What the compiled step does not depend on (the schedule is an argument; the host loops).
_NOT_IN_STEP = dict(steps=2, lr=0.0, warmup=1, final_lr_ratio=0.0, seed=0, log_every=1,
                    ckpt_every=1, seconds=None)  # fmt: skip


def make_step(cfg: TrainConfig, model_cfg: _model.ModelConfig):
    """A jitted ``step(state, key, rgb, mask, kp, lr, windows=None) -> (state, (loss, seg,
    vec))``.

    ``rgb``, ``mask``, ``kp`` are the whole dataset (N, ...); a batch of ``cfg.batch_size``
    samples is drawn from it with ``key``. With ``cfg.zoom``, ``windows`` is ``(centre (N, 2),
    radius (N,))``, each sample's true window (:func:`zoom_crops`). ``lr`` is this step's learning rate
    (:func:`learning_rate`). ``state.seconds`` passes through (the host keeps the clock).
    Configurations that differ only in their schedule, seed or logging share one step (one
    compile, e.g. for several parts trained for different budgets).
    """
    return _make_step(dataclasses.replace(cfg, **_NOT_IN_STEP), model_cfg)


@functools.cache
def _make_step(cfg: TrainConfig, model_cfg: _model.ModelConfig):
    opt = make_optimizer(cfg)

    @jax.jit
    def step(state: TrainState, key, rgb, mask, kp, lr, windows=None):
        k_idx, k_crop = jax.random.split(key)
        idx = jax.random.randint(k_idx, (cfg.batch_size,), 0, rgb.shape[0])
        x, m, k = rgb[idx], mask[idx], kp[idx]
        if cfg.crop is not None:
            x, m, k = random_crop(k_crop, x, m, k, cfg.crop)
        if cfg.zoom is not None:
            centre, radius = windows
            x, m, k = zoom_crops(k_crop, x, m, k, centre[idx], radius[idx], cfg.zoom)
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        (loss, (seg, vec)), g = grad_fn(
            state.params, x, m, k, model_cfg, cfg.seg_weight, cfg.seg_balance
        )
        updates, opt_state = opt.update(g, state.opt_state, state.params)
        updates = jax.tree_util.tree_map(lambda u: (lr * u).astype(u.dtype), updates)
        params = optax.apply_updates(state.params, updates)
        state = TrainState(params, opt_state, state.step + 1, state.seconds)
        return state, (loss, seg, vec)

    return step, opt


def _check_init(init_params, like):
    """``init_params`` as float32 arrays in ``like``'s tree, or a ValueError saying how they differ."""
    got = jax.tree_util.tree_structure(init_params)
    want = jax.tree_util.tree_structure(like)
    if got != want:
        raise ValueError(
            "init_params is not a parameter tree of this network (another architecture: "
            "widths, context or keypoint count); got a tree with "
            f"{got.num_leaves} arrays, expected {want.num_leaves}"
        )
    paths = jax.tree_util.tree_flatten_with_path(like)[0]
    for (path, a), b in zip(paths, jax.tree_util.tree_leaves(init_params), strict=True):
        if tuple(a.shape) != tuple(jnp.shape(b)):
            raise ValueError(
                f"init_params{jax.tree_util.keystr(path)} has shape {tuple(jnp.shape(b))}, "
                f"expected {tuple(a.shape)} (another architecture or keypoint count)"
            )
    return jax.tree_util.tree_map(lambda a, b: jnp.asarray(b, a.dtype), like, init_params)


# What a checkpoint records of its run besides the state: a resumed run must continue the same
# schedule on the same data and crops (a run of other settings trains another network).
# (``steps`` is a cap a resumed run may raise.)
_RESUME_KEYS = ("batch_size", "lr", "warmup", "final_lr_ratio", "seed", "crop", "seconds",
                "zoom")  # fmt: skip


def run_record(cfg: TrainConfig, data_seed=None) -> dict:
    """What a checkpoint records of its run (:func:`save_checkpoint`): the schedule, seed,
    crops and the data seed; a run resumes only a checkpoint of the same record."""
    d = {k: getattr(cfg, k) for k in _RESUME_KEYS}
    d["crop"] = None if cfg.crop is None else list(cfg.crop)
    if cfg.zoom is not None:
        z = dataclasses.asdict(cfg.zoom)
        d["zoom"] = {**z, "crop": dict(z["crop"])}
    d["data_seed"] = data_seed
    return d


def load_checkpoint(path, like: TrainState, cfg: TrainConfig | None = None, data_seed=None,
                    params=None):  # fmt: skip
    """The training state in the checkpoint file ``path``, cast to ``like``'s structure and
    dtypes (a half-precision export comes back as float32), and the run's record.

    A checkpoint written without its parameters (:func:`save_checkpoint`'s ``with_params``
    False: they are in the weights file saved beside it) takes ``params`` (a tree like
    ``like.params``). One written before the training clock existed (no ``seconds``) resumes
    with the clock at 0; one without a record is not checked against ``cfg``.

    Raises:
      ValueError: the file is not a checkpoint of this network and optimiser, one without
        parameters and no ``params``, or (with ``cfg``) it was written by a run of another
        schedule, seed, crop or data seed (named).
    """
    path = Path(path)
    try:
        raw = flax.serialization.msgpack_restore(path.read_bytes())
        meta = raw.pop("meta", None)
        raw.setdefault("seconds", 0.0)
        bare = raw.get("params") == {} or "params" not in raw
    except Exception as err:  # msgpack: say which file and why
        raise ValueError(
            f"{path} is not a training checkpoint of this network and optimiser ({err}); "
            "remove it or train into another folder"
        ) from err
    if bare:
        if params is None:
            raise ValueError(f"{path} holds no parameters: pass those of its weights file")
        raw["params"] = flax.serialization.to_state_dict(_check_init(params, like.params))
    try:
        state = flax.serialization.from_state_dict(like, raw)
        state = jax.tree_util.tree_map(lambda a, b: jnp.asarray(b, jnp.asarray(a).dtype),
                                       like, state)  # fmt: skip
    except Exception as err:  # structure mismatch: say which file and why
        raise ValueError(
            f"{path} is not a training checkpoint of this network and optimiser ({err}); "
            "remove it or train into another folder"
        ) from err
    if cfg is not None and meta is not None:
        want = run_record(cfg, data_seed)
        meta = {k: (None if v == {} else v) for k, v in meta.items()}
        diff = [k for k in want if _plain(meta.get(k)) != _plain(want[k])]
        if diff:
            raise ValueError(
                f"{path} was written by a run of other settings ({', '.join(diff)}: "
                f"{ {k: meta.get(k) for k in diff} } against { ({k: want[k] for k in diff}) }); "
                "resume with the same schedule and data, or train into another folder"
            )
    return state, meta


def _plain(x):
    """JSON-like value for comparisons (msgpack gives lists for tuples, ints for floats)."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, bool | np.bool_) or x is None or isinstance(x, str):
        return x
    return float(x)


def save_checkpoint(path, state: TrainState, meta: dict | None = None, dtype=None,
                    with_params: bool = True) -> None:  # fmt: skip
    """Write ``state`` (and the run's record ``meta``) to ``path``, atomically. ``dtype`` (e.g.
    ``jnp.bfloat16``) stores the floating arrays at that precision, and ``with_params`` False
    leaves the parameters out (the weights file saved beside it holds them): a file small
    enough to bring back from a GPU run and to keep, resumed as float32 (:func:`load_checkpoint`;
    Adam's two moments are twice the parameters)."""
    state = jax.device_get(state)
    if not with_params:
        state = state._replace(params={})
    if dtype is not None:
        state = jax.tree_util.tree_map(
            lambda a: np.asarray(jnp.asarray(a, dtype))
            if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) and np.ndim(a) > 0 else a,
            state,
        )  # fmt: skip
    d = flax.serialization.to_state_dict(state)
    if meta is not None:
        d = {**d, "meta": _msgpack_meta(meta)}
    data = flax.serialization.msgpack_serialize(d)
    atomic_write(Path(path), lambda tmp: tmp.write_bytes(data))


def _msgpack_meta(meta):
    if isinstance(meta, dict):
        return {str(k): _msgpack_meta(v) for k, v in meta.items() if v is not None}
    if isinstance(meta, list | tuple):
        return [_msgpack_meta(v) for v in meta]
    return meta


def train(
    dataset,
    out: str | Path,
    cfg: TrainConfig = TrainConfig(),
    model_cfg: _model.ModelConfig = _model.DEFAULT,
    *,
    progress: bool = True,
    max_seconds: float | None = None,
    until: int | None = None,
    init_params=None,
    windows=None,
    resume_from: str | Path | None = None,
):
    """Train on ``dataset`` (a :class:`keypoint_net.data.Dataset`); return ``(params, history)``.

    Resumes from ``out/checkpoint.msgpack`` if present, else from the checkpoint file
    ``resume_from`` if given (e.g. one an earlier run on another machine brought back:
    :func:`save_checkpoint`; one saved without its parameters takes ``init_params``, those of
    the weights file beside it); a checkpoint of other settings is refused
    (:func:`load_checkpoint`: the same schedule, seed, crops and data seed,
    ``dataset.meta["seed"]``). ``max_seconds`` stops early (with a
    checkpoint) when the wall-clock budget is spent; ``until`` stops after that step (the
    schedule still spans ``cfg.steps``). ``history`` is the list of this call's loss-log rows.

    ``init_params``: start from these parameters (e.g. a weights file's, to train a shipped
    network further) instead of a random initialisation: a fresh optimiser, step 0 and the
    schedule from its start (warm-up included). A checkpoint still wins (resuming).

    ``windows``: with ``cfg.zoom``, ``(centre (N, 2) px, radius (N,) px)``, each sample's true
    window (the part's projected centre and image radius); the network is built for the
    ``cfg.zoom.crop.size`` square crops.

    Raises:
      ValueError: ``init_params`` is not a parameter tree of ``model_cfg``'s network; a
        checkpoint of another network or run; ``windows`` missing or mis-shaped with
        ``cfg.zoom``.
    """
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    h, w = dataset.rgb.shape[1:3]
    _model.check_image(dataset.rgb[:1], "dataset.rgb")
    if dataset.keypoints.shape[1] != model_cfg.n_keypoints:
        raise ValueError(
            f"the dataset has {dataset.keypoints.shape[1]} keypoints per image but "
            f"model_cfg.n_keypoints is {model_cfg.n_keypoints}"
        )
    if cfg.zoom is not None:
        n = len(dataset.rgb)
        if windows is None:
            raise ValueError("cfg.zoom needs windows=(centre (N, 2), radius (N,))")
        centre, radius = (np.asarray(a, np.float32) for a in windows)
        if centre.shape != (n, 2) or radius.shape != (n,):
            raise ValueError(
                f"windows must be (centre ({n}, 2), radius ({n},)), got {centre.shape} and "
                f"{radius.shape}"
            )
        windows = (jnp.asarray(centre), jnp.asarray(radius))
        h = w = cfg.zoom.crop.size
    else:
        windows = None
    step_fn, opt = make_step(cfg, model_cfg)
    key = jax.random.PRNGKey(cfg.seed)
    if init_params is None:
        params = _model.init(key, model_cfg, (h, w))
    else:  # checked against the network's shapes, no random initialisation computed
        shapes = jax.eval_shape(lambda k: _model.init(k, model_cfg, (h, w)), key)
        params = _check_init(init_params, shapes)
    state = init_state(params, opt)
    ckpt = out / "checkpoint.msgpack"
    data_seed = dataset.meta.get("seed") if isinstance(dataset.meta, dict) else None
    meta = run_record(cfg, data_seed)
    if ckpt.exists():
        state, _ = load_checkpoint(ckpt, state, cfg, data_seed)
    elif resume_from is not None:  # a checkpoint without parameters takes init_params
        state, _ = load_checkpoint(resume_from, state, cfg, data_seed, init_params)
    start = int(state.step)
    rgb = jnp.asarray(dataset.rgb)
    mask = jnp.asarray(dataset.mask)
    kp = jnp.asarray(dataset.keypoints)
    log_path = out / "loss_log.csv"
    new_log = not log_path.exists() or start == 0
    history = []
    t0 = time.perf_counter()
    with open(log_path, "w" if new_log else "a", newline="") as f:
        writer = csv.writer(f)
        if new_log:
            writer.writerow(["step", "loss", "seg", "vec", "lr", "seconds"])
        bar = tqdm(total=cfg.steps, initial=start, desc="train", disable=not progress)
        stop = cfg.steps if until is None else min(int(until), cfg.steps)
        clock = float(state.seconds)  # training seconds before this call (resumed runs)
        t_prev = None
        for s in range(start, stop):
            if cfg.seconds is not None and clock >= cfg.seconds:
                break
            lr = learning_rate(cfg, s, clock)
            state, (loss, seg, vec) = step_fn(
                state, jax.random.fold_in(key, s), rgb, mask, kp, jnp.float32(lr), windows
            )  # fmt: skip
            now = time.perf_counter()  # host time between dispatches: wall time over a run
            clock += 0.0 if t_prev is None else now - t_prev  # (the compiling call excluded)
            t_prev = now
            done = s + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                losses = [float(loss), float(seg), float(vec)]  # one device sync per row
                row = [done, *losses, lr, round(time.perf_counter() - t0, 3)]
                writer.writerow(row)
                f.flush()
                history.append(row)
                bar.set_postfix(loss=f"{losses[0]:.4f}")
            bar.update(1)
            if done % cfg.ckpt_every == 0:
                save_checkpoint(ckpt, state._replace(seconds=jnp.float32(clock)), meta)
            if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
                break
        bar.close()
    state = state._replace(seconds=jnp.float32(clock))
    save_checkpoint(ckpt, state, meta)
    return state.params, history
