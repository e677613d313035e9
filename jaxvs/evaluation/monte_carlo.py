"""Batched Monte-Carlo evaluation of servo strategies (the paper's Table I in simulation).

Every trial of an evaluation (object, condition, initial and desired pose, scene) is data in one
batch, so each method compiles once and runs all objects and conditions as one vmapped call per
chunk of trials. With several local devices the trial axis of a chunk is sharded over them
(``jax.sharding.NamedSharding`` on a 1-D mesh), so ``--trials 100000`` runs unchanged on one GPU
or many.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import zlib
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import control, xla_options
from jaxvs.episodes import scenarios, servo, worlds
from jaxvs.episodes.trials import TrialConfig
from jaxvs.evaluation import metrics
from jaxvs.sensing import camera, detector, objects

__all__ = [
    "METHODS",
    "DETECTOR_MODES",
    "Batch",
    "make_batch",
    "resolve_parts",
    "trial_keys",
    "run_method",
    "evaluate",
    "summarize_scores",
    "D435_K",
    "WORLDS",
    "default_world",
    "make_world",
    "reachable",
    "SceneDetector",
    "scene_detector",
    "format_table",
    "intrinsics",
    "REFERENCE",
]

_DEFAULT_CFG = servo.EpisodeConfig()

D435_K = ((615.0, 0.0, 320.0), (0.0, 615.0, 240.0), (0.0, 0.0, 1.0))
"""RealSense D435 colour intrinsics at 640x480 (px), the paper's camera."""

# name -> (controller family, options). Table I uses ibvs, pbvs, ekf.
METHODS: dict[str, tuple[str, dict]] = {
    "ibvs": ("ibvs", dict(mode="current")),
    "ibvs-mean": ("ibvs", dict(mode="mean")),
    "pbvs": ("pbvs", dict(robust="none")),
    "pbvs-huber": ("pbvs", dict(robust="huber")),
    "pbvs-cauchy": ("pbvs", dict(robust="cauchy")),
    "pbvs-ab": ("pbvs", dict(robust="cauchy", alpha_beta=(0.5, 0.5**2 / 1.5))),
    "ekf": ("ekf", dict(gate=0.99, init_robust="cauchy")),
    "ekf-nogate": ("ekf", dict(gate=None, init_robust="cauchy")),
    "ekf-paper": ("ekf", dict(gate=None, propagation="paper", init_robust="cauchy")),
    "ekf-plain-init": ("ekf", dict(gate=0.99)),
    "ekf-reinit": ("ekf", dict(gate=0.99, init_robust="cauchy", reinit_after=15)),
    "mbt": ("pbvs", dict(robust="none")),
}
"""Named strategies. ``ekf`` is our default EKF-PBVS (consistent propagation, 99 % Mahalanobis
gate, initialised by a Cauchy-robust PnP); ``ekf-paper`` is the paper's literal filter (its
propagation, no gating; the paper does not say how its PnP initialisation treats outliers, so it
shares ours, and the ablations isolate one change at a time); ``ekf-plain-init`` is ``ekf``
initialised by the plain PnP (the paper's initialisation); ``ekf-reinit`` is ``ekf`` with the
lockout recovery of :func:`jaxvs.servo.ekf_controller` (``reinit_after=15``, as ``jaxvs serve``'s
``lost_frames``); the baselines ``ibvs`` and ``pbvs``
are the paper's (PVNet-style uncertainty PnP without a robust kernel), ``pbvs-huber`` and
``pbvs-cauchy`` the same PBVS on a robust per-frame PnP, and ``pbvs-ab`` that PBVS on the
Cauchy PnP smoothed by a constant-velocity alpha-beta filter on SE(3) (``alpha = 0.5``,
``beta = alpha^2 / (2 - alpha)``, Kalata's relation; :mod:`jaxvs.alpha_beta`), the filter a
practitioner tries first. ``mbt`` is the model-based-tracker
baseline (ViSP's classic pipeline for textureless parts): PBVS on the pose of an edge tracker
initialised once from the network, which needs a detector with that mode
(:data:`DETECTOR_MODES`)."""

