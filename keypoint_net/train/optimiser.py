"""The optimiser and its schedule, and the jitted training step.

Adam(W) with gradient clipping; the learning rate (linear warm-up, then cosine decay over the
steps or over the training clock) is computed on the host and passed to the step, so one
compiled step serves every schedule. The dataset sits on the device as uint8 and batches are
drawn inside the step, so a step is one XLA call.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import optax

from keypoint_net import model as _model
from keypoint_net.train.config import TrainConfig, TrainState
from keypoint_net.train.losses import loss_fn, random_crop, zoom_crops

__all__ = ["learning_rate", "make_optimizer", "make_step"]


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
