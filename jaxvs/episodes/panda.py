"""A Franka Emika Panda with an eye-in-hand camera: MJCF, kinematics, IK, and two arm worlds.

Kinematics (Franka's documented parameters, Craig's modified Denavit-Hartenberg convention): joint
``i`` sits in frame ``i = frame_{i-1} RotX(alpha_i) TransX(a_i) RotZ(q_i) TransZ(d_i)`` with

====  ========  =======  ========
 i     a (m)     d (m)    alpha
====  ========  =======  ========
 1     0         0.333    0
 2     0         0        -pi/2
 3     0         0.316    pi/2
 4     0.0825    0        pi/2
 5     -0.0825   0.384    -pi/2
 6     0         0        pi/2
 7     0.088     0        pi/2
 F     0         0.107    0
====  ========  =======  ========

and the flange ``F`` 0.107 m along joint 7's axis. Joint limits and joint velocity limits are the
datasheet's (:data:`Q_MIN`, :data:`Q_MAX`, :data:`QDOT_MAX`). The camera is rigidly mounted on the
flange (:class:`PandaConfig`, ``camera_pos``, ``camera_yaw``) with its optical axis along the
flange z, RealSense D435 colour intrinsics (640x480, ``fx = fy = 615`` px, so MuJoCo's
``fovy = 2 atan(240 / 615)`` = 42.6 deg).

Camera frames. Ours is OpenCV/ViSP's (x right, y down, z forward). A MuJoCo camera looks along its
-z with y up, x right. The two share x and differ by a half-turn about it:
``C_mj_cv = diag(1, -1, -1)`` (:data:`C_MJCAM_CV`, its own inverse), so
``C_w_cv = cam_xmat @ diag(1, -1, -1)``. The MJCF also carries a site ``camera`` whose frame *is*
ours, so ``site_xmat``/``mj_jacSite`` give our camera frame directly.

Dynamics. Velocity actuators (``force = kv (u - qdot)``) with gains ``kv_i = M_ii(q_nominal) / lag``
(``lag`` = the actuation time constant, 30 ms by default), gravity off (Franka's controller
compensates it), contacts and constraints off (they do not matter for an arm servoing in free
space), ``implicitfast`` integration (unconditionally stable for the actuator damping). With
constraints off MuJoCo does not enforce joint limits: :func:`joint_velocity` does, by bounding each
joint's command by its distance to the limit (see there), and by the datasheet velocity limits.

Twists to joint velocities (:func:`joint_velocity`). The camera twist ``v_c = [v_p, w]`` (camera
frame, as :func:`jaxvs.worlds.free_camera` reads it: ``T_wc <- T_wc exp(v_c dt)``) is mapped by
damped least squares on the camera-frame (body) Jacobian :func:`camera_jacobian`, joints that
would run into a limit are saturated and the rest re-solved, and the result is scaled uniformly
(direction kept) under the velocity limits. It is re-evaluated at every physics substep with the
twist held, as Franka's 1 kHz loop does with the last camera-frame command of ViSP's
``vpRobotFranka::setVelocity(CAMERA_FRAME, v)``.

Worlds (:func:`panda_world`, the ``World(reset, step, T_co)`` contract of :mod:`jaxvs.worlds`):

- ``backend="kinematic"``: pure JAX. Joint velocities follow their commands through a first-order
  lag integrated exactly over each substep,
  ``qdot(t) = u + (qdot_0 - u) e^{-t/lag}``, ``q(t) = q_0 + u t + (qdot_0 - u) lag (1 - e^{-t/lag})``.
- ``backend="mjx"``: the same model stepped by ``mjx.step`` (inertia, coupling, Coriolis, the
  discrete actuator response).

``reset(trial)`` solves inverse kinematics (:func:`solve_ik`) for the trial's initial ``T_co``
with the object fixed on the table, and reports the residual. Both worlds read ``T_co`` from the
pure-JAX forward kinematics (:func:`camera_pose`), validated against ``mj_kinematics`` in the
tests.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs.episodes.worlds import World
from jaxvs.lie import se3, so3

__all__ = [
    "DH",
    "FLANGE_D",
    "Q_MIN",
    "Q_MAX",
    "QDOT_MAX",
    "Q_READY",
    "C_MJCAM_CV",
    "PandaConfig",
    "ArmState",
    "IKResult",
    "panda_xml",
    "panda_model",
    "actuator_gains",
    "object_pose",
    "link_frames",
    "camera_pose",
    "camera_jacobian",
    "joint_velocity",
    "solve_ik",
    "nominal_configuration",
    "panda_world",
]

# (a, d, alpha) per joint, Craig's modified DH as in Franka's documentation.
DH = np.array(
    [
        [0.0, 0.333, 0.0],
        [0.0, 0.0, -np.pi / 2],
        [0.0, 0.316, np.pi / 2],
        [0.0825, 0.0, np.pi / 2],
        [-0.0825, 0.384, -np.pi / 2],
        [0.0, 0.0, np.pi / 2],
        [0.088, 0.0, np.pi / 2],
    ]
)
FLANGE_D = 0.107
Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
QDOT_MAX = np.array([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100])
Q_READY = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
C_MJCAM_CV = np.diag([1.0, -1.0, -1.0])

# Link masses (kg), Franka's published dynamic identification (rounded); link 0 is fixed.
_LINK_MASS = (4.97, 0.646, 3.23, 3.59, 1.23, 1.67, 0.735)
_LINK_RADIUS = (0.06, 0.06, 0.06, 0.055, 0.055, 0.05, 0.045)


@dataclasses.dataclass(frozen=True)
class PandaConfig:
    """Static description of the arm, the camera mount, the scene and the low-level control.

    Attributes:
      camera_pos: camera centre in the flange frame, m (beside the hand, below the flange face).
      camera_yaw: rotation of the camera about the flange z, rad (0: camera x = flange x).
      base_pos: robot base in the world, m (the world is the table frame, z up, top at 0).
      object_pos: object origin in the world, m.
      object_yaw: object rotation about the world z, rad.
      table_size: table half-sizes, m (the top at z = 0, centred under the object).
      fx, fy, width, height: camera intrinsics (px) for the MuJoCo camera's ``fovy``
        (``fx = fy`` assumed; MuJoCo cameras have square pixels).
      lag: actuation time constant, s (velocity tracking of the joints).
      armature: reflected rotor inertia per joint, kg m^2.
      damping: damping ``lambda`` of the twist-to-joint DLS (units of the Jacobian, m and rad).
      velocity_fraction: commands are kept under this fraction of the datasheet velocity
        limits (the headroom absorbs the inertial coupling of the mjx backend, whose joints
        overshoot their commands by up to ~6% under aggressive twists).
      limit_margin: joints are kept this far (rad) inside their limits.
      limit_horizon: a joint's command is bounded by (distance to its limit - margin) / horizon
        (s); None: ``4 lag + dt_substep``, which with the first-order lag does not overshoot.
      ik_iterations, ik_damping: the IK's fixed iteration count and DLS damping.
      ik_tol_pos, ik_tol_rot: residuals (m, rad) under which the IK counts as solved.
    """

    camera_pos: tuple[float, float, float] = (0.05, 0.0, 0.03)
    camera_yaw: float = 0.0
    base_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    object_pos: tuple[float, float, float] = (0.5, 0.0, 0.015)
    object_yaw: float = 0.0
    table_size: tuple[float, float, float] = (0.8, 0.8, 0.02)
    fx: float = 615.0
    fy: float = 615.0
    width: int = 640
    height: int = 480
    lag: float = 0.03
    armature: float = 0.1
    damping: float = 0.01
    velocity_fraction: float = 0.9
    limit_margin: float = 0.02
    limit_horizon: float | None = None
    ik_iterations: int = 40
    ik_damping: float = 0.02
    ik_tol_pos: float = 1e-4
    ik_tol_rot: float = 1e-3

    @property
    def fovy_deg(self) -> float:
        return math.degrees(2.0 * math.atan(0.5 * self.height / self.fy))


# --------------------------------------------------------------------------------------------
# MJCF


def _rotx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rotz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat(C):
    """MuJoCo quaternion (w, x, y, z) of a rotation matrix (numpy)."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(C, dtype=np.float64).ravel())
    return q


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def _joint_offsets():
    """Per joint: translation (3,) and rotation (3, 3) of frame i in frame i-1 at q_i = 0."""
    out = []
    for a, d, alpha in DH:
        C = _rotx(alpha)
        out.append((np.array([a, 0.0, 0.0]) + C @ np.array([0.0, 0.0, d]), C))
    return out