DETECTOR_MODES: dict[str, str] = {"mbt": "mbt"}
"""Methods whose detector runs in a mode of its own: method -> the mode. :func:`run_method` asks
the detector factory for it with ``factory.with_mode(mode)`` (e.g.
:meth:`keypoint_net.closed_loop.NetworkDetector.with_mode`, ``jaxvs evaluate --detector
network``); a factory without ``with_mode`` cannot run the method."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Batch:
    """Trials as data (leading axis B): ``scenario`` (:class:`jaxvs.scenarios.Scenario`),
    ``X_o`` (B, N, 3) keypoints, ``diameter`` (B,), ``points`` (B, P, 3) model points for ADD,
    ``object_id`` (B,) (the object's index in the evaluation's list), ``adverse`` (B,), and
    ``trial_id`` (B, 3) uint32: the trial's identity (CRC-32 of its object's name, CRC-32 of its
    condition's name, its index among that object's trials in that condition), from which its
    random numbers derive (:func:`trial_keys`)."""

    scenario: scenarios.Scenario
    X_o: jax.Array
    diameter: jax.Array
    points: jax.Array
    object_id: jax.Array
    adverse: jax.Array
    trial_id: jax.Array


def _model_points(obj: objects.ObjectModel, n: int = 256) -> np.ndarray:
    """``n`` mesh vertices (deterministic subsample) for ADD."""
    v = np.asarray(obj.mesh.vertices)
    idx = np.linspace(0, len(v) - 1, n).astype(int)
    return v[idx]


def _name_id(name: str) -> int:
    """A name's stable 32-bit id (CRC-32 of its UTF-8 bytes)."""
    return zlib.crc32(name.encode())


def resolve_parts(object_names, *, what: str = "object_names", **options) -> list:
    """The parts of an evaluation as :class:`jaxvs.objects.ObjectModel` s: each a built-in name
    (case-insensitive, so ``"Gear"`` is ``"gear"``, its trials and its id), the path of a CAD
    file (named by its stem; ``options``, :func:`jaxvs.objects.load`'s ``units``,
    ``n_keypoints`` and ``symmetric``, apply to these), a :class:`jaxvs.objects.UserPart` or an
    :class:`~jaxvs.objects.ObjectModel` (:func:`jaxvs.objects.parts`). A part's name keys its
    trials (:func:`make_batch`) and its rows in the summary and the table.

    Raises:
      ValueError: no part, a name twice, a file whose stem is another part's name, an unknown
        name, a bad mesh, or parts with different numbers of keypoints (one batch holds them
        all); each message starts with ``what``. FileNotFoundError, IsADirectoryError: a path
        that is no file.
    """
    models = objects.parts(object_names, what=what, **options)
    counts = {m.name: len(m.keypoints) for m in models}
    if len(set(counts.values())) > 1:
        raise ValueError(
            f"{what}: the parts of one evaluation need the same number of keypoints (one batch "
            f"holds them all), got {counts} (with the centre): evaluate them separately or load "
            "yours with the built-in parts' 8 (n_keypoints=8, --keypoints 8)"
        )
    return models


def _name_of(spec, names: list[str]) -> str | object:
    """The resolved name ``spec`` (a name, a path, a model) stands for among ``names``, or
    ``spec`` itself where it stands for none (for a membership check to refuse)."""
    if isinstance(spec, objects.ObjectModel):
        return spec.name
    if isinstance(spec, str) and spec in names:
        return spec
    try:
        name = objects.part_source(spec)[0]
    except (ValueError, OSError, TypeError):
        return spec
    return name


def _distinct(names: list, given, arg: str) -> list:
    if not names:
        raise ValueError(f"{arg} must name at least one, got {list(given)}")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"{arg} must not repeat a name, got {list(given)} ({twice} repeated)")
    return names


