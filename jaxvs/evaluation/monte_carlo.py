"""Batched Monte-Carlo evaluation of servo strategies (the paper's Table I in simulation).

Every trial of an evaluation (object, condition, initial and desired pose, scene) is data in one
batch (:mod:`jaxvs.evaluation.batch`), so each method compiles once and runs all objects and
conditions as one vmapped call per chunk of trials, sharded over the local devices
(:mod:`jaxvs.evaluation.running`); the per-trial scores become the summary and Table I
(:mod:`jaxvs.evaluation.summary`). :func:`evaluate` is the whole of it, and the boundary that
checks its arguments (:func:`check_arguments`).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np

from jaxvs._checks import choice, finite_positive, int_at_least
from jaxvs.episodes import servo
from jaxvs.evaluation.batch import (
    D435_K,
    Batch,
    check_conditions,
    distinct,
    make_batch,
    name_of,
    resolve_parts,
)
from jaxvs.evaluation.detectors import detector_for, scene_detector
from jaxvs.evaluation.methods import METHODS
from jaxvs.evaluation.running import (
    _uncertainty_stats,  # noqa: F401  (tests read it here)
    camera_rule,
    run_method,
)
from jaxvs.evaluation.summary import summarize_scores
from jaxvs.evaluation.world import WORLDS, reachable

__all__ = ["check_arguments", "evaluate"]

_DEFAULT_CFG = servo.EpisodeConfig()


def check_arguments(
    methods: Sequence[str],
    conditions: Sequence[str],
    trials: int,
    *,
    world: str = "free",
    gain: float = 1.0,
    chunk: int = 1024,
    te_max: float = 0.010,
    re_max_deg: float = 5.0,
) -> None:
    """Check :func:`evaluate`'s arguments of these names, as :func:`evaluate` does before any
    work: ``methods`` at least one of :data:`jaxvs.evaluation.METHODS`, none twice;
    ``conditions`` likewise of :data:`jaxvs.scenarios.CONDITIONS`; ``trials`` and ``chunk`` ints
    >= 1; ``world`` one of :data:`jaxvs.evaluation.WORLDS`; ``gain`` finite and > 0 (1/s);
    ``te_max`` finite and > 0 (m); ``re_max_deg`` in ``(0, 180]`` (degrees). A caller with costly
    work to do before it calls :func:`evaluate` (``jaxvs evaluate`` loads network weights) calls
    this first to fail before that work.

    Raises:
      ValueError: the first argument that is not so; the message starts with its name.
    """
    methods = distinct(list(methods), methods, "methods")
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"methods must be among {list(METHODS)}, got {m!r}")
    check_conditions(conditions)
    int_at_least(trials, "trials", 1)
    choice(world, "world", WORLDS)
    finite_positive(gain, "gain")
    int_at_least(chunk, "chunk", 1)
    camera_rule(te_max, re_max_deg)


def _shard_of(names: list[str], run_objects, detectors) -> tuple[list, dict | None]:
    """``run_objects`` and ``detectors`` keyed by the parts' resolved names, checked as
    :func:`evaluate` describes them."""
    given_run = run_objects
    run_objects = names if run_objects is None else [name_of(o, names) for o in run_objects]
    unknown = [o for o in run_objects if o not in names]
    if unknown or not run_objects or len(set(run_objects)) != len(run_objects):
        raise ValueError(
            f"run_objects must be a non-empty subset of object_names {names} "
            f"without repeats, got {list(given_run)}"
        )
    if detectors is None and set(run_objects) != set(names):
        raise ValueError(
            "run_objects needs detectors (one per object): each object's trials then run as "
            "their own batch, with the same noise as in the whole evaluation"
        )
    if detectors is not None:
        detectors = {name_of(k, names): v for k, v in detectors.items()}
        missing = [o for o in run_objects if o not in detectors]
        if missing:
            raise ValueError(f"detectors has no entry for objects {missing}")
    return run_objects, detectors


def _start(summary: dict, batch: Batch, ran, world: str, dt: float) -> None:
    """``summary["reachable"]`` and ``summary["start_not_in_view"]`` per condition, over the
    trials run (``ran`` (B,) bool)."""
    adverse = np.asarray(batch.adverse)
    conditions = summary["conditions"]
    reach = reachable(batch, world, dt)
    summary["reachable"] = {
        cond: float(np.mean(reach[ran & (adverse == (cond == "adverse"))])) for cond in conditions
    }
    # Trials whose sampler found no start with every keypoint in the image (TrialConfig's
    # candidates all failed): they run from the first candidate, and are counted here.
    in_view = np.asarray(batch.scenario.in_view, bool)
    summary["start_not_in_view"] = {
        cond: int(np.sum(ran & ~in_view & (adverse == (cond == "adverse")))) for cond in conditions
    }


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
    (:func:`jaxvs.evaluation.resolve_parts`); each part's name (a file's stem) keys its trials,
    its entries in ``summary["objects"]`` and ``per_object``, and ``detectors`` and
    ``run_objects`` (which may also give the parts as ``object_names`` does).

    ``summary["reachable"]`` is, per condition, the fraction of trials whose initial camera pose
    the arm reaches (1.0 for the free camera). ``K`` (3, 3) is the controllers' camera.
    ``detectors`` maps each object name to ``(factory, args)`` (see
    :func:`jaxvs.evaluation.run_method`), e.g. a keypoint-network plugin's ``scene_detectors``
    for rendered images and the trained network; each object's trials then run as their own
    batch (their own weights). ``detector``: one factory for all objects instead (e.g.
    ``SceneDetector(persistent=1.0)``). Default: the synthetic scene detector for all.

    ``run_objects`` (with ``detectors`` only): a shard of the evaluation. The batch is the whole
    evaluation's (every trial is the one it has in any batch:
    :func:`jaxvs.evaluation.trial_keys`), but only the trials of ``run_objects`` are run; the
    summary covers them, and the other trials' scores are zeros.
    :func:`jaxvs.evaluation.summarize_scores` merges the per-trial scores of shards that
    together ran every object.

    ``te_max`` (m) and ``re_max_deg`` (degrees): the camera-pose success rule
    (:func:`jaxvs.metrics.camera_success`, beside the paper's ADD rule) whose rate each entry
    reports as ``sr_camera``; the summary records both.

    Raises:
      ValueError: an argument :func:`check_arguments` refuses, bad parts, both ``detectors``
        and ``detector``, bad ``run_objects``, or a method whose detector mode no factory has;
        all before any trial runs, each message naming the argument.
    """
    check_arguments(methods, conditions, trials, world=world, gain=gain, chunk=chunk,
                    te_max=te_max, re_max_deg=re_max_deg)  # fmt: skip
    te_max, re_max_deg = camera_rule(te_max, re_max_deg)
    if detectors is not None and detector is not None:
        raise ValueError("give detectors (one per object) or detector (one for all), not both")
    models = resolve_parts(object_names)  # once: make_batch takes the models as they are
    names = [m.name for m in models]
    run_objects, detectors = _shard_of(names, run_objects, detectors)
    factories = (
        [scene_detector if detector is None else detector]
        if detectors is None
        else [detectors[o][0] for o in run_objects]
    )
    for m in methods:  # before any method runs: a mode no detector has
        for f in factories:
            detector_for(m, f)
    k_batch, k_run = jax.random.split(key)
    batch = make_batch(k_batch, models, conditions, trials, K=K)
    obj_id = np.asarray(batch.object_id)
    ran = np.isin(obj_id, [names.index(o) for o in run_objects])
    summary: dict = {"objects": names, "conditions": list(conditions), "trials": trials,
                     "te_max": te_max, "re_max_deg": re_max_deg}  # fmt: skip
    if set(run_objects) != set(names):
        summary["run_objects"] = run_objects
    _start(summary, batch, ran, world, cfg.dt)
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
    adverse = np.asarray(batch.adverse)
    summary["results"] = summarize_scores(per_trial, obj_id, adverse, names, conditions, ran)
    return summary, per_trial, examples, batch


def _run_per_object(method, batch: Batch, key, object_names, detectors, kw, run_objects):
    """:func:`jaxvs.evaluation.run_method` on each object's trials with its own detector (those
    of ``run_objects`` only); scores scattered back into batch order (zeros for the trials not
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
