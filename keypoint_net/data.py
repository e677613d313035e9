"""Sharded, resumable, parallel dataset generation and loading.

A dataset is a folder with ``meta.json`` (object, seed, count, shard size, image size, ``K``; for
a user's part also ``mesh``, its file, and ``mesh_options``, the :func:`jaxvs.objects.load`
options ``units``, ``n_keypoints``, ``symmetric``) and shards ``shard_00000.npz`` ...
(compressed), shard ``k`` holding samples ``k * shard_size`` to ``(k + 1) * shard_size - 1``
of :meth:`keypoint_net.render.Renderer.sample` for ``seed``:

  rgb (S, H, W, 3) uint8, mask (S, H, W) bool, keypoints (S, N, 2) float32, T_co (S, 4, 4)
  float32, occlusion (S,) float32.

Each shard is written to a temporary file and renamed, so an interrupted run resumes by skipping
the shards already there, and two runs rendering the same dataset at once do not collide. Shards
are rendered by a pool of processes (one OpenGL context each).
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np

from keypoint_net._io import atomic_write

__all__ = ["generate", "generate_many", "load", "mesh_of", "part", "Dataset", "Spec"]

_FIELDS = ("rgb", "mask", "keypoints", "T_co", "occlusion")


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Arrays of a loaded dataset (see the module docstring for shapes) plus ``K`` and ``meta``."""

    rgb: np.ndarray
    mask: np.ndarray
    keypoints: np.ndarray
    T_co: np.ndarray
    occlusion: np.ndarray
    K: np.ndarray
    meta: dict

    def __len__(self) -> int:
        return len(self.rgb)


_WORKER: dict = {}


def part(name: str, mesh=None):
    """The part to render: built-in ``name``, or the user's part ``mesh`` named ``name``.

    ``mesh``: None (built-in), a CAD file path (the default :func:`jaxvs.objects.load` options)
    or a :class:`jaxvs.objects.UserPart` (file and options).
    """
    from jaxvs import objects

    p = objects.user_part(mesh)
    return objects.get(name) if p is None else p.load(name)


def mesh_of(meta: dict):
    """The :class:`jaxvs.objects.UserPart` a dataset's ``meta`` or a weights file's ``info``
    records (``mesh`` and ``mesh_options``; a file recorded without options was made with the
    defaults), or None for a built-in part."""
    from jaxvs import objects

    if meta.get("mesh") is None:
        return None
    return objects.UserPart(meta["mesh"], **meta.get("mesh_options", {}))


def _renderer(name: str, cfg_dict: dict, mesh=None):
    key = (name, json.dumps(cfg_dict, sort_keys=True), mesh)
    if key not in _WORKER:
        os.environ.setdefault("MUJOCO_GL", "egl")
        from keypoint_net import render

        for r in _WORKER.values():  # one OpenGL context per process at a time
            r.close()
        _WORKER.clear()
        cfg = render.RenderConfig.from_dict(cfg_dict)
        _WORKER[key] = render.Renderer(part(name, mesh), cfg)
    return _WORKER[key]


def _render_shard(job: tuple) -> int:
    path, name, cfg_dict, seed, start, stop, occlude, mesh = job
    r = _renderer(name, cfg_dict, mesh)
    samples = [r.sample(seed, i, occlude=occlude) for i in range(start, stop)]
    out = {
        "rgb": np.stack([s.rgb for s in samples]),
        "mask": np.stack([s.mask for s in samples]),
        "keypoints": np.stack([s.keypoints for s in samples]).astype(np.float32),
        "T_co": np.stack([s.T_co for s in samples]).astype(np.float32),
        "occlusion": np.array([s.occlusion for s in samples], np.float32),
    }
    atomic_write(path, lambda tmp: np.savez_compressed(tmp, **out))
    return stop - start


@dataclasses.dataclass(frozen=True)
class Spec:
    """One dataset to render: folder, part, count, seed, :class:`RenderConfig`, occluders,
    and for a user's part its mesh (``name`` is then its name): a file path, or a
    :class:`jaxvs.objects.UserPart` with the load options; held as a ``UserPart``."""

    out: str | Path
    name: str
    count: int
    seed: int
    cfg: object = None
    occlude: bool | None = None
    shard_size: int = 64
    mesh: object = None

    def __post_init__(self):
        from jaxvs import objects

        object.__setattr__(self, "mesh", objects.user_part(self.mesh))


