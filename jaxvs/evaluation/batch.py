"""The trials of an evaluation as data: one :class:`Batch` of objects x conditions x trials,
each trial's random numbers derived from its identity alone (:func:`trial_keys`), drawn in the
paper's camera (:data:`D435_K`)."""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs._checks import int_at_least
from jaxvs.episodes import scenarios
from jaxvs.episodes.trials import TrialConfig
from jaxvs.sensing import camera, objects

__all__ = [
    "D435_K",
    "intrinsics",
    "Batch",
    "resolve_parts",
    "trial_keys",
    "make_batch",
]

D435_K = camera.D435_K
"""RealSense D435 colour intrinsics at 640x480 (px), the paper's camera
(:data:`jaxvs.camera.D435_K`)."""


def intrinsics() -> jax.Array:
    """The default camera ``K`` (3, 3)."""
    fx, _, cx = D435_K[0]
    return camera.intrinsics(fx, D435_K[1][1], cx, D435_K[1][2])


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


def name_of(spec, names: list[str]) -> str | object:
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


def distinct(names: list, given, arg: str) -> list:
    """``names`` if it holds at least one name and none twice, else a ValueError naming ``arg``
    and showing ``given`` (what the caller passed)."""
    if not names:
        raise ValueError(f"{arg} must name at least one, got {list(given)}")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"{arg} must not repeat a name, got {list(given)} ({twice} repeated)")
    return names


def check_conditions(conditions: Sequence[str]) -> list[str]:
    """``conditions`` as a list: at least one, none twice, each one of
    :data:`jaxvs.scenarios.CONDITIONS`, or a ValueError naming ``conditions``."""
    conditions = distinct(list(conditions), conditions, "conditions")
    for cond in conditions:
        if cond not in scenarios.CONDITIONS:
            raise ValueError(f"conditions must be among {list(scenarios.CONDITIONS)}, got {cond!r}")
    return conditions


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

    Raises:
      ValueError: ``trials`` not an int >= 1, bad parts (:func:`resolve_parts`), or
        ``conditions`` empty, repeated or unknown; each message names the argument.
    """
    trials = int_at_least(trials, "trials", 1)
    models = resolve_parts(object_names)  # models pass through: resolved once, by evaluate
    conditions = check_conditions(conditions)
    K = jnp.asarray(K, dtype)
    parts = []
    for i, obj in enumerate(models):
        name = obj.name
        X = jnp.asarray(obj.keypoints, dtype)
        pts = jnp.asarray(_model_points(obj), dtype)
        for cond in conditions:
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
