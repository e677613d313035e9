"""Scenarios: a trial (initial and desired pose) plus its scene (occluders, distractor, rates).

Everything that varies between trials is data in a :class:`Scenario` pytree, so one compiled
program runs every object, condition and trial of an evaluation (vmapped, and sharded over
devices for large runs).

Scenes, object frame (z up, the object on the table around the origin):

- ``normal``: no occluder, no distractor effect, :data:`jaxvs.detector.NORMAL` rates.
- ``adverse``: two box occluders, one standing on the table 5-9 cm from the object (6-14 cm
  tall, 1-2.5 cm half widths) and one floating 5-10 cm above the table, 2-5 cm off-centre
  (0.8-1.5 cm half widths, like a hand or a tool reaching into view); a distractor point on the
  table 4-10 cm away; :data:`jaxvs.detector.ADVERSE` rates.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs._checks import as_float, int_at_least
from jaxvs.episodes import trials
from jaxvs.lie import so3
from jaxvs.sensing import detector, raycast

__all__ = ["Scenario", "CONDITIONS", "sample", "sample_batch"]

CONDITIONS = ("normal", "adverse")
_DEFAULT = trials.TrialConfig()


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """One trial with its scene. ``T_co``, ``T_cdo`` (4, 4); ``in_view``; ``occluders``
    (:class:`jaxvs.raycast.Boxes`, 2 boxes); ``distractor`` (3,) m; ``conditions``
    (:class:`jaxvs.detector.Conditions`); ``adverse`` (bool)."""

    T_co: jax.Array
    T_cdo: jax.Array
    in_view: jax.Array
    occluders: raycast.Boxes
    distractor: jax.Array
    conditions: detector.Conditions
    adverse: jax.Array


def _occluders(key, dtype):
    k = jax.random.split(key, 7)
    ang = jax.random.uniform(k[0], (2,), dtype, 0.0, 2 * jnp.pi)
    r = jnp.stack(
        [
            jax.random.uniform(k[1], (), dtype, 0.05, 0.09),
            jax.random.uniform(k[2], (), dtype, 0.02, 0.05),
        ]
    )
    height = jax.random.uniform(k[3], (), dtype, 0.06, 0.14)
    half_stand = jnp.concatenate(
        [jax.random.uniform(k[4], (2,), dtype, 0.01, 0.025), (0.5 * height)[None]]
    )
    half_float = jax.random.uniform(k[5], (3,), dtype, 0.008, 0.015)
    z_float = jax.random.uniform(k[6], (), dtype, 0.05, 0.10)
    centre = jnp.stack(
        [
            jnp.stack([r[0] * jnp.cos(ang[0]), r[0] * jnp.sin(ang[0]), 0.5 * height]),
            jnp.stack([r[1] * jnp.cos(ang[1]), r[1] * jnp.sin(ang[1]), z_float]),
        ]
    )
    yaw = jnp.stack([ang[0], ang[1]])
    C = jax.vmap(so3.exp)(jnp.stack([jnp.zeros_like(yaw), jnp.zeros_like(yaw), yaw], -1))
    return raycast.Boxes(
        centre=centre,
        half=jnp.stack([half_stand, half_float]),
        C=C,
        valid=jnp.ones((2,), bool),
    )


@xb.full_precision
def sample(key, X_o, K, adverse, cfg: trials.TrialConfig = _DEFAULT) -> Scenario:
    """One scenario; ``adverse`` is a bool (traced is fine: both scenes are drawn and selected)."""
    X_o = as_float(X_o, "X_o", ("N", 3))
    dtype = X_o.dtype
    k_trial, k_occ, k_d = jax.random.split(key, 3)
    tr = trials.sample(k_trial, X_o, K, cfg)
    adverse = jnp.asarray(adverse, bool)
    occ = _occluders(k_occ, dtype)
    occ = dataclasses.replace(occ, valid=occ.valid & adverse)
    a, r = jax.random.uniform(k_d, (2,), dtype, jnp.array([0.0, 0.04]), jnp.array([6.3, 0.10]))
    distractor = jnp.stack([r * jnp.cos(a), r * jnp.sin(a), jnp.zeros_like(r)])
    cond = jax.tree.map(
        lambda n, v: jnp.where(adverse, jnp.asarray(v, dtype), jnp.asarray(n, dtype)),
        detector.NORMAL,
        detector.ADVERSE,
    )
    return Scenario(
        T_co=tr.T_co,
        T_cdo=tr.T_cdo,
        in_view=tr.in_view,
        occluders=occ,
        distractor=distractor,
        conditions=cond,
        adverse=adverse,
    )


@xb.full_precision
def sample_batch(key, n: int, X_o, K, adverse, cfg: trials.TrialConfig = _DEFAULT):
    """``n`` scenarios of one object and condition (one key each from ``key``)."""
    int_at_least(n, "n", 0)
    return jax.vmap(lambda k: sample(k, X_o, K, adverse, cfg))(jax.random.split(key, n))
