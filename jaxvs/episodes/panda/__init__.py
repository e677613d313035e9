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

from jaxvs.episodes.panda.arm import (
    C_MJCAM_CV,
    DH,
    FLANGE_D,
    Q_MAX,
    Q_MIN,
    Q_READY,
    QDOT_MAX,
    PandaConfig,
)
from jaxvs.episodes.panda.ik import IKResult, solve_ik
from jaxvs.episodes.panda.kinematics import (
    camera_jacobian,
    camera_pose,
    joint_velocity,
    link_frames,
    object_pose,
)
from jaxvs.episodes.panda.model import actuator_gains, nominal_configuration, panda_model, panda_xml
from jaxvs.episodes.panda.world import ArmState, panda_world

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
