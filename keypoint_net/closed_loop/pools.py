"""Host side of the rendered loop: the parts' render scenes and the pools that render them.

Every frame of every trial is rendered on the host (MuJoCo, :class:`keypoint_net.scene.ServoScene`)
through ``jax.pure_callback``; under ``vmap`` the callback receives the whole batch and spreads it
over a process pool (:func:`render_batch`). Trials whose episode has stopped are not rendered,
since the engine discards their measurement (:attr:`jaxvs.detector.Detector.measure_active`).

Render pools are kept per number of workers, and each worker keeps one scene (per part and image
settings), in module-level caches like compiled programs; :func:`close_pools` frees them.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import hashlib
import multiprocessing
import os

import numpy as np

from jaxvs import objects
from keypoint_net import render, scene

__all__ = ["part_model", "render_batch", "close_pools", "host_render"]

_POOLS: dict = {}
_WORKER_SCENE: dict = {}


def part_model(name: str, part=None) -> objects.ObjectModel:
    """The part a detector of ``name`` renders and detects: the built-in part (``part`` None),
    the user's :class:`jaxvs.objects.UserPart` loaded as ``name`` (cached: a part is loaded once
    per process), or an :class:`jaxvs.objects.ObjectModel` as it is."""
    if part is None:
        return objects.get(name)
    if isinstance(part, objects.ObjectModel):
        return part
    return _loaded(name, part)


@functools.lru_cache(maxsize=16)
def _loaded(name: str, part: objects.UserPart) -> objects.ObjectModel:
    return part.load(name)


def _scene_key(name: str, part) -> tuple:
    """What tells a render scene from another: the part's name and source (a model by its mesh
    and keypoints, which survive a trip to a render process)."""
    if isinstance(part, objects.ObjectModel):
        m = part.mesh
        digest = hashlib.sha1(np.asarray(m.vertices).tobytes())
        digest.update(np.asarray(m.faces).tobytes())
        digest.update(np.asarray(part.keypoints).tobytes())
        return (name, part.name, digest.hexdigest())
    return (name, part)


def _worker_scene(name: str, cfg_items: tuple, part=None) -> scene.ServoScene:
    key = (_scene_key(name, part), cfg_items)
    if key not in _WORKER_SCENE:
        for s in _WORKER_SCENE.values():  # one OpenGL context per process at a time
            s.close()
        _WORKER_SCENE.clear()
        cfg = dict(cfg_items)
        cfg["distance"] = tuple(cfg["distance"])
        _WORKER_SCENE[key] = scene.ServoScene(part_model(name, part), render.RenderConfig(**cfg))
    return _WORKER_SCENE[key]


def _render_chunk(name, cfg_items, T_co, frame, params, part=None):
    sc = _worker_scene(name, cfg_items, part)
    return np.stack([sc.render(T, f, p) for T, f, p in zip(T_co, frame, params, strict=True)])


def _pool(workers: int):
    """``workers`` render processes, or for 1 a single thread of this process: an OpenGL
    context is current on one thread, and JAX runs callbacks on threads of its own."""
    if workers not in _POOLS:
        os.environ.setdefault("MUJOCO_GL", "egl")
        if workers <= 1:
            _POOLS[workers] = concurrent.futures.ThreadPoolExecutor(1, "jaxvs-render")
        else:  # spawn: the callback runs on a JAX thread, where fork is unsafe
            ctx = multiprocessing.get_context("spawn")
            _POOLS[workers] = concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx)
    return _POOLS[workers]


def _close_scenes() -> None:
    for s in _WORKER_SCENE.values():
        s.close()
    _WORKER_SCENE.clear()


def close_pools() -> None:
    """Shut down the render processes and threads and free their render contexts."""
    thread = _POOLS.get(1)
    if thread is not None:
        thread.submit(_close_scenes).result()
    for p in _POOLS.values():
        p.shutdown(cancel_futures=True)
    _POOLS.clear()


def render_batch(name, cfg: render.RenderConfig, T_co, frame, params, workers: int = 1, part=None):
    """Images (B, H, W, 3) uint8 of ``B`` trials: poses ``T_co`` (B, 4, 4), ``frame`` (B,),
    ``params`` a list of :class:`keypoint_net.scene.SceneParams`; ``workers`` processes.
    ``part``: for a user's part named ``name``, its :class:`jaxvs.objects.UserPart` (or an
    :class:`jaxvs.objects.ObjectModel`, sent whole to each render process: slower); None for
    the built-in part ``name``."""
    items = tuple(sorted({**dataclasses.asdict(cfg), "distance": tuple(cfg.distance)}.items()))
    B = len(T_co)
    if workers <= 1:
        return _pool(1).submit(_render_chunk, name, items, T_co, frame, params, part).result()
    n = min(workers, B)
    bounds = np.linspace(0, B, n + 1).astype(int)
    futs = [
        _pool(workers).submit(_render_chunk, name, items, T_co[a:b], frame[a:b], params[a:b], part)
        for a, b in zip(bounds[:-1], bounds[1:], strict=True)
    ]
    return np.concatenate([f.result() for f in futs])


def host_render(
    name, cfg, workers, T_co, frame, seed, centre, half, C, valid, distractor, adv, active,
    part=None,
):  # fmt: skip
    """The ``pure_callback`` of the detector's frames: images (B, H, W, 3) uint8 (or (H, W, 3)
    for one trial, ``T_co`` (4, 4)) of the ``active`` trials at ``cfg``'s size; the others
    (stopped episodes, whose measurement the engine discards) are left black and not rendered.
    The scene of trial ``i`` is its ``seed``, ``frame`` and scenario (occluder boxes ``centre``,
    ``half``, ``C``, ``valid``; ``distractor``; adverse ``adv``)."""
    T_co = np.asarray(T_co, np.float64)
    single = T_co.ndim == 2
    arrs = [
        np.asarray(a) for a in (T_co, frame, seed, centre, half, C, valid, distractor, adv, active)
    ]
    if single:
        arrs = [a[None] for a in arrs]
    T_co, frame, seed, centre, half, C, valid, distractor, adv, active = arrs
    run = np.flatnonzero(np.broadcast_to(active, (len(T_co),)))
    img = np.zeros((len(T_co), cfg.height, cfg.width, 3), np.uint8)
    if len(run):
        params = [
            scene.SceneParams(
                centre[i], half[i], C[i], valid[i], distractor[i], bool(adv[i]), int(seed[i])
            )  # fmt: skip
            for i in run
        ]
        img[run] = render_batch(name, cfg, T_co[run], frame[run].astype(int), params, workers, part)
    return img[0] if single else img
