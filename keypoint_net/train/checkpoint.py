"""Checkpoints of a training run: the state, the run's record, and their files.

A checkpoint (``msgpack``) holds the parameters, optimiser state, step, training clock and the
run's record (:func:`run_record`); a run resumes only a checkpoint of the same record.
:func:`save_checkpoint` and :func:`load_checkpoint` also carry a run to another machine (half
precision, optionally without the parameters that the weights file beside it holds).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from keypoint_net._io import atomic_write
from keypoint_net.train.config import TrainConfig, TrainState

__all__ = ["check_init", "run_record", "load_checkpoint", "save_checkpoint"]


def check_init(init_params, like):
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
    ``like.params``). One without a training clock (no ``seconds``) resumes with the clock at
    0; one without a record is not checked against ``cfg``.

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
        raw["params"] = flax.serialization.to_state_dict(check_init(params, like.params))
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
    enough to carry from the machine that trained it and to keep, resumed as float32 (:func:`load_checkpoint`;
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
