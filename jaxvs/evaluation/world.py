"""The world an evaluation runs in, by name (:data:`WORLDS`): the free-flying camera or the
Panda arm, and which trials' initial poses the arm reaches."""

from __future__ import annotations

import jax
import numpy as np

from jaxvs.episodes import servo, worlds
from jaxvs.evaluation.batch import Batch

__all__ = ["WORLDS", "default_world", "make_world", "reachable"]

_DEFAULT_CFG = servo.EpisodeConfig()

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
