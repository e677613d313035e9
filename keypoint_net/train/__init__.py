"""Training: PVNet's losses, optax Adam with warm-up and cosine decay, checkpoints and a loss log.

Loss (PVNet, :mod:`~keypoint_net.train.losses`): per pixel of the true visible mask, smooth-L1
(beta 1) between the predicted vectors and the unit vectors to the true keypoints, averaged over
mask pixels and the 2K channels; plus the binary cross-entropy of the mask logits over all
pixels.

The dataset sits on the device as uint8 and batches are drawn inside the jitted step
(:mod:`~keypoint_net.train.optimiser`), so a step is one XLA call. A batch is whole images,
random crops of them (``TrainConfig.crop``) or zoom-in crops around the part
(``TrainConfig.zoom``, :class:`Zoom`: the second stage). :func:`train`
(:mod:`~keypoint_net.train.loop`) writes into ``out``: ``checkpoint.msgpack`` (parameters,
optimiser state, step, training clock and the run's record, every ``ckpt_every`` steps and at
the end; a later call with the same ``out`` resumes from it) and ``loss_log.csv`` (step, loss,
seg, vec, lr, seconds). :func:`save_checkpoint` and :func:`load_checkpoint`
(:mod:`~keypoint_net.train.checkpoint`) carry a run to another machine (half precision,
optionally without the parameters that the weights file beside it holds).

Modules: :mod:`~keypoint_net.train.config` (settings and state),
:mod:`~keypoint_net.train.losses`, :mod:`~keypoint_net.train.optimiser` (schedule and step),
:mod:`~keypoint_net.train.checkpoint`, :mod:`~keypoint_net.train.loop`.
"""

from __future__ import annotations

from keypoint_net.train.checkpoint import load_checkpoint, run_record, save_checkpoint
from keypoint_net.train.config import TrainConfig, TrainState, Zoom, init_state
from keypoint_net.train.loop import train
from keypoint_net.train.losses import loss_fn, random_crop, target_vectors, zoom_crops
from keypoint_net.train.optimiser import learning_rate, make_optimizer, make_step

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
    "make_optimizer",
    "random_crop",
    "target_vectors",
]
