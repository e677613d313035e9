"""The robot bridge: a ZeroMQ servo server, its Python client, and safety under bad input.

The paper's servo runs on a GPU server that talks to a ViSP-based Franka controller over ZeroMQ
(Section VI-A). :class:`Server` is that server: a ``ROUTER`` socket (REQ and DEALER clients) that
answers multipart messages, a UTF-8 JSON header then optional binary payloads (PROTOCOL.md has
the full protocol and an example session):

- ``ping``: liveness, the configuration, the object's model keypoints;
- ``configure``: intrinsics, image size, desired pose ``T_cdo``, gain, noise, entropy limits,
  velocity and acceleration limits, staleness and loss rules (a new object, method, gate,
  ``init_robust`` or ``covariance`` recompiles, and so does a ``teach_frames`` count not used
  before);
- ``reset``: forget the pose (optionally start from a guess ``T_co``);
- ``frame``: N keypoints with 2x2 covariances, or an image payload for ``keypoint_net`` (with
  ``refine="edges"``, ``jaxvs serve --refine edges``, the network's pose is then refined on the
  image's edges, :mod:`jaxvs.edges`, from the controller's own prediction for the frame; the
  reply says whether the refined keypoints were used: ``refined``, ``refine_rms_px``);
- ``teach``: teach-by-showing, one frame per request taken with the robot held at the desired
  pose; after ``teach_frames`` of them the controller's own estimate of that pose
  (:attr:`jaxvs.servo.Controller.teach`) becomes ``T_cdo``.

A robot moves on what this server says, so every frame reply is one of ``ok`` (a velocity from
data, after the limits), ``stale`` (out of order, after a gap, too old: zero velocity), ``lost``
(no trustworthy pose: zero velocity until a reset or a PnP re-initialisation) or ``error`` (the
request was malformed: zero velocity and a message naming the field). Bad data never reaches the
filter and never changes the servo state, except that the server then assumes the robot stopped.

The per-frame work is one jitted call of the :mod:`jaxvs.servo` controller's ``step`` followed by
the limits; it is compiled when the server is configured: one set of programs per object (with
its ``mesh``), method, ``gate``, ``init_robust`` and ``covariance``, and in each a teach program
per ``teach_frames`` count. The intrinsics, gains, noise, limits and ``dt`` are traced
arguments, so a ``configure`` that keeps those five and sets no new ``teach_frames`` count does
not recompile.

Conventions are CONVENTIONS.md's: twists ``[v_p, w]`` in the camera frame (m/s, rad/s), ViSP's
``vpColVector`` order; ``T_co`` maps object points into the camera frame; pixels ``(u, v)``.

The package, one concept a module:

- :mod:`~jaxvs.bridge.config`: :class:`ServoConfig` and the protocol's constants;
- :mod:`~jaxvs.bridge.fields`, :mod:`~jaxvs.bridge.protocol`, :mod:`~jaxvs.bridge.frames`: the
  checks of the wire's fields (:class:`ProtocolError`), the headers, ``configure`` and the
  replies, and the data of frame and teach requests;
- :mod:`~jaxvs.bridge.limits`: the velocity and acceleration limits;
- :mod:`~jaxvs.bridge.programs`: the compiled servo (its step's reply one flat vector,
  :mod:`jaxvs.flat`);
- :mod:`~jaxvs.bridge.detection`: image frames (the :mod:`jaxvs.plugins` image detector, the
  edge refinement);
- :mod:`~jaxvs.bridge.servo`: the state machine; :mod:`~jaxvs.bridge.server`: :class:`Server`;
- :mod:`~jaxvs.bridge.keys`: CURVE; :mod:`~jaxvs.bridge.client`: :class:`Client`.
"""

from jaxvs.interfaces.bridge.client import Client, Reply
from jaxvs.interfaces.bridge.config import (
    DEFAULT_BIND,
    MAX_PARTS,
    METHODS,
    PROTOCOL_VERSION,
    REFINES,
    REQUEST_TYPES,
    STATUSES,
    TEACH_STATUSES,
    ServoConfig,
    default_desired_pose,
)
from jaxvs.interfaces.bridge.detection import ImageDetectorUnavailable, load_image_detector
from jaxvs.interfaces.bridge.fields import ProtocolError
from jaxvs.interfaces.bridge.frames import parse_frame, parse_teach
from jaxvs.interfaces.bridge.keys import Curve, generate_keys, is_local_endpoint
from jaxvs.interfaces.bridge.limits import limit_velocity
from jaxvs.interfaces.bridge.protocol import parse_configure, parse_header
from jaxvs.interfaces.bridge.server import Server

__all__ = [
    "PROTOCOL_VERSION",
    "DEFAULT_BIND",
    "STATUSES",
    "REQUEST_TYPES",
    "TEACH_STATUSES",
    "METHODS",
    "REFINES",
    "MAX_PARTS",
    "ServoConfig",
    "default_desired_pose",
    "Curve",
    "generate_keys",
    "is_local_endpoint",
    "Server",
    "Client",
    "Reply",
    "ProtocolError",
    "parse_header",
    "parse_configure",
    "parse_frame",
    "parse_teach",
    "limit_velocity",
    "ImageDetectorUnavailable",
    "load_image_detector",
]