def trial_keys(key, trial_id):
    """(B,) PRNG keys, one per trial: ``key`` folded with each of the trial's three ids.

    ``trial_id`` (B, 3) uint32 (:attr:`Batch.trial_id`). A trial's key depends on ``key`` and on
    the trial alone, not on which other objects, conditions or trials are in the batch, so
    ``jaxvs evaluate --objects gear --conditions adverse`` runs the very trials (scenes and noise)
    that the whole evaluation runs for the gear's adverse condition, and ``--trials 5`` the
    first five of ``--trials 30``."""
    trial_id = jnp.asarray(trial_id, jnp.uint32)
    if trial_id.ndim != 2 or trial_id.shape[-1] != 3:
        raise ValueError(f"trial_id must be (B, 3) uint32, got shape {trial_id.shape}")

    def one(ids):
        k = key
        for i in range(3):
            k = jax.random.fold_in(k, ids[i])
        return k

    return jax.vmap(one)(trial_id)


_sample_trials = jax.jit(
    jax.vmap(scenarios.sample, in_axes=(0, None, None, None, None)), static_argnums=(3, 4)
)
_DEFAULT_TRIAL_CFG = TrialConfig()


def make_batch(
    key,
    object_names: Sequence,
    conditions: Sequence[str],
    trials: int,
    K=D435_K,
    dtype=jnp.float32,
    trial_cfg: TrialConfig = _DEFAULT_TRIAL_CFG,
) -> Batch:
    """All trials of an evaluation: objects x conditions x ``trials``, in that nesting order.

    ``object_names``: the parts, each a built-in name, the path of a CAD file (STL, OBJ or PLY,
    loaded with the default options), a :class:`jaxvs.objects.UserPart` or an
    :class:`jaxvs.objects.ObjectModel` (:func:`resolve_parts`). Trial ``t`` of object ``o`` in
    condition ``c`` is drawn from the key ``trial_keys(key, [(crc32(o), crc32(c), t)])``, ``o``
    the part's name (a file's stem): the same key gives the same trials for every method
    (paired comparison), and the same trial whatever else the batch holds.
    ``trial_cfg`` (:class:`jaxvs.trials.TrialConfig`) sets the sampling ranges, e.g.
    ``TrialConfig(max_rotation_deg=105)`` for the paper's grasping trials.
    """
    if int(trials) < 1:
        raise ValueError(f"trials must be at least 1, got {trials!r}")
    models = resolve_parts(object_names)  # models pass through: resolved once, by evaluate
    conditions = _distinct(list(conditions), conditions, "conditions")
    K = jnp.asarray(K, dtype)
    parts = []
    for i, obj in enumerate(models):
        name = obj.name
        X = jnp.asarray(obj.keypoints, dtype)
        pts = jnp.asarray(_model_points(obj), dtype)
        for cond in conditions:
            if cond not in scenarios.CONDITIONS:
                raise ValueError(
                    f"conditions must be among {list(scenarios.CONDITIONS)}, got {cond!r}"
                )
            ids = np.stack(
                [
                    np.full(trials, _name_id(name), np.uint32),
                    np.full(trials, _name_id(cond), np.uint32),
                    np.arange(trials, dtype=np.uint32),
                ],
                -1,
            )
            adverse = cond == "adverse"
            sc = _sample_trials(trial_keys(key, ids), X, K, adverse, trial_cfg)
            parts.append(
                Batch(
                    scenario=sc,
                    X_o=jnp.broadcast_to(X, (trials,) + X.shape),
                    diameter=jnp.full((trials,), obj.diameter, dtype),
                    points=jnp.broadcast_to(pts, (trials,) + pts.shape),
                    object_id=jnp.full((trials,), i, jnp.int32),
                    adverse=jnp.full((trials,), adverse),
                    trial_id=jnp.asarray(ids),
                )
            )
    return jax.tree.map(lambda *x: jnp.concatenate(x, 0), *parts)


