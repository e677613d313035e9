"""The arm's description: Franka's modified Denavit-Hartenberg parameters, the datasheet's
joint and velocity limits, the link masses, and :class:`PandaConfig` (the camera mount, the scene,
the low-level control)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["DH", "FLANGE_D", "Q_MIN", "Q_MAX", "QDOT_MAX", "Q_READY", "C_MJCAM_CV", "PandaConfig"]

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


def _rotx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rotz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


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