def _mount(cfg: PandaConfig):
    """Camera (ours) in the flange frame: ``C_fc`` (3, 3), ``t_fc`` (3,)."""
    return _rotz(cfg.camera_yaw), np.asarray(cfg.camera_pos, float)


_DEFAULT_OBJECT_XML = (
    '<geom name="object_geom" type="box" size="0.03 0.02 0.015" rgba="0.8 0.5 0.2 1" mass="0.1"/>'
)


@xb.full_precision
def panda_xml(
    cfg: PandaConfig = PandaConfig(),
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
    offsets = _joint_offsets()
    C_fc, t_fc = _mount(cfg)
    C_fmj = C_fc @ C_MJCAM_CV
    lines = []
    add = lines.append
    add('<mujoco model="panda_eye_in_hand">')
    add('  <compiler angle="radian" autolimits="true"/>')
    add(f'  <option timestep="{timestep:.9g}" integrator="implicitfast">')
    add('    <flag contact="disable" constraint="disable" gravity="disable"/>')
    add("  </option>")
    add(f'  <visual><global offwidth="{cfg.width}" offheight="{cfg.height}"/></visual>')
    add("  <default>")
    add('    <geom contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1"/>')
    add(f'    <joint type="hinge" axis="0 0 1" armature="{cfg.armature:.9g}" damping="0"/>')
    add("  </default>")
    add(f"  <asset>{asset_xml}</asset>")
    add("  <worldbody>")
    add('    <light name="top" pos="0.5 0 1.5" dir="0 0 -1" directional="true"/>')
    tx, ty, tz = cfg.table_size
    ox, oy, _ = cfg.object_pos
    add(
        f'    <geom name="table" type="box" pos="{ox:.9g} {oy:.9g} {-tz:.9g}" '
        f'size="{tx:.9g} {ty:.9g} {tz:.9g}" rgba="0.45 0.35 0.3 1"/>'
    )
    add(f'    <body name="link0" pos="{_fmt(cfg.base_pos)}">')
    add('      <geom type="cylinder" fromto="0 0 0 0 0 0.2" size="0.08" mass="4"/>')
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
    C_wo = _rotz(cfg.object_yaw)
    add(f'    <body name="object" pos="{_fmt(cfg.object_pos)}" quat="{_fmt(_quat(C_wo))}">')
    add("      " + (object_xml if object_xml is not None else _DEFAULT_OBJECT_XML))
    add("    </body>")
    for k, (pos, half) in enumerate(occluders):
        add(f'    <body name="occluder{k}" mocap="true" pos="{_fmt(pos)}">')
        add(f'      <geom type="box" size="{_fmt(half)}" rgba="0.3 0.3 0.35 1"/>')
        add("    </body>")
    add("  </worldbody>")
    add("  <actuator>")
    for i in range(7):
        add(
            f'    <velocity name="act{i + 1}" joint="joint{i + 1}" kv="{kv[i]:.9g}" '
            f'ctrlrange="{-QDOT_MAX[i]:.9g} {QDOT_MAX[i]:.9g}"/>'
        )
    add("  </actuator>")
    add("</mujoco>")
    return "\n".join(lines)


@xb.full_precision
def actuator_gains(cfg: PandaConfig = PandaConfig(), q=None) -> np.ndarray:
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
    cfg: PandaConfig = PandaConfig(),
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


# --------------------------------------------------------------------------------------------
# Kinematics (pure JAX)


def _consts(dtype):
    offsets = _joint_offsets()
    t = jnp.asarray(np.stack([o[0] for o in offsets]), dtype)
    C = jnp.asarray(np.stack([o[1] for o in offsets]), dtype)
    return t, C


def _mm(a, b):
    return xb.matmul(a, b)


def _mv(a, x):
    return xb.matvec(a, x)


@xb.full_precision
def link_frames(q, cfg: PandaConfig = PandaConfig()):
    """World frames of the 7 joints and of our camera at joint angles ``q`` (7,).

    Returns ``(C_j (7, 3, 3), p_j (7, 3), C_wc (3, 3), p_wc (3,))``: joint ``i``'s rotation axis is
    ``C_j[i, :, 2]`` through ``p_j[i]``.
    """
    q = jnp.asarray(q)
    dtype = q.dtype if jnp.issubdtype(q.dtype, jnp.floating) else jnp.float32
    q = q.astype(dtype)
    t_off, C_off = _consts(dtype)
    C_fc, t_fc = (jnp.asarray(x, dtype) for x in _mount(cfg))
    C = jnp.eye(3, dtype=dtype)
    p = jnp.asarray(cfg.base_pos, dtype)
    Cs, ps = [], []
    for i in range(7):
        p = p + _mv(C, t_off[i])
        c, s = jnp.cos(q[i]), jnp.sin(q[i])
        z, o = jnp.zeros_like(c), jnp.ones_like(c)
        Rz = jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])
        C = _mm(C, _mm(C_off[i], Rz))
        Cs.append(C)
        ps.append(p)
    p_f = p + C[:, 2] * FLANGE_D
    return jnp.stack(Cs), jnp.stack(ps), _mm(C, C_fc), p_f + _mv(C, t_fc)


