"""The arm in MuJoCo: the MJCF (:func:`panda_xml`), the compiled model with velocity actuators
(:func:`panda_model`, :func:`actuator_gains`) and what is solved once on it in C MuJoCo (the
nominal configuration, :func:`nominal_configuration`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from jaxvs import _backend as xb
from jaxvs.episodes.panda.arm import (
    _LINK_MASS,
    _LINK_RADIUS,
    C_MJCAM_CV,
    FLANGE_D,
    Q_MAX,
    Q_MIN,
    Q_READY,
    QDOT_MAX,
    PandaConfig,
    _joint_offsets,
    _mount,
    _rotz,
)

__all__ = ["panda_xml", "panda_model", "actuator_gains", "nominal_configuration"]


def _quat(C):
    """MuJoCo quaternion (w, x, y, z) of a rotation matrix (numpy)."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(C, dtype=np.float64).ravel())
    return q


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


_DEFAULT_OBJECT_XML = (
    '<geom name="object_geom" type="box" size="0.03 0.02 0.015" rgba="0.8 0.5 0.2 1" mass="0.1"/>'
)


@xb.full_precision
def panda_xml(
    cfg: PandaConfig = PandaConfig(),  # noqa: B008 (frozen)
    *,
    timestep: float = 1.0 / 60.0,
    kv: Sequence[float] | None = None,
    object_xml: str | None = None,
    asset_xml: str = "",
    occluders: Sequence[tuple[Sequence[float], Sequence[float]]] = (),
) -> str:
    """The MJCF of the arm, camera, table, object and occluders (a string).

    Args:
      cfg: :class:`PandaConfig`.
      timestep: physics timestep, s (``dt_control / substeps``).
      kv: velocity-actuator gains (7,), N m s/rad; None: 1.0 each (see :func:`panda_model`).
      object_xml: the object body's content (geoms, sites) in the object frame; None: a
        6 x 4 x 3 cm placeholder box. Meshes it names go in ``asset_xml``.
      asset_xml: extra ``<asset>`` children (meshes, textures) for ``object_xml``.
      occluders: ``(pos (3,), half_size (3,))`` per box occluder, world frame, m. Each is a mocap
        body ``occluder{i}`` (move it through ``data.mocap_pos``).
    """
    kv = np.ones(7) if kv is None else np.asarray(kv, float)
    lines = _xml_head(cfg, timestep, asset_xml)
    lines += _xml_arm(cfg)
    lines += _xml_scene(cfg, object_xml, occluders)
    lines += _xml_actuators(kv)
    return "\n".join(lines)


def _xml_head(cfg: PandaConfig, timestep: float, asset_xml: str) -> list[str]:
    """The MJCF's options, defaults and assets, the world body opened, its light and table."""
    tx, ty, tz = cfg.table_size
    ox, oy, _ = cfg.object_pos
    return [
        '<mujoco model="panda_eye_in_hand">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{timestep:.9g}" integrator="implicitfast">',
        '    <flag contact="disable" constraint="disable" gravity="disable"/>',
        "  </option>",
        f'  <visual><global offwidth="{cfg.width}" offheight="{cfg.height}"/></visual>',
        "  <default>",
        '    <geom contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1"/>',
        f'    <joint type="hinge" axis="0 0 1" armature="{cfg.armature:.9g}" damping="0"/>',
        "  </default>",
        f"  <asset>{asset_xml}</asset>",
        "  <worldbody>",
        '    <light name="top" pos="0.5 0 1.5" dir="0 0 -1" directional="true"/>',
        f'    <geom name="table" type="box" pos="{ox:.9g} {oy:.9g} {-tz:.9g}" '
        f'size="{tx:.9g} {ty:.9g} {tz:.9g}" rgba="0.45 0.35 0.3 1"/>',
    ]


