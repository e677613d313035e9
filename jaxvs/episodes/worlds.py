"""Worlds the episode engine can servo in: ``World(reset, step, T_co)``, pure functions.

- ``reset(trial) -> state``: the world at the trial's initial pose.
- ``step(state, v_c, dt) -> state``: apply a camera twist ``v_c = [v_p, w]`` (6,) (m/s, rad/s,
  camera frame) for ``dt`` seconds.
- ``T_co(state) -> (4, 4)``: the true object pose in the camera frame (what a sensor sees).
- ``limit(v_c) -> v_c`` (optional, None if the world has none): the twist the world executes for
  a commanded one, where that is a function of the command alone (the free camera's per-axis
  clamp). :func:`jaxvs.servo.episode` sends the limited twist and tells the controller
  (``Controller.applied``), so the EKF's motion prior is the twist the camera moved with, as
  ``jaxvs serve`` makes it the twist after its own limits. The Panda worlds have none: their
  joint limits and actuation lag act on the joint state, and what they leave of the command is
  the process noise's.

``free_camera`` is the kinematic free-flying camera of ViSP's ``vpSimulatorCamera``: the twist is
integrated exactly on SE(3), ``T_wc <- T_wc exp(v_c dt)``, i.e. ``T_co <- exp(-v_c dt) T_co`` for a
static object. (The EKF's motion model is the first-order version of this, ``t' = R t - v_p dt``;
the difference, ``(J_l(-w dt) - I) v_p dt``, is second order in ``dt`` and is left to the process
noise, exactly as on a real robot.) Optional per-axis velocity limits act on the command in one
of two ways (``saturation``): ``"clip"`` clamps each axis on its own, so a clamped twist turns
towards the box's corner; ``"uniform"`` scales the whole twist by one factor and keeps its
direction, as ViSP's ``vpRobot::saturateVelocities`` and ``jaxvs serve``
(:func:`jaxvs.bridge.limit_velocity`) do (:func:`jaxvs.control.saturate`). The default is
``"clip"``, the saturation of the paper's tables (docs/results.md, "Velocity saturation").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs import control
from jaxvs._checks import choice, finite_positive
from jaxvs.lie import se3

__all__ = ["World", "FreeCameraState", "free_camera", "SATURATIONS"]

SATURATIONS = ("clip", "uniform")
"""How :func:`free_camera` applies its limits: per axis, or one factor for the whole twist."""


class World(NamedTuple):
    reset: Callable[[Any], Any]
    step: Callable[[Any, jax.Array, Any], Any]
    T_co: Callable[[Any], jax.Array]
    limit: Callable[[jax.Array], jax.Array] | None = None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FreeCameraState:
    """The free camera's state: the true ``T_co`` (4, 4)."""

    T_co: jax.Array


@xb.full_precision
def free_camera(
    max_linear: float | None = None,
    max_angular: float | None = None,
    *,
    saturation: str = "clip",
) -> World:
    """Kinematic free-flying camera; optional per-axis limits (m/s on each of ``v_p``'s axes,
    rad/s on each of ``w``'s) on every command (``World.limit``; ``step`` applies them too, so a
    command may be given limited or not).

    ``saturation``: ``"clip"`` clamps each axis to its limit; ``"uniform"`` scales the whole
    twist by the one factor that brings every axis inside its limit (ViSP's
    ``vpRobot::saturateVelocities``; :func:`jaxvs.control.saturate`), keeping its direction.

    Raises:
      ValueError: a limit that is neither None nor a finite number > 0, or a ``saturation`` not
        in :data:`SATURATIONS`.
    """
    for name, lim in (("max_linear", max_linear), ("max_angular", max_angular)):
        if lim is not None:
            finite_positive(lim, name, " (or None: no limit)")
    choice(saturation, "saturation", SATURATIONS)
    inf = float("inf")
    v_max = [inf if max_linear is None else float(max_linear)] * 3
    v_max += [inf if max_angular is None else float(max_angular)] * 3

    def reset(trial):
        return FreeCameraState(T_co=trial.T_co)

    def limit(v_c):
        v_c = jnp.asarray(v_c)
        if saturation == "uniform":
            return control.saturate(v_c, v_max)  # checked above; cast to v_c.dtype there
        if max_linear is not None:
            v_c = v_c.at[:3].set(jnp.clip(v_c[:3], -max_linear, max_linear))
        if max_angular is not None:
            v_c = v_c.at[3:].set(jnp.clip(v_c[3:], -max_angular, max_angular))
        return v_c

    def step(state, v_c, dt):
        T = se3.exp(-limit(v_c) * dt) @ state.T_co
        return FreeCameraState(T_co=T)

    has_limits = max_linear is not None or max_angular is not None
    return World(reset=reset, step=step, T_co=lambda s: s.T_co, limit=limit if has_limits else None)