WORLDS = ("free", "arm", "mjx")
"""``free``: the kinematic free-flying camera; ``arm``: the Panda arm with the pure-JAX kinematic
backend (first-order actuation lag, joint position and velocity limits); ``mjx``: the Panda arm
stepped by ``mjx.step`` (rigid-body dynamics, velocity actuators). See :mod:`jaxvs.panda`."""


def default_world(backend: str | None = None) -> str:
    """The world ``jaxvs evaluate`` uses when none is named: ``mjx`` on an accelerator, ``free``
    on the CPU, where one ``mjx.step`` of the arm costs milliseconds (BENCHMARKS.md, "Worlds")."""
    backend = jax.default_backend() if backend is None else backend
    return "free" if backend == "cpu" else "mjx"


def make_world(
    kind: str,
    dt: float,
    *,
    max_linear: float = 0.3,
    max_angular: float = 1.0,
    saturation: str = "clip",
):
    """The world named ``kind`` (one of :data:`WORLDS`) at control period ``dt`` s. The free
    camera saturates twists at ``max_linear`` m/s and ``max_angular`` rad/s per axis, the way
    ``saturation`` names (:data:`jaxvs.worlds.SATURATIONS`); the arm worlds have the Panda's
    joint velocity limits instead."""
    if kind == "free":
        return worlds.free_camera(
            max_linear=max_linear, max_angular=max_angular, saturation=saturation
        )
    if kind in ("arm", "mjx"):
        from jaxvs.episodes import panda

        return panda.panda_world(dt_control=dt, backend="kinematic" if kind == "arm" else "mjx")
    raise ValueError(f"world must be one of {list(WORLDS)}, got {kind!r}")


def reachable(batch: Batch, world: str, dt: float = _DEFAULT_CFG.dt) -> np.ndarray:
    """(B,) bool: the arm reaches each trial's initial camera pose (inverse kinematics within
    tolerance). Always True for the free camera. Unreachable trials still run, from the closest
    pose the arm reaches, and are scored from where they actually started."""
    B = batch.X_o.shape[0]
    if world == "free":
        return np.ones(B, bool)
    w = make_world("arm", dt)  # same IK for both arm backends, without building the MJX model
    return np.asarray(jax.jit(jax.vmap(lambda sc: w.reset(sc).ik_ok))(batch.scenario))


@dataclasses.dataclass(frozen=True)
class SceneDetector:
    """A detector factory (see :func:`scene_detector`) of the synthetic scene detector with its
    static options: ``persistent``, the fraction of the keypoint noise that persists over an
    episode (:func:`jaxvs.detector.scene_detector`). ``SceneDetector()`` is the default's model;
    hashable, so one compiled program per option value."""

    persistent: float = 0.0

    def __call__(self, b: Batch, K, args) -> detector.Detector:
        return detector.scene_detector(b.X_o, K, persistent=self.persistent)


def scene_detector(b: Batch, K, args) -> detector.Detector:
    """The default detector factory: :func:`jaxvs.detector.scene_detector`, the synthetic model
    of keypoints under each trial's scene (``args`` unused).

    A detector factory is a hashable callable ``factory(batch, K, args) -> Detector`` called
    inside the compiled trial with one trial's :class:`Batch` row, the camera ``K`` (3, 3) and
    the runtime ``args`` (a pytree shared by all trials, e.g. network weights); see
    :func:`run_method`."""
    return detector.scene_detector(b.X_o, K)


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
        pearson_unc=metrics.pearson(unc, err, m),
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