@xb.full_precision
def camera_pose(q, cfg: PandaConfig = PandaConfig()):
    """``T_wc`` (4, 4): our camera frame (x right, y down, z forward) in the world at ``q`` (7,)."""
    _, _, C_wc, p_wc = link_frames(q, cfg)
    return se3.from_rt(C_wc, p_wc)


def _jacobian_world(q, cfg):
    """World-frame Jacobian (6, 7) ``[d p_wc; omega_w]`` at ``q`` and the camera frame."""
    Cj, pj, C_wc, p_wc = link_frames(q, cfg)
    z = Cj[:, :, 2]
    Jp = jnp.cross(z, p_wc[None, :] - pj)
    return jnp.concatenate([Jp.T, z.T], axis=0), C_wc, p_wc


@xb.full_precision
def camera_jacobian(q, cfg: PandaConfig = PandaConfig()):
    """Camera-frame (body) Jacobian ``J_c`` (6, 7): ``v_c = J_c qdot`` with ``v_c = [v_p, w]``
    the camera's twist in its own frame (the convention of :func:`jaxvs.worlds.free_camera`).

    ``J_c = blockdiag(C_wc^T, C_wc^T) [z_i x (p_c - p_i); z_i]`` over the joints' world axes
    ``z_i`` through ``p_i``.
    """
    J, C_wc, _ = _jacobian_world(q, cfg)
    Ct = C_wc.T
    return jnp.concatenate([_mm(Ct, J[:3]), _mm(Ct, J[3:])], axis=0)