def _xml_arm(cfg: PandaConfig) -> list[str]:
    """The arm's chain of bodies, from the base to the flange with the camera (its site
    ``camera`` in our frame, its MuJoCo camera ``eye``)."""
    offsets = _joint_offsets()
    C_fc, t_fc = _mount(cfg)
    C_fmj = C_fc @ C_MJCAM_CV
    lines = [
        f'    <body name="link0" pos="{_fmt(cfg.base_pos)}">',
        '      <geom type="cylinder" fromto="0 0 0 0 0 0.2" size="0.08" mass="4"/>',
    ]
    add = lines.append
    depth = 3
    for i, (t, C) in enumerate(offsets):
        ind = "  " * depth
        add(f'{ind}<body name="link{i + 1}" pos="{_fmt(t)}" quat="{_fmt(_quat(C))}">')
        add(f'{ind}  <joint name="joint{i + 1}" range="{Q_MIN[i]:.9g} {Q_MAX[i]:.9g}"/>')
        nxt = offsets[i + 1][0] if i + 1 < 7 else np.array([0.0, 0.0, FLANGE_D])
        r, m = _LINK_RADIUS[i], _LINK_MASS[i]
        if np.linalg.norm(nxt) > 1e-6:
            add(
                f'{ind}  <geom type="capsule" fromto="0 0 0 {_fmt(nxt)}" size="{r:.9g}" '
                f'mass="{m:.9g}"/>'
            )
        else:
            add(f'{ind}  <geom type="sphere" size="{r:.9g}" mass="{m:.9g}"/>')
        depth += 1
    ind = "  " * depth
    add(f'{ind}<body name="flange" pos="0 0 {FLANGE_D:.9g}">')
    add(f'{ind}  <geom type="box" pos="{_fmt(t_fc)}" size="0.045 0.0125 0.0125" mass="0.07"/>')
    add(f'{ind}  <site name="camera" pos="{_fmt(t_fc)}" quat="{_fmt(_quat(C_fc))}" size="0.005"/>')
    add(
        f'{ind}  <camera name="eye" pos="{_fmt(t_fc)}" quat="{_fmt(_quat(C_fmj))}" '
        f'fovy="{cfg.fovy_deg:.9g}"/>'
    )
    add(f"{ind}</body>")
    for d in range(depth - 1, 1, -1):
        add("  " * d + "</body>")
    return lines


def _xml_scene(cfg: PandaConfig, object_xml, occluders) -> list[str]:
    """The object's body, the occluders' mocap bodies, the world body closed."""
    C_wo = _rotz(cfg.object_yaw)
    lines = [
        f'    <body name="object" pos="{_fmt(cfg.object_pos)}" quat="{_fmt(_quat(C_wo))}">',
        "      " + (object_xml if object_xml is not None else _DEFAULT_OBJECT_XML),
        "    </body>",
    ]
    for k, (pos, half) in enumerate(occluders):
        lines.append(f'    <body name="occluder{k}" mocap="true" pos="{_fmt(pos)}">')
        lines.append(f'      <geom type="box" size="{_fmt(half)}" rgba="0.3 0.3 0.35 1"/>')
        lines.append("    </body>")
    lines.append("  </worldbody>")
    return lines


def _xml_actuators(kv) -> list[str]:
    """One velocity actuator per joint, gain ``kv[i]``, its range the velocity limit."""
    lines = ["  <actuator>"]
    for i in range(7):
        lines.append(
            f'    <velocity name="act{i + 1}" joint="joint{i + 1}" kv="{kv[i]:.9g}" '
            f'ctrlrange="{-QDOT_MAX[i]:.9g} {QDOT_MAX[i]:.9g}"/>'
        )
    lines += ["  </actuator>", "</mujoco>"]
    return lines


@xb.full_precision
def actuator_gains(cfg: PandaConfig = PandaConfig(), q=None) -> np.ndarray:  # noqa: B008 (frozen)
    """``kv_i = M_ii(q) / lag`` (7,) with the joint-space inertia of the MJCF at ``q``
    (default: :func:`nominal_configuration`), so each joint alone has time constant ``lag``."""
    import mujoco

    m = mujoco.MjModel.from_xml_string(panda_xml(cfg))
    d = mujoco.MjData(m)
    d.qpos[:] = nominal_configuration(cfg) if q is None else np.asarray(q)
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    try:
        mujoco.mj_fullM(m, d, M)  # MuJoCo >= 3.4
    except TypeError:
        mujoco.mj_fullM(m, M, d.qM)
    return np.diag(M)[:7] / cfg.lag


