"""The Panda eye-in-hand worlds (:func:`panda_world`): the arm stepped kinematically (an exact
first-order actuation lag, pure JAX) or by ``mjx.step``, behind :mod:`jaxvs.worlds`' contract."""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs.episodes.panda.arm import PandaConfig
from jaxvs.episodes.panda.ik import IKResult, solve_ik
from jaxvs.episodes.panda.kinematics import camera_pose, joint_velocity, object_pose
from jaxvs.episodes.panda.model import nominal_configuration, panda_model
from jaxvs.episodes.worlds import World
from jaxvs.lie import se3

__all__ = ["ArmState", "panda_world"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ArmState:
    """State of an arm world.

    Attributes:
      q, qdot: joint angles (7,) rad and velocities (7,) rad/s (kinematic backend; for the mjx
        backend they mirror ``data.qpos``/``data.qvel``).
      data: the ``mjx.Data`` (mjx backend) or None.
      ik_pos_err, ik_rot_err: residual of the initial IK, m and rad.
      ik_ok: the initial IK reached the trial's pose within tolerance.
    """

    q: jax.Array
    qdot: jax.Array
    data: object
    ik_pos_err: jax.Array
    ik_rot_err: jax.Array
    ik_ok: jax.Array


@xb.full_precision
def panda_world(
    dt_control: float = 1.0 / 30.0,
    substeps: int = 2,
    backend: str = "kinematic",
    cfg: PandaConfig = PandaConfig(),  # noqa: B008 (frozen)
    *,
    object_xml: str | None = None,
    asset_xml: str = "",
    occluders: Sequence[tuple[Sequence[float], Sequence[float]]] = (),
) -> World:
    """The Panda eye-in-hand world, ``World(reset, step, T_co)``.

    Args:
      dt_control: control period, s (the physics timestep is ``dt_control / substeps``; a
        ``step`` called with another ``dt`` splits that ``dt`` into ``substeps`` instead).
      substeps: physics steps per control step; the joint command is recomputed at each.
      backend: ``"kinematic"`` (pure JAX, exact first-order lag) or ``"mjx"`` (``mjx.step``).
      cfg: :class:`PandaConfig`.
      object_xml, asset_xml, occluders: scene content for the MJCF (mjx backend; see
        :func:`panda_xml`). The kinematic backend ignores them (they do not move).

    ``reset(trial)`` places the camera at the trial's initial ``T_co`` by :func:`solve_ik`
    (object at ``cfg.object_pos``), joints at rest; ``ArmState.ik_ok`` flags trials the arm
    cannot reach (their episode starts from the closest pose found, which ``T_co`` reports).
    """
    if backend not in ("kinematic", "mjx"):
        raise ValueError(f"backend must be 'kinematic' or 'mjx', got {backend!r}")
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")
    h_nominal = dt_control / substeps
    horizon = cfg.limit_horizon if cfg.limit_horizon is not None else 4.0 * cfg.lag + h_nominal
    nominal_configuration(cfg)  # fail early if the object is out of reach
    if backend == "kinematic":
        return _kinematic_world(cfg, substeps, horizon)
    model = panda_model(
        cfg,
        dt_control=dt_control,
        substeps=substeps,
        object_xml=object_xml,
        asset_xml=asset_xml,
        occluders=occluders,
    )
    return _mjx_world(cfg, model, dt_control, substeps, horizon)


def _T_co(cfg: PandaConfig, state: ArmState):
    """The true object pose (4, 4) in the camera frame, from the forward kinematics."""
    dtype = state.q.dtype
    T_wc = camera_pose(state.q, cfg)
    return se3.inverse(T_wc) @ object_pose(cfg, dtype)


def _initial_ik(cfg: PandaConfig, trial) -> IKResult:
    """The IK of the camera pose at the trial's initial ``T_co``, the object on the table."""
    dtype = trial.T_co.dtype
    T_wc = object_pose(cfg, dtype) @ se3.inverse(trial.T_co)
    return solve_ik(T_wc, cfg)


def _kinematic_world(cfg: PandaConfig, substeps: int, horizon: float) -> World:
    """Joint velocities follow their commands through a first-order lag, integrated exactly
    over each of ``substeps`` substeps (the module docstring's formulas)."""

    def reset(trial):
        ik = _initial_ik(cfg, trial)
        return ArmState(
            q=ik.q,
            qdot=jnp.zeros_like(ik.q),
            data=None,
            ik_pos_err=ik.pos_err,
            ik_rot_err=ik.rot_err,
            ik_ok=ik.ok,
        )

    def step(state: ArmState, v_c, dt):
        h = dt / substeps
        decay = math.exp(-h / cfg.lag)
        gain = cfg.lag * (1.0 - decay)

        def sub(carry, _):
            q, qd = carry
            u = joint_velocity(q, v_c, cfg, horizon)
            q = q + u * h + (qd - u) * gain
            qd = u + (qd - u) * decay
            return (q, qd), None

        (q, qd), _ = jax.lax.scan(sub, (state.q, state.qdot), None, length=substeps)
        return dataclasses.replace(state, q=q, qdot=qd)

    return World(reset=reset, step=step, T_co=functools.partial(_T_co, cfg))


def _mjx_world(cfg: PandaConfig, mj_model, dt_control: float, substeps: int, horizon) -> World:
    """The compiled ``mj_model`` stepped by ``mjx.step``, ``substeps`` per control step, the
    joint command recomputed at each."""
    from mujoco import mjx

    mx = mjx.put_model(mj_model, impl="jax")
    d_template = mjx.make_data(mx, impl="jax")

    def reset(trial):
        ik = _initial_ik(cfg, trial)
        dtype = ik.q.dtype
        data = d_template.replace(
            qpos=ik.q.astype(d_template.qpos.dtype),
            qvel=jnp.zeros_like(d_template.qvel),
            ctrl=jnp.zeros_like(d_template.ctrl),
        )
        return ArmState(
            q=ik.q,
            qdot=jnp.zeros((7,), dtype),
            data=data,
            ik_pos_err=ik.pos_err,
            ik_rot_err=ik.rot_err,
            ik_ok=ik.ok,
        )

    def step(state: ArmState, v_c, dt):
        model = mx
        if not (isinstance(dt, float | int) and abs(dt - dt_control) < 1e-12):
            model = mx.replace(opt=mx.opt.replace(timestep=jnp.asarray(dt / substeps)))

        def sub(data, _):
            q = data.qpos.astype(state.q.dtype)
            u = joint_velocity(q, v_c, cfg, horizon)
            data = mjx.step(model, data.replace(ctrl=u.astype(data.ctrl.dtype)))
            return data, None

        data, _ = jax.lax.scan(sub, state.data, None, length=substeps)
        dtype = state.q.dtype
        return dataclasses.replace(
            state, q=data.qpos.astype(dtype), qdot=data.qvel.astype(dtype), data=data
        )

    return World(reset=reset, step=step, T_co=functools.partial(_T_co, cfg))