def _detector_for(method: str, factory):
    """``factory`` in the mode ``method`` needs (:data:`DETECTOR_MODES`), or as it is."""
    mode = DETECTOR_MODES.get(method)
    if mode is None:
        return factory
    with_mode = getattr(factory, "with_mode", None)
    if with_mode is None:
        raise ValueError(
            f"method {method!r} needs a detector with a {mode!r} mode (a factory with "
            f"with_mode, e.g. keypoint_net.closed_loop's: jaxvs evaluate --detector network), "
            f"got {factory!r}"
        )
    return with_mode(mode)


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
    ``detector``: a detector factory (see :func:`scene_detector`, the default), e.g.
    ``keypoint_net.closed_loop.NetworkDetector`` for rendered images; ``detector_args`` its
    runtime arguments. A method of :data:`DETECTOR_MODES` (``"mbt"``) runs with
    ``detector.with_mode(mode)`` (a ValueError for a factory without it, such as the synthetic
    scene detector's). Each trial's episode runs on its own key, ``trial_keys(key,
    batch.trial_id)``, so a trial's noise is the same in any batch that holds it.
    ``te_max`` (m) and ``re_max_deg`` (degrees): the camera-pose rule of the ``success_camera``
    score (:func:`jaxvs.metrics.camera_success`).
    """
    te_max, re_max_deg = _camera_rule(te_max, re_max_deg)
    if method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")
    if world not in WORLDS:
        raise ValueError(f"world must be one of {list(WORLDS)}, got {world!r}")
    dtype = jnp.dtype(batch.X_o.dtype)
    K_key = tuple(tuple(float(x) for x in row) for row in np.asarray(K))
    opts_key = tuple(sorted((k, _option_key(k, v)) for k, v in (options or {}).items()))
    factory = _detector_for(method, scene_detector if detector is None else detector)
    run_chunk = _chunk_runner(
        method, world, cfg, K_key, dtype.name, float(gain), opts_key, max(int(keep), 0), factory
    )
    B = batch.X_o.shape[0]
    devices = jax.devices()
    nd = len(devices)
    chunk = max(nd, min(chunk, int(math.ceil(B / nd)) * nd))
    chunk = int(math.ceil(chunk / nd)) * nd
    mesh = jax.sharding.Mesh(np.array(devices), ("trials",)) if nd > 1 else None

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


def evaluate(
    key,
    object_names: Sequence,
    methods: Sequence[str],
    conditions: Sequence[str],
    trials: int,
    *,
    world: str = "free",
    cfg: servo.EpisodeConfig = _DEFAULT_CFG,
    gain: float = 1.0,
    chunk: int = 1024,
    progress=None,
    K=D435_K,
    detectors: dict | None = None,
    detector=None,
    run_objects: Sequence | None = None,
    te_max: float = 0.010,
    re_max_deg: float = 5.0,
):
    """The whole evaluation: returns ``(summary dict, per-trial scores, examples, batch)``.

    ``object_names``: the parts, each a built-in name, the path of a CAD file, a
    :class:`jaxvs.objects.UserPart` or an :class:`jaxvs.objects.ObjectModel`, resolved once
    (:func:`resolve_parts`); each part's name (a file's stem) keys its trials, its entries in
    ``summary["objects"]`` and ``per_object``, and ``detectors`` and ``run_objects`` (which may
    also give the parts as ``object_names`` does).

    ``summary["reachable"]`` is, per condition, the fraction of trials whose initial camera pose
    the arm reaches (1.0 for the free camera). ``K`` (3, 3) is the controllers' camera.
    ``detectors`` maps each object name to ``(factory, args)`` (see :func:`run_method`), e.g.
    ``keypoint_net.closed_loop.detectors`` for rendered images and the trained network; each
    object's trials then run as their own batch (their own weights). ``detector``: one factory
    for all objects instead (e.g. ``SceneDetector(persistent=1.0)``). Default: the synthetic
    scene detector for all.

    ``run_objects`` (with ``detectors`` only): a shard of the evaluation. The batch is the whole
    evaluation's (every trial is the one it has in any batch: :func:`trial_keys`), but only the
    trials of ``run_objects`` are run; the summary covers them, and the other trials' scores
    are zeros. :func:`summarize_scores` merges the per-trial scores of shards that together ran
    every object.

    ``te_max`` (m) and ``re_max_deg`` (degrees): the camera-pose success rule
    (:func:`jaxvs.metrics.camera_success`, beside the paper's ADD rule) whose rate each entry
    reports as ``sr_camera``; the summary records both."""
    te_max, re_max_deg = _camera_rule(te_max, re_max_deg)
    if detectors is not None and detector is not None:
        raise ValueError("give detectors (one per object) or detector (one for all), not both")
    models = resolve_parts(object_names)  # once: make_batch takes the models as they are
    names = [m.name for m in models]
    _distinct(list(conditions), conditions, "conditions")
    given_run = run_objects
    run_objects = names if run_objects is None else [_name_of(o, names) for o in run_objects]
    unknown = [o for o in run_objects if o not in names]
    if unknown or not run_objects or len(set(run_objects)) != len(run_objects):
        raise ValueError(
            f"run_objects must be a non-empty subset of object_names {names} "
            f"without repeats, got {list(given_run)}"
        )
    whole = set(run_objects) == set(names)
    if detectors is None and not whole:
        raise ValueError(
            "run_objects needs detectors (one per object): each object's trials then run as "
            "their own batch, with the same noise as in the whole evaluation"
        )
    if detectors is not None:
        detectors = {_name_of(k, names): v for k, v in detectors.items()}
        missing = [o for o in run_objects if o not in detectors]
        if missing:
            raise ValueError(f"detectors has no entry for objects {missing}")
    factories = (
        [scene_detector if detector is None else detector]
        if detectors is None
        else [detectors[o][0] for o in run_objects]
    )
    for m in methods:  # before any method runs: a mode no detector has
        for f in factories:
            _detector_for(m, f)
    k_batch, k_run = jax.random.split(key)
    batch = make_batch(k_batch, models, conditions, trials, K=K)
    obj_id = np.asarray(batch.object_id)
    adverse = np.asarray(batch.adverse)
    ran = np.isin(obj_id, [names.index(o) for o in run_objects])
    summary: dict = {
        "objects": names,
        "conditions": list(conditions),
        "trials": trials,
        "te_max": te_max,
        "re_max_deg": re_max_deg,
    }
    if not whole:
        summary["run_objects"] = run_objects
    reach = reachable(batch, world, cfg.dt)
    summary["reachable"] = {
        cond: float(np.mean(reach[ran & (adverse == (cond == "adverse"))])) for cond in conditions
    }
    # Trials whose sampler found no start with every keypoint in the image (TrialConfig's
    # candidates all failed): they run from the first candidate, and are counted here.
    in_view = np.asarray(batch.scenario.in_view, bool)
    summary["start_not_in_view"] = {
        cond: int(np.sum(ran & ~in_view & (adverse == (cond == "adverse")))) for cond in conditions
    }
    per_trial, examples = {}, {}
    for m in methods:
        # The same run key for every method: identical measurement noise streams per trial.
        kw = dict(world=world, cfg=cfg, gain=gain, chunk=chunk, progress=progress, K=K)
        kw.update(te_max=te_max, re_max_deg=re_max_deg)
        if detectors is None:
            sc, ex = run_method(m, batch, k_run, detector=detector, **kw)
        else:
            sc, ex = _run_per_object(m, batch, k_run, names, detectors, kw, run_objects)
        per_trial[m], examples[m] = sc, ex
    summary["results"] = summarize_scores(per_trial, obj_id, adverse, names, conditions, ran)
    return summary, per_trial, examples, batch


REFERENCE = "ekf"
"""The method the others are compared with, pairwise on the same trials, in summaries."""


def summarize_scores(per_trial, object_id, adverse, object_names, conditions, ran=None) -> dict:
    """``summary["results"]`` of :func:`evaluate` from per-trial scores.

    Args:
      per_trial: ``{method: scores}``, each a dict of (B,) arrays with at least ``success``,
        ``te``, ``re``, ``lr``, ``converged`` and ``pearson_unc`` (:func:`run_method`).
      object_id: (B,) int, each trial's index into ``object_names``.
      adverse: (B,) bool.
      object_names: (n_objects,) names, for ``per_object``.
      conditions: the conditions to summarise (``"normal"``, ``"adverse"``).
      ran: (B,) bool, the trials that were run (default: all).

    Returns ``{condition: {method: entry}}``, each entry :func:`jaxvs.metrics.summarize`'s dict
    plus ``converged``, ``pearson_unc_mean``, ``teach_failed`` (trials whose teach-by-showing
    found no pose, aborted; absent for scores without ``teach_ok``), ``sr_camera`` and
    ``sr_camera_ci`` (the rate of ``success_camera`` and its Wilson interval, computed as ``sr``
    and ``sr_ci`` are; absent for scores without ``success_camera``) and ``per_object`` (the
    same per object name). Where :data:`REFERENCE` (EKF-PBVS) ran, every other method's entry
    also holds ``mcnemar_vs_ekf``: ``{"success": ..., "success_camera": ...}``, the exact
    McNemar test (:func:`jaxvs.metrics.mcnemar`, ``a`` = EKF-PBVS) on the condition's trials.
    """
    object_id, adverse = np.asarray(object_id), np.asarray(adverse).astype(bool)
    ran = np.ones(object_id.shape, bool) if ran is None else np.asarray(ran, bool)
    results: dict = {}
    for m, sc in per_trial.items():
        for cond in conditions:
            sel = ran & (adverse == (cond == "adverse"))
            entry = _summarize(sc, sel)
            entry["per_object"] = {
                name: _summarize(sc, sel & (object_id == i)) for i, name in enumerate(object_names)
            }
            results.setdefault(cond, {})[m] = entry
    if REFERENCE in per_trial:  # paired tests: every method ran the same trials
        ref = per_trial[REFERENCE]
        for m, sc in per_trial.items():
            if m == REFERENCE:
                continue
            for cond in conditions:
                sel = ran & (adverse == (cond == "adverse"))
                results[cond][m][f"mcnemar_vs_{REFERENCE}"] = {
                    k: metrics.mcnemar(np.asarray(ref[k])[sel], np.asarray(sc[k])[sel])
                    for k in ("success", "success_camera")
                    if k in sc and k in ref
                }
    return results


def _run_per_object(method, batch: Batch, key, object_names, detectors, kw, run_objects):
    """:func:`run_method` on each object's trials with its own detector (those of
    ``run_objects`` only); scores scattered back into batch order (zeros for the trials not
    run), examples from the first object run."""
    obj_id = np.asarray(batch.object_id)
    out: dict = {}
    examples = None
    for i, name in enumerate(object_names):
        idx = np.nonzero(obj_id == i)[0]
        if idx.size == 0 or name not in run_objects:
            continue
        sub = jax.tree.map(lambda x, idx=idx: x[idx], batch)
        factory, args = detectors[name]
        sc, ex = run_method(method, sub, key, detector=factory, detector_args=args, **kw)
        for k, v in sc.items():
            if k not in out:
                out[k] = np.zeros((len(obj_id),) + v.shape[1:], v.dtype)
            out[k][idx] = v
        if examples is None:
            examples = ex
    return out, examples


def _summarize(sc, sel):
    s = metrics.summarize(sc["success"][sel], sc["te"][sel], sc["re"][sel], sc["lr"][sel])
    s["converged"] = float(np.mean(sc["converged"][sel])) if sel.any() else None
    r = sc["pearson_unc"][sel]
    s["pearson_unc_mean"] = float(np.mean(r)) if sel.any() else None
    if "teach_ok" in sc:  # shards written before the flag existed have none
        s["teach_failed"] = int(np.sum(~sc["teach_ok"][sel].astype(bool)))
    if "success_camera" in sc:  # nor those written before the camera rule
        cam = metrics.summarize(
            sc["success_camera"][sel], sc["te"][sel], sc["re"][sel], sc["lr"][sel]
        )
        s["sr_camera"], s["sr_camera_ci"] = cam["sr"], cam["sr_ci"]
    return s


def _camera_rule(te_max, re_max_deg) -> tuple[float, float]:
    """``(te_max, re_max_deg)`` as Python floats, checked as :func:`jaxvs.metrics.camera_success`
    checks them (a ValueError naming the argument)."""
    for name, value in (("te_max", te_max), ("re_max_deg", re_max_deg)):
        if isinstance(value, jax.core.Tracer) or np.ndim(value) != 0:
            raise ValueError(f"{name} must be a number, got {value!r}")
    metrics._camera_limits(te_max, re_max_deg)
    return float(te_max), float(re_max_deg)


def format_table(summary) -> str:
    """The paper's Table I layout: SR (95 % CI), TE mm, RE deg, LR, per condition and method,
    with the camera-pose rule's SR (95 % CI) beside SR (``n/a`` for summaries without it)."""
    lines = []
    reach = summary.get("reachable", {})
    for cond, res in summary["results"].items():
        r = reach.get(cond, 1.0)
        note = "" if r >= 1.0 else f" (arm reaches {100 * r:.1f} % of the initial poses)"
        n_out = summary.get("start_not_in_view", {}).get(cond, 0)
        if n_out:
            note += f" ({n_out} trial{'s' * (n_out != 1)} start with keypoints out of view)"
        lines.append(f"{cond} conditions{note}")
        lines.append(
            f"  {'method':<12} {'SR % [95% CI]':<22} {'SR cam % [95% CI]':<22} {'TE (mm)':<16} "
            f"{'RE (deg)':<16} {'LR':<14} {'McNemar p vs ' + REFERENCE + ' (SR / SR cam)'}"
        )
        for m, s in res.items():

            def rate(p, ci):
                if p is None:
                    return "n/a"
                return f"{100 * p:5.1f} [{100 * ci[0]:4.1f}, {100 * ci[1]:4.1f}]"

            sr = rate(s["sr"], s["sr_ci"])
            sr_cam = rate(s.get("sr_camera"), s.get("sr_camera_ci"))

            def pm(mean, std, scale=1.0):
                if mean is None:
                    return "n/a"
                return f"{mean * scale:.2f} ± {std * scale:.2f}"

            te = pm(s["te_mean"], s["te_std"], 1000.0)
            re = pm(s["re_mean"], s["re_std"], 180.0 / math.pi)
            lr = pm(s["lr_mean"], s["lr_std"])
            test = s.get(f"mcnemar_vs_{REFERENCE}", {})
            p = " / ".join(
                f"{test[k]['p']:.3g}" if k in test else "n/a" for k in ("success", "success_camera")
            )
            p = p if test else ""
            lines.append(f"  {m:<12} {sr:<22} {sr_cam:<22} {te:<16} {re:<16} {lr:<14} {p}".rstrip())
        lines.append("  per-object SR %: " + ", ".join(summary["objects"]))
        for m, s in res.items():
            cells = [
                "n/a" if o["sr"] is None else f"{100 * o['sr']:.0f}"
                for o in s["per_object"].values()
            ]
            lines.append(f"    {m:<12} " + " ".join(f"{c:>6}" for c in cells))
        failed = {m: s["teach_failed"] for m, s in res.items() if s.get("teach_failed")}
        if failed:
            lines.append(
                "  teach-by-showing found no pose (episode aborted, counted as failure): "
                + ", ".join(f"{m} {n} trial{'s' * (n != 1)}" for m, n in failed.items())
            )
    return "\n".join(lines)


def intrinsics() -> jax.Array:
    """The default camera ``K`` (3, 3)."""
    fx, _, cx = D435_K[0]
    return camera.intrinsics(fx, D435_K[1][1], cx, D435_K[1][2])