def _jobs(spec: Spec) -> list[tuple]:
    from keypoint_net import render

    if int(spec.count) < 1 or int(spec.shard_size) < 1:
        raise ValueError(f"count and shard_size must be >= 1, got {spec.count}, {spec.shard_size}")
    cfg = render.RenderConfig() if spec.cfg is None else spec.cfg
    out = Path(spec.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "object": spec.name,
        "seed": int(spec.seed),
        "count": int(spec.count),
        "shard_size": int(spec.shard_size),
        "occlude": spec.occlude,
        "render": dataclasses.asdict(cfg),
        "K": render.camera_matrix(cfg).tolist(),
    }
    meta["render"]["distance"] = list(cfg.distance)
    mesh = spec.mesh
    if mesh is not None:
        meta["mesh"] = mesh.path
        meta["mesh_options"] = mesh.options()
    meta_path = out / "meta.json"
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if old.get("mesh") is not None and "mesh_options" not in old:  # made with the defaults
            old["mesh_options"] = mesh_of(old).options()
        if old != meta:
            raise ValueError(f"out={out} holds a dataset made with other settings: {old}")
    else:
        atomic_write(meta_path, lambda tmp: tmp.write_text(json.dumps(meta, indent=1)))
    jobs = []
    for k, start in enumerate(range(0, spec.count, spec.shard_size)):
        path = out / f"shard_{k:05d}.npz"
        if not path.exists():
            stop = min(start + spec.shard_size, spec.count)
            jobs.append((path, spec.name, meta["render"], int(spec.seed), start, stop,
                         spec.occlude, mesh))  # fmt: skip
    return jobs


def generate_many(specs, workers: int | None = None, progress: bool = True) -> None:
    """Render several datasets (:class:`Spec`) with one pool of processes; resumable.

    ``workers``: processes (default: the CPU count); 0 renders in this process.
    """
    from tqdm import tqdm

    jobs = [j for s in specs for j in _jobs(s)]
    total = sum(int(s.count) for s in specs)
    todo = sum(j[5] - j[4] for j in jobs)
    bar = tqdm(total=total, initial=total - todo, desc="render", disable=not progress)
    if jobs and workers == 0:  # in this process (tests, debugging)
        for job in jobs:
            bar.update(_render_shard(job))
        for r in _WORKER.values():
            r.close()
        _WORKER.clear()
    elif jobs:
        workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers) as pool:
            for n in pool.imap_unordered(_render_shard, jobs):
                bar.update(n)
    bar.close()


def generate(
    out: str | Path,
    name: str,
    count: int,
    seed: int,
    cfg=None,
    *,
    shard_size: int = 64,
    workers: int | None = None,
    occlude: bool | None = None,
    progress: bool = True,
    mesh=None,
) -> Path:
    """Render ``count`` samples of part ``name`` for ``seed`` into the folder ``out``; resumable.

    Args:
      out: dataset folder (created).
      name: a part of :func:`jaxvs.objects.names`, or the name of the part in ``mesh``.
      count: number of samples.
      seed: dataset seed; sample ``i`` depends only on ``(seed, i)``.
      cfg: :class:`keypoint_net.render.RenderConfig` (default settings if None).
      shard_size: samples per shard.
      workers: processes (default: the CPU count; 0: in this process).
      occlude: force occluders on or off (default: random, ``cfg.p_occlude``).
      progress: show a tqdm bar.
      mesh: a user's part instead of a built-in one: its CAD file (STL, OBJ, PLY;
        :func:`jaxvs.objects.load` with the default options) or a
        :class:`jaxvs.objects.UserPart` (file, units, keypoint count, symmetry).

    Raises:
      ValueError: ``count`` or ``shard_size`` < 1, or ``out`` holds a dataset made with other
        settings.
    """
    spec = Spec(out, name, count, seed, cfg, occlude, shard_size, mesh)
    generate_many([spec], workers, progress)
    return Path(out)


def load(path: str | Path, limit: int | None = None) -> Dataset:
    """Load a dataset folder written by :func:`generate` (the first ``limit`` samples).

    Raises:
      FileNotFoundError: no ``meta.json`` in ``path``, or a shard is missing (generation
        unfinished: run it again to resume).
    """
    path = Path(path)
    meta_path = path / "meta.json"
    if not meta_path.exists():
        raise FileNotFoundError(f"no dataset at {path} (meta.json missing)")
    meta = json.loads(meta_path.read_text())
    count = meta["count"] if limit is None else min(int(limit), meta["count"])
    parts: dict[str, list] = {f: [] for f in _FIELDS}
    n = 0
    for k in range(0, -(-count // meta["shard_size"])):
        shard = path / f"shard_{k:05d}.npz"
        if not shard.exists():
            raise FileNotFoundError(f"shard {shard} missing: rerun the generation to resume")
        with np.load(shard) as z:
            for f in _FIELDS:
                parts[f].append(z[f])
        n += len(parts["rgb"][-1])
    arrays = {f: np.concatenate(v)[:count] for f, v in parts.items()}
    return Dataset(K=np.asarray(meta["K"]), meta=meta, **arrays)