@xb.full_precision
def panda_model(
    cfg: PandaConfig = PandaConfig(),  # noqa: B008 (frozen)
    *,
    dt_control: float = 1.0 / 30.0,
    substeps: int = 2,
    object_xml: str | None = None,
    asset_xml: str = "",
    occluders: Sequence[tuple[Sequence[float], Sequence[float]]] = (),
):
    """The compiled ``mujoco.MjModel`` (timestep ``dt_control / substeps``, gains from
    :func:`actuator_gains`)."""
    import mujoco

    xml = panda_xml(
        cfg,
        timestep=dt_control / substeps,
        kv=actuator_gains(cfg),
        object_xml=object_xml,
        asset_xml=asset_xml,
        occluders=occluders,
    )
    return mujoco.MjModel.from_xml_string(xml)


_NOMINAL_CACHE: dict = {}


def _ik_mujoco(cfg: PandaConfig, q, C_t, p_t, iterations: int = 200):
    """DLS IK in C MuJoCo (float64, ``mj_kinematics`` + ``mj_jacSite`` on the camera site)."""
    import mujoco

    m = mujoco.MjModel.from_xml_string(panda_xml(cfg))
    d = mujoco.MjData(m)
    site = m.site("camera").id
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    lo, hi = Q_MIN + cfg.limit_margin, Q_MAX - cfg.limit_margin
    q = np.asarray(q, float).copy()
    e = np.zeros(6)
    for _ in range(iterations):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        C = d.site_xmat[site].reshape(3, 3)
        dC = C_t @ C.T
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, dC.ravel())
        e_r = np.zeros(3)
        mujoco.mju_quat2Vel(e_r, quat, 1.0)
        e = np.concatenate([p_t - d.site_xpos[site], e_r])
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, jp, jr, site)
        J = np.vstack([jp, jr])
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), e)
        dq /= max(np.max(np.abs(dq)) / 0.3, 1.0)
        q = np.clip(q + dq, lo, hi)
    return q, np.linalg.norm(e[:3]), np.linalg.norm(e[3:])


@xb.full_precision
def nominal_configuration(
    cfg: PandaConfig = PandaConfig(),  # noqa: B008 (frozen)
    height: float = 0.30,
) -> np.ndarray:
    """Joint angles (7,) with the camera ``height`` m straight above the object, looking down
    (``C_oc = diag(1, -1, -1)``, as :func:`jaxvs.trials.camera_above`), solved once by IK from
    Franka's ready pose with the wrist rotated so that the camera's x is the object's x."""
    key = (cfg.camera_pos, cfg.camera_yaw, cfg.base_pos, cfg.object_pos, cfg.object_yaw, height)
    if key in _NOMINAL_CACHE:
        return _NOMINAL_CACHE[key].copy()
    C_oc = np.diag([1.0, -1.0, -1.0])
    C_wo = _rotz(cfg.object_yaw)
    C_t = C_wo @ C_oc
    p_t = np.asarray(cfg.object_pos) + C_wo @ np.array([0.0, 0.0, height])
    q = Q_READY.copy()
    q[6] = np.clip(cfg.object_yaw - cfg.camera_yaw, Q_MIN[6] + 0.1, Q_MAX[6] - 0.1)
    q, pe, re = _ik_mujoco(cfg, q, C_t, p_t)
    if float(pe) > 1e-6 or float(re) > 1e-6:
        raise ValueError(
            f"the nominal camera pose {height} m above the object at {cfg.object_pos} is out of "
            f"reach (IK residual {float(pe) * 1000:.1f} mm, {np.rad2deg(float(re)):.2f} deg)"
        )
    _NOMINAL_CACHE[key] = q
    return q.copy()