def _dls(J, e, lam2, cols=None):
    """``J^T (J J^T + lam2 I)^-1 e`` with optional column mask (7,) (masked joints get 0)."""
    if cols is not None:
        J = J * cols[None, :]
    A = _mm(J, J.T) + lam2 * jnp.eye(6, dtype=J.dtype)
    return _mv(J.T, _mv(xb.spd_inverse(A), e))


@xb.full_precision
def joint_velocity(q, v_c, cfg: PandaConfig = PandaConfig(), horizon: float | None = None):
    """Joint velocity command (7,) for the camera twist ``v_c`` (6,) (camera frame) at ``q`` (7,).

    1. Damped least squares ``u = J_c^T (J_c J_c^T + lambda^2 I)^-1 v_c`` (:func:`camera_jacobian`).
    2. Joint-limit avoidance: each joint's command is bounded to
       ``[(q_min + m - q) / h, (q_max - m - q) / h]`` (margin ``m``, horizon ``h``), clipped to the
       velocity limits. Joints whose command exceeds a bound tighter than its velocity limit are
       held at that bound and the remaining twist is re-solved with the other joints.
    3. Velocity limits: the command is scaled uniformly (its direction kept) so that
       ``|u_i| <= velocity_fraction qdot_max_i``, then clipped to the bounds of step 2.

    With a first-order actuation lag ``tau``, a horizon ``h >= 4 tau`` makes the approach to
    a limit critically damped or slower: the joint does not overshoot ``q_max - m``.
    """
    q = jnp.asarray(q)
    dtype = q.dtype
    v_c = jnp.asarray(v_c, dtype)
    if horizon is None:
        horizon = cfg.limit_horizon if cfg.limit_horizon is not None else 4.0 * cfg.lag
    lo_q, hi_q = jnp.asarray(Q_MIN, dtype), jnp.asarray(Q_MAX, dtype)
    vmax = jnp.asarray(QDOT_MAX * cfg.velocity_fraction, dtype)
    m = cfg.limit_margin
    upper = jnp.clip((hi_q - m - q) / horizon, -vmax, vmax)
    lower = jnp.clip((lo_q + m - q) / horizon, -vmax, vmax)
    J = camera_jacobian(q, cfg)
    lam2 = cfg.damping**2
    u = _dls(J, v_c, lam2)
    sat = ((u > upper) & (upper < vmax)) | ((u < lower) & (lower > -vmax))
    u_sat = jnp.where(sat, jnp.clip(u, lower, upper), 0.0)
    free = (~sat).astype(dtype)
    u_free = _dls(J, v_c - _mv(J, u_sat), lam2, free)
    u = jnp.where(sat, u_sat, u_free)
    ratio = jnp.max(jnp.abs(u) / vmax)
    u = u / jnp.maximum(ratio, 1.0)
    return jnp.clip(u, lower, upper)


