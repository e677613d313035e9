"""One method on every trial of a batch (:func:`run_method`): a jitted ``vmap`` of the closed-loop
trial over chunks of trials, compiled once per configuration, the trial axis sharded over the
local devices (``jax.sharding.NamedSharding`` on a 1-D mesh) when there are several, so a batch
of any size runs unchanged on one device or many."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import control, xla_options
from jaxvs._checks import choice, int_at_least
from jaxvs.episodes import scores, servo
from jaxvs.evaluation import statistics
from jaxvs.evaluation.batch import D435_K, Batch, trial_keys
from jaxvs.evaluation.detectors import detector_for, scene_detector
from jaxvs.evaluation.methods import METHODS
from jaxvs.evaluation.world import WORLDS, make_world

__all__ = ["run_method"]

_DEFAULT_CFG = servo.EpisodeConfig()


def camera_rule(te_max, re_max_deg) -> tuple[float, float]:
    """``(te_max, re_max_deg)`` as Python floats, checked as :func:`jaxvs.metrics.camera_success`
    checks them (a ValueError naming the argument)."""
    for name, value in (("te_max", te_max), ("re_max_deg", re_max_deg)):
        if isinstance(value, jax.core.Tracer) or np.ndim(value) != 0:
            raise ValueError(f"{name} must be a number, got {value!r}")
    scores._camera_limits(te_max, re_max_deg)
    return float(te_max), float(re_max_deg)


def _trial_fn(method, world, cfg: servo.EpisodeConfig, K, gain: float, options: dict, factory):
    family, preset = METHODS[method]
    opts = {**preset, **options}

    def one(key, b: Batch, args, camera_rule):
        te_max, re_max_deg = camera_rule  # traced: any thresholds, one compile
        det = factory(b, K, args)
        ctrl = servo.make_controller(family, b.X_o, K, cfg.dt, gain=gain, **opts)
        ep = servo.episode(key, b.scenario, world, det, ctrl, cfg)
        sc = servo.score(
            ep, b.scenario, b.points, b.diameter, cfg, te_max=te_max, re_max_deg=re_max_deg
        )
        sc.update(_uncertainty_stats(ep, gain))
        return ep, sc

    return one


def _uncertainty_stats(ep: servo.Episode, gain):
    """Predicted velocity uncertainty ``sqrt(tr Sigma_v)`` against the actual velocity error
    ``|v - v_true|`` (``v_true`` the law at the true pose towards ``ep.T_cdo``, the desired pose
    the episode servoed to: the given one, or a teach-by-showing's), over the active steps."""
    v_true = jax.vmap(lambda T: control.pbvs_velocity(T, ep.T_cdo, gain))(ep.T_co)
    err = jnp.linalg.norm(ep.v - v_true * ep.scale[:, None], axis=-1)
    unc = jnp.sqrt(jnp.maximum(jnp.trace(ep.Sigma_v, axis1=-2, axis2=-1), 0.0))
    m = ep.active
    return dict(
        pearson_unc=statistics.pearson(unc, err, m),
        mean_unc=jnp.sum(jnp.where(m, unc, 0.0)) / jnp.maximum(jnp.sum(m), 1),
        mean_err=jnp.sum(jnp.where(m, err, 0.0)) / jnp.maximum(jnp.sum(m), 1),
    )


def _shard(tree, mesh):
    from jax.sharding import NamedSharding, PartitionSpec

    spec = NamedSharding(mesh, PartitionSpec("trials"))
    return jax.device_put(tree, spec)


@functools.lru_cache(maxsize=32)
def _chunk_runner(method, world, cfg, K_key, dtype_name, gain, opts_key, keep, factory):
    """The jitted ``vmap`` of one method's trial over a chunk, built once per configuration (so
    repeated evaluations in one process compile once). Returns the first ``keep`` episodes in
    full and every trial's scores; the camera rule's ``(te_max, re_max_deg)`` is an argument."""
    K = jnp.asarray(K_key, dtype_name)
    one = _trial_fn(method, make_world(world, cfg.dt), cfg, K, gain, dict(opts_key), factory)

    def run(keys, b, args, camera_rule):
        ep, sc = jax.vmap(one, in_axes=(0, 0, None, None))(keys, b, args, camera_rule)
        return jax.tree.map(lambda x: x[:keep], ep), sc

    return jax.jit(run, compiler_options=xla_options.compiler_options())


def _option_key(name: str, value):
    """``value`` as part of the compile cache's key: a list or an array (e.g. ``P0_floor``)
    becomes the tuple of its elements, which the controller factories read alike."""
    if isinstance(value, np.ndarray | jax.Array):
        value = np.asarray(value).tolist()
    if isinstance(value, list):
        return tuple(_option_key(name, v) for v in value)
    try:
        hash(value)
    except TypeError:
        raise ValueError(
            f"options[{name!r}] must be hashable (a number, a string, a tuple, a list or an "
            f"array), got {type(value).__name__}"
        ) from None
    return value


def _chunks(B: int, chunk: int):
    """The chunk size (``chunk`` rounded to a multiple of the device count, at most the batch
    padded to one) and the device mesh (None on one device)."""
    devices = jax.devices()
    nd = len(devices)
    chunk = max(nd, min(chunk, int(math.ceil(B / nd)) * nd))
    chunk = int(math.ceil(chunk / nd)) * nd
    mesh = jax.sharding.Mesh(np.array(devices), ("trials",)) if nd > 1 else None
    return chunk, mesh


def run_method(
    method: str,
    batch: Batch,
    key,
    *,
    world: str = "free",
    cfg: servo.EpisodeConfig = _DEFAULT_CFG,
    K=D435_K,
    gain: float = 1.0,
    chunk: int = 1024,
    keep: int = 1,
    options: dict | None = None,
    progress=None,
    detector=None,
    detector_args=None,
    te_max: float = 0.010,
    re_max_deg: float = 5.0,
):
    """Run ``method`` on every trial of ``batch``; returns ``(scores, examples)``.

    ``scores``: dict of (B,) NumPy arrays (see :func:`jaxvs.servo.score`, plus the uncertainty
    statistics). ``examples``: the first ``keep`` episodes, recorded in full (for plots).
    Chunks of ``chunk`` trials (padded to a multiple of the device count, one compile) keep
    memory bounded; ``progress`` is called with the number of trials done after each chunk.
    ``detector``: a detector factory (see :func:`jaxvs.evaluation.scene_detector`, the default),
    e.g. a keypoint-network plugin's for rendered images; ``detector_args`` its
    runtime arguments. A method of :data:`jaxvs.evaluation.DETECTOR_MODES` (``"mbt"``) runs with
    ``detector.with_mode(mode)`` (a ValueError for a factory without it, such as the synthetic
    scene detector's). Each trial's episode runs on its own key, ``trial_keys(key,
    batch.trial_id)``, so a trial's noise is the same in any batch that holds it.
    ``te_max`` (m) and ``re_max_deg`` (degrees): the camera-pose rule of the ``success_camera``
    score (:func:`jaxvs.metrics.camera_success`).

    Raises:
      ValueError: an unknown ``method`` or ``world``, ``chunk`` not an int >= 1, bad camera-rule
        thresholds, an unhashable option, or a detector without the mode ``method`` needs.
    """
    te_max, re_max_deg = camera_rule(te_max, re_max_deg)
    choice(method, "method", list(METHODS))
    choice(world, "world", WORLDS)
    chunk = int_at_least(chunk, "chunk", 1)
    dtype = jnp.dtype(batch.X_o.dtype)
    K_key = tuple(tuple(float(x) for x in row) for row in np.asarray(K))
    opts_key = tuple(sorted((k, _option_key(k, v)) for k, v in (options or {}).items()))
    factory = detector_for(method, scene_detector if detector is None else detector)
    run_chunk = _chunk_runner(
        method, world, cfg, K_key, dtype.name, float(gain), opts_key, max(int(keep), 0), factory
    )
    B = batch.X_o.shape[0]
    chunk, mesh = _chunks(B, chunk)
    keys = trial_keys(key, batch.trial_id)
    out: dict[str, list] = {}
    examples = None
    for start in range(0, B, chunk):
        stop = min(start + chunk, B)
        idx = jnp.arange(start, start + chunk) % B  # pad the last chunk by wrapping
        b = jax.tree.map(lambda x, idx=idx: x[idx], batch)
        k = keys[idx]
        if mesh is not None:
            b, k = _shard(b, mesh), _shard(k, mesh)
        ep, sc = run_chunk(k, b, detector_args, (te_max, re_max_deg))
        n = stop - start
        for name, val in sc.items():
            out.setdefault(name, []).append(np.asarray(val)[:n])
        if examples is None and keep > 0:
            examples = jax.tree.map(np.asarray, ep)
        if progress is not None:
            progress(n)
    return {k: np.concatenate(v) for k, v in out.items()}, examples
