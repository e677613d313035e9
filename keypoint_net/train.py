"""Training: PVNet's losses, optax Adam with warm-up and cosine decay, checkpoints and a loss log.

Loss (PVNet): per pixel of the true visible mask, smooth-L1 (beta 1) between the predicted
vectors and the unit vectors to the true keypoints, averaged over mask pixels and the 2K
channels; plus the binary cross-entropy of the mask logits over all pixels.

The dataset sits on the device as uint8 and batches are drawn inside the jitted step, so a step
is one XLA call. ``train`` writes into ``out``: ``checkpoint.msgpack`` (parameters, optimiser
state, step, every ``ckpt_every`` steps and at the end; a later call with the same ``out``
resumes from it) and ``loss_log.csv`` (step, loss, seg, vec, lr, seconds).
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
from keypoint_net import model as _model
from keypoint_net._io import atomic_write

__all__ = [
    "TrainConfig",
    "TrainState",
    "init_state",
    "learning_rate",
    "loss_fn",
    "make_step",
    "train",
]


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
    """A jitted ``step(state, key, rgb, mask, kp, lr) -> (state, (loss, seg, vec))``.

    ``rgb``, ``mask``, ``kp`` are the whole dataset (N, ...); a batch of ``cfg.batch_size``
    samples is drawn from it with ``key``. ``lr`` is this step's learning rate
    (:func:`learning_rate`). ``state.seconds`` passes through (the host keeps the clock).
    Configurations that differ only in their schedule, seed or logging share one step (one
    compile, e.g. for several parts trained for different budgets).
    """
    return _make_step(dataclasses.replace(cfg, **_NOT_IN_STEP), model_cfg)


@functools.cache
def _make_step(cfg: TrainConfig, model_cfg: _model.ModelConfig):
    opt = make_optimizer(cfg)

    @jax.jit
    def step(state: TrainState, key, rgb, mask, kp, lr):
        k_idx, k_crop = jax.random.split(key)
        idx = jax.random.randint(k_idx, (cfg.batch_size,), 0, rgb.shape[0])
        x, m, k = rgb[idx], mask[idx], kp[idx]
        if cfg.crop is not None:
            x, m, k = random_crop(k_crop, x, m, k, cfg.crop)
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


def _load(path: Path, like: TrainState) -> TrainState:
    """The checkpoint at ``path`` in ``like``'s structure; one written before the training clock
    existed (no ``seconds``) resumes with the clock at 0.

    Raises:
      ValueError: the file is not a checkpoint of this network and optimiser.
    """
    try:
        raw = flax.serialization.msgpack_restore(path.read_bytes())
        raw.setdefault("seconds", 0.0)
        return flax.serialization.from_state_dict(like, raw)
    except Exception as err:  # msgpack or structure mismatch: say which file and why
        raise ValueError(
            f"{path} is not a training checkpoint of this network and optimiser ({err}); "
            "remove it or train into another folder"
        ) from err


def _save(path: Path, state: TrainState) -> None:
    data = flax.serialization.to_bytes(jax.device_get(state))
    atomic_write(path, lambda tmp: tmp.write_bytes(data))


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
):
    """Train on ``dataset`` (a :class:`keypoint_net.data.Dataset`); return ``(params, history)``.

    Resumes from ``out/checkpoint.msgpack`` if present. ``max_seconds`` stops early (with a
    checkpoint) when the wall-clock budget is spent; ``until`` stops after that step (the
    schedule still spans ``cfg.steps``). ``history`` is the list of this call's loss-log rows.

    ``init_params``: start from these parameters (e.g. a weights file's, to train a shipped
    network further) instead of a random initialisation: a fresh optimiser, step 0 and the
    schedule from its start (warm-up included). A checkpoint in ``out`` still wins (resuming).

    Raises:
      ValueError: ``init_params`` is not a parameter tree of ``model_cfg``'s network.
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
    step_fn, opt = make_step(cfg, model_cfg)
    key = jax.random.PRNGKey(cfg.seed)
    if init_params is None:
        params = _model.init(key, model_cfg, (h, w))
    else:  # checked against the network's shapes, no random initialisation computed
        shapes = jax.eval_shape(lambda k: _model.init(k, model_cfg, (h, w)), key)
        params = _check_init(init_params, shapes)
    state = init_state(params, opt)
    ckpt = out / "checkpoint.msgpack"
    if ckpt.exists():
        state = _load(ckpt, state)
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
                state, jax.random.fold_in(key, s), rgb, mask, kp, jnp.float32(lr)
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
                _save(ckpt, state._replace(seconds=jnp.float32(clock)))
            if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
                break
        bar.close()
    state = state._replace(seconds=jnp.float32(clock))
    _save(ckpt, state)
    return state.params, history