# --------------------------------------------------------------------------------------------
# Inverse kinematics


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class IKResult:
    """``q`` (7,) joint angles, ``pos_err`` (m) and ``rot_err`` (rad) of the camera pose reached,
    ``ok`` both under the configured tolerances (and the joints inside their limits)."""

    q: jax.Array
    pos_err: jax.Array
    rot_err: jax.Array
    ok: jax.Array


def _pose_error(q, C_t, p_t, cfg):
    _, _, C, p = link_frames(q, cfg)
    return p_t - p, so3.log(_mm(C_t, C.T))


def _ik_single(q0, C_t, p_t, cfg, iterations):
    dtype = q0.dtype
    m = cfg.limit_margin
    lo = jnp.asarray(Q_MIN, dtype) + m
    hi = jnp.asarray(Q_MAX, dtype) - m
    lam2 = cfg.ik_damping**2

    def body(q, _):
        J, C, p = _jacobian_world(q, cfg)
        e = jnp.concatenate([p_t - p, so3.log(_mm(C_t, C.T))])
        err = jnp.sqrt(jnp.sum(e * e))
        # Damping that fades with the error (Levenberg-Marquardt-like), steps capped at 0.3 rad.
        dq = _dls(J, e, lam2 * jnp.minimum(err, 1.0) + 1e-10)
        dq = dq / jnp.maximum(jnp.max(jnp.abs(dq)) / 0.3, 1.0)
        return jnp.clip(q + dq, lo, hi), None

    q, _ = jax.lax.scan(body, q0, None, length=iterations)
    e_p, e_r = _pose_error(q, C_t, p_t, cfg)
    return q, jnp.linalg.norm(e_p), jnp.linalg.norm(e_r)


