"""The training loop: :func:`train` runs the jitted step on the host's clock, logs the losses,
writes checkpoints and resumes from them.

``train`` writes into ``out``: ``checkpoint.msgpack`` (parameters, optimiser state, step,
training clock and the run's record, every ``ckpt_every`` steps and at the end; a later call
with the same ``out`` resumes from it) and ``loss_log.csv`` (step, loss, seg, vec, lr,
seconds).
"""

from __future__ import annotations

import csv
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from keypoint_net import model as _model
from keypoint_net.train.checkpoint import check_init, load_checkpoint, run_record, save_checkpoint
from keypoint_net.train.config import TrainConfig, TrainState, init_state
from keypoint_net.train.optimiser import learning_rate, make_step

__all__ = ["train"]


def train(
    dataset,
    out: str | Path,
    cfg: TrainConfig = TrainConfig(),  # noqa: B008 (frozen)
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
    :func:`keypoint_net.train.save_checkpoint`; one saved without its parameters takes ``init_params``, those of
    the weights file beside it); a checkpoint of other settings is refused
    (:func:`keypoint_net.train.load_checkpoint`: the same schedule, seed, crops and data seed,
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
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (h, w), windows = _inputs(dataset, cfg, model_cfg, windows)
    step_fn, opt = make_step(cfg, model_cfg)
    key = jax.random.PRNGKey(cfg.seed)
    if init_params is None:
        params = _model.init(key, model_cfg, (h, w))
    else:  # checked against the network's shapes, no random initialisation computed
        shapes = jax.eval_shape(lambda k: _model.init(k, model_cfg, (h, w)), key)
        params = check_init(init_params, shapes)
    state = init_state(params, opt)
    ckpt = out / "checkpoint.msgpack"
    data_seed = dataset.meta.get("seed") if isinstance(dataset.meta, dict) else None
    meta = run_record(cfg, data_seed)
    if ckpt.exists():
        state, _ = load_checkpoint(ckpt, state, cfg, data_seed)
    elif resume_from is not None:  # a checkpoint without parameters takes init_params
        state, _ = load_checkpoint(resume_from, state, cfg, data_seed, init_params)
    state, history = _steps(state, step_fn, key, dataset, windows, cfg, out, meta, progress,
                            max_seconds, until)  # fmt: skip
    save_checkpoint(ckpt, state, meta)
    return state.params, history


def _inputs(dataset, cfg: TrainConfig, model_cfg: _model.ModelConfig, windows):
    """The network's input size ``(h, w)`` and the windows as device arrays (None without
    ``cfg.zoom``), after checking the dataset and the windows against the configurations."""
    h, w = dataset.rgb.shape[1:3]
    _model.check_image(dataset.rgb[:1], "dataset.rgb")
    if dataset.keypoints.shape[1] != model_cfg.n_keypoints:
        raise ValueError(
            f"the dataset has {dataset.keypoints.shape[1]} keypoints per image but "
            f"model_cfg.n_keypoints is {model_cfg.n_keypoints}"
        )
    if cfg.zoom is None:
        return (h, w), None
    n = len(dataset.rgb)
    if windows is None:
        raise ValueError("cfg.zoom needs windows=(centre (N, 2), radius (N,))")
    centre, radius = (np.asarray(a, np.float32) for a in windows)
    if centre.shape != (n, 2) or radius.shape != (n,):
        raise ValueError(
            f"windows must be (centre ({n}, 2), radius ({n},)), got {centre.shape} and "
            f"{radius.shape}"
        )
    size = cfg.zoom.crop.size
    return (size, size), (jnp.asarray(centre), jnp.asarray(radius))


def _steps(state: TrainState, step_fn, key, dataset, windows, cfg: TrainConfig, out: Path,
           meta: dict, progress: bool, max_seconds, until):  # fmt: skip
    """Run the steps from ``state.step`` to ``until`` (or ``cfg.steps``, or the end of the clock
    or of ``max_seconds``), appending to ``out/loss_log.csv`` (a new log when starting at step 0)
    and checkpointing every ``cfg.ckpt_every`` steps; return the state, its clock updated, and
    this call's loss-log rows."""
    from tqdm import tqdm

    ckpt = out / "checkpoint.msgpack"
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
    return state._replace(seconds=jnp.float32(clock)), history
