"""A training run's settings and state: :class:`TrainConfig` (and :class:`Zoom` for the second
stage), checked when made, and the :class:`TrainState` the step updates."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxvs import _checks
from keypoint_net import crop as _crop
from keypoint_net import model as _model

__all__ = ["Zoom", "TrainConfig", "TrainState", "init_state"]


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