def _seeds(cfg: PandaConfig, dtype):
    """IK starting configurations (S, 7): the nominal one and wrist/elbow variants."""
    q = nominal_configuration(cfg)
    seeds = [q.copy()]
    for dq7 in (-1.2, 1.2):
        s = q.copy()
        s[6] = np.clip(s[6] + dq7, Q_MIN[6] + 0.1, Q_MAX[6] - 0.1)
        seeds.append(s)
    s = q.copy()
    s[5] = np.clip(s[5] + 0.6, Q_MIN[5] + 0.1, Q_MAX[5] - 0.1)
    seeds.append(s)
    return jnp.asarray(np.stack(seeds), dtype)


@xb.full_precision
def solve_ik(T_wc, cfg: PandaConfig = PandaConfig(), q_init=None, iterations: int | None = None):
    """Joint angles whose camera pose is ``T_wc`` (4, 4), by damped least squares from several
    starts (jittable, vmappable; fixed iteration count).

    Each start runs ``iterations`` DLS steps on the world-frame pose error
    ``[p_t - p, log(C_t C^T)]`` with the joints projected inside their limits (minus the margin);
    the start with the smallest residual wins. Returns an :class:`IKResult`.

    Args:
      T_wc: target camera pose in the world (ours: x right, y down, z forward).
      q_init: starting configurations (S, 7) or (7,); None: the nominal configuration and
        three wrist/elbow variants.
    """
    T_wc = jnp.asarray(T_wc)
    dtype = T_wc.dtype
    C_t, p_t = se3.to_rt(T_wc)
    iterations = cfg.ik_iterations if iterations is None else iterations
    seeds = _seeds(cfg, dtype) if q_init is None else jnp.asarray(q_init, dtype).reshape(-1, 7)
    qs, pe, re = jax.vmap(lambda s: _ik_single(s, C_t, p_t, cfg, iterations))(seeds)
    score = pe + 0.1 * re
    best = jnp.argmin(score)
    q, pos_err, rot_err = qs[best], pe[best], re[best]
    inside = jnp.all((q >= Q_MIN) & (q <= Q_MAX))
    ok = (pos_err < cfg.ik_tol_pos) & (rot_err < cfg.ik_tol_rot) & inside
    return IKResult(q=q, pos_err=pos_err, rot_err=rot_err, ok=ok)


@xb.full_precision
def object_pose(cfg: PandaConfig = PandaConfig(), dtype=jnp.float32):
    """``T_wo`` (4, 4): the object on the table (z up), from ``object_pos`` and ``object_yaw``."""
    return se3.from_rt(
        jnp.asarray(_rotz(cfg.object_yaw), dtype), jnp.asarray(cfg.object_pos, dtype)
    )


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
def nominal_configuration(cfg: PandaConfig = PandaConfig(), height: float = 0.30) -> np.ndarray:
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


# --------------------------------------------------------------------------------------------
# Worlds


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
    cfg: PandaConfig = PandaConfig(),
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

    def T_co(state: ArmState):
        dtype = state.q.dtype
        T_wc = camera_pose(state.q, cfg)
        return se3.inverse(T_wc) @ object_pose(cfg, dtype)

    def initial_q(trial):
        dtype = trial.T_co.dtype
        T_wc = object_pose(cfg, dtype) @ se3.inverse(trial.T_co)
        return solve_ik(T_wc, cfg)

    if backend == "kinematic":

        def reset(trial):
            ik = initial_q(trial)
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

        return World(reset=reset, step=step, T_co=T_co)

    from mujoco import mjx

    mj_model = panda_model(
        cfg,
        dt_control=dt_control,
        substeps=substeps,
        object_xml=object_xml,
        asset_xml=asset_xml,
        occluders=occluders,
    )
    mx = mjx.put_model(mj_model, impl="jax")
    d_template = mjx.make_data(mx, impl="jax")

    def reset(trial):
        ik = initial_q(trial)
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

    return World(reset=reset, step=step, T_co=T_co)
