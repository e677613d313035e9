"""What a server is configured with: :class:`ServoConfig` (everything ``configure`` can set), the
protocol's constants, and the part a configuration names (its model keypoints).

:class:`ServoConfig` is a frozen dataclass checked when it is made (:mod:`jaxvs._checks`: errors
that name the field); a ``configure`` request is checked field by field first, against the
protocol's tighter ranges (:func:`jaxvs.bridge.parse_configure`, errors that are
:class:`jaxvs.bridge.ProtocolError`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import TYPE_CHECKING

import numpy as np

from jaxvs import _checks
from jaxvs.sensing import camera

if TYPE_CHECKING:
    from jaxvs.sensing.objects import UserPart

__all__ = [
    "PROTOCOL_VERSION",
    "DEFAULT_BIND",
    "STATUSES",
    "REQUEST_TYPES",
    "TEACH_STATUSES",
    "METHODS",
    "REFINES",
    "MAX_PARTS",
    "DTYPE",
    "default_desired_pose",
    "ServoConfig",
    "part",
    "model_keypoints",
]

PROTOCOL_VERSION = 1
DEFAULT_BIND = "tcp://127.0.0.1:5555"
STATUSES = ("ok", "stale", "lost", "error")
"""The statuses of a frame reply."""
REQUEST_TYPES = ("ping", "configure", "reset", "frame", "teach")
TEACH_STATUSES = ("collecting", "ok", "lost", "error")
METHODS = ("ekf", "pbvs", "ibvs")
REFINES = ("none", "edges")
"""What the server does with an image frame's network keypoints (:class:`jaxvs.bridge.Server`'s
``refine``, ``jaxvs serve --refine``): uses them (``"none"``) or refines the pose on the image's
edges first (``"edges"``, :mod:`jaxvs.bridge.detection`)."""
MAX_PARTS = 4  # header + at most one image payload, with room for a routing envelope
DTYPE = np.float32
"""The servo's dtype (the filter is SPD-stable in float32; see test_ekf)."""


def default_desired_pose(distance: float = 0.15) -> np.ndarray:
    """The camera ``distance`` m above the object looking down its z axis (``T_cdo``, 4x4)."""
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[2, 3] = distance
    return T


@dataclasses.dataclass(frozen=True)
class ServoConfig:
    """Everything ``configure`` can set (defaults: a RealSense D435 at 640x480, 30 Hz).

    Attributes:
      object: built-in part (:func:`jaxvs.objects.names`) or, with ``mesh``, the name of a
        user's part; changing it recompiles.
      mesh: a user's part named ``object``: its CAD file (loaded with the default options) or a
        :class:`jaxvs.objects.UserPart` (file, units, keypoint count, symmetry; ``jaxvs serve
        --mesh PATH --units U --keypoints N --symmetric``). Its keypoints are those
        :func:`jaxvs.objects.load` chooses with these options, the ones ``jaxvs
        train-keypoints`` trains for with the same options. Server side only: ``configure``
        cannot set it, and a client that switches ``object`` to a built-in part drops it.
      method: ``"ekf"`` (the paper's), ``"pbvs"`` or ``"ibvs"``; changing it recompiles.
      gate: the EKF's per-keypoint Mahalanobis gate, a chi-square probability in (0, 1), or None
        (off, the paper's filter); changing it recompiles.
      init_robust: the robust kernel (``"none"``, ``"huber"``, ``"cauchy"``) of the PnP that
        (re-)initialises the EKF; with a kernel, the initialisation is accepted on the fit's
        inliers (robust weight >= 1/2): at least ``min_keypoints`` of them, with an RMS error of at
        most ``max_reinit_rmse_px``, so one gross outlier does not hold the start back;
        changing it recompiles. The defaults (0.99 and ``"cauchy"``) are ``jaxvs evaluate``'s
        ``ekf``: without them, adverse simulated trials succeed in 45.3 % (no gate) and 65.3 %
        (plain initialisation) against 91.3 % (``experiments/ablations.py``,
        ``experiments/results/ablations/ablations.json``).
      covariance: the keypoints' covariances the filter, the PnP and the teach use:
        ``"reported"`` (the frame's ``covariances``, or the network's for an image frame) or
        ``"isotropic"`` (one per frame, their mean eigenvalue, :func:`jaxvs.detector.isotropic`:
        the frame's uncertainty without the per-keypoint weights; with the shipped networks it
        halves the median ADD of the PnP pose, ``experiments/pnp_weighting.py``); changing it
        recompiles.
      K: intrinsics (3, 3), px. width, height: image size, px (keypoints must lie inside).
      T_cdo: desired object pose in the desired camera frame (4, 4), m.
      gain: control gain lambda, 1/s.
      dt: frame period, s, used when a frame has no ``dt``.
      sigma_v, sigma_w: the EKF's velocity-noise standard deviations, m/s and rad/s.
      sigma_px: keypoint standard deviation, px, used when a frame has no ``covariances``.
      entropy_threshold: above it (nats) the velocity is multiplied by ``slow_factor``; None: off.
      entropy_lost: hard limit (nats): above it the filter is lost; None: no limit.
      min_keypoints: a frame with fewer keypoints in the estimate is a bad frame.
      lost_frames: this many consecutive bad frames and the filter is lost.
      max_reinit_rmse_px: a PnP (re-)initialisation is accepted below this RMS reprojection
        error, px, with at least ``min_keypoints`` keypoints.
      max_depth: and only if it puts the object in front of the camera no farther than this, m
        (keypoints that nearly coincide fit exactly at a great depth: a pose hundreds of metres
        away is not a start).
      max_age: a frame whose ``stamp`` is older than this (s, server clock) is stale; None: off.
      max_gap: frames that may be missing between two frames before the later one is stale.
      v_max: per-axis velocity limits ``(vx, vy, vz, wx, wy, wz)``, m/s and rad/s.
      a_max: per-axis acceleration limits, m/s^2 and rad/s^2.
      teach_frames: frames a teach-by-showing collects before it sets ``T_cdo``.

    Raises:
      ValueError: a field of the wrong kind or range, naming it (:meth:`__post_init__`).
    """

    object: str = "gear"
    mesh: str | UserPart | None = None
    method: str = "ekf"
    gate: float | None = 0.99
    init_robust: str = "cauchy"
    covariance: str = "reported"
    K: tuple = camera.D435_K
    width: int = camera.D435_SIZE[0]
    height: int = camera.D435_SIZE[1]
    T_cdo: tuple = tuple(map(tuple, default_desired_pose()))
    gain: float = 1.0
    dt: float = 1.0 / 30.0
    sigma_v: float = 0.01
    sigma_w: float = 0.02
    sigma_px: float = 1.0
    entropy_threshold: float | None = None
    slow_factor: float = 0.1
    entropy_lost: float | None = None
    min_keypoints: int = 4
    lost_frames: int = 15
    max_reinit_rmse_px: float = 5.0
    max_depth: float = 5.0
    max_age: float | None = 0.25
    max_gap: int = 0
    v_max: tuple = (0.1, 0.1, 0.1, 0.5, 0.5, 0.5)
    a_max: tuple = (0.5, 0.5, 0.5, 2.0, 2.0, 2.0)
    teach_frames: int = 10

    def __post_init__(self):
        """The checks of a configuration made in Python (the protocol's ranges, which keep the
        float32 servo finite, are :func:`jaxvs.bridge.parse_configure`'s): the choices, the
        counts, the positive quantities and the shapes; the part and its keypoint count are
        checked when a server compiles it."""
        from jaxvs.estimation import pnp
        from jaxvs.sensing import detector

        if not isinstance(self.object, str) or not self.object:
            raise ValueError(f"object must be a non-empty str, got {self.object!r}")
        _checks.choice(self.method, "method", METHODS)
        _checks.choice(self.init_robust, "init_robust", pnp.ROBUST_KERNELS)
        _checks.choice(self.covariance, "covariance", detector.COVARIANCES)
        if self.gate is not None and not 0.0 < _checks.real_number(self.gate, "gate") < 1.0:
            raise ValueError(f"gate must be None or in (0, 1), got {self.gate!r}")
        for name, low in _COUNTS:
            _checks.int_at_least(getattr(self, name), name, low)
        for name in _POSITIVE:
            if not (name == "max_age" and self.max_age is None):
                _checks.finite_positive(getattr(self, name), name)
        if not 0.0 <= _checks.real_number(self.slow_factor, "slow_factor") <= 1.0:
            raise ValueError(f"slow_factor must be in [0, 1], got {self.slow_factor!r}")
        for name in ("entropy_threshold", "entropy_lost"):
            value = getattr(self, name)
            if value is not None and not math.isfinite(_checks.real_number(value, name)):
                raise ValueError(f"{name} must be None or a finite number, got {value!r}")
        for name, shape in (("K", (3, 3)), ("T_cdo", (4, 4)), ("v_max", (6,)), ("a_max", (6,))):
            values = _checks.concrete_values(getattr(self, name), name)
            if values.shape != shape or not np.isfinite(values).all():
                raise ValueError(f"{name} must hold {shape} finite numbers, got {values.shape}")
        for name in ("v_max", "a_max"):
            if not (np.asarray(getattr(self, name), np.float64) > 0).all():
                raise ValueError(f"{name} must be > 0 on every axis, got {getattr(self, name)}")

    def to_json(self) -> dict:
        """The configuration as ``configure`` fields (``mesh``, server side, is not one)."""
        d = dataclasses.asdict(self)
        d.pop("mesh")
        d["K"] = [list(r) for r in self.K]
        d["T_cdo"] = [list(r) for r in self.T_cdo]
        d["v_max"] = list(self.v_max)
        d["a_max"] = list(self.a_max)
        return d


_COUNTS = (
    ("width", 1),
    ("height", 1),
    ("min_keypoints", 3),
    ("lost_frames", 1),
    ("max_gap", 0),
    ("teach_frames", 1),
)
_POSITIVE = (
    "gain",
    "dt",
    "sigma_v",
    "sigma_w",
    "sigma_px",
    "max_reinit_rmse_px",
    "max_depth",
    "max_age",
)


def part(mesh):
    """A :class:`ServoConfig`'s ``mesh`` (None, a path or a UserPart) as a UserPart or None."""
    from jaxvs.sensing import objects

    return objects.user_part(mesh)


@functools.lru_cache(maxsize=16)
def model_keypoints(name: str, mesh=None) -> np.ndarray:
    """The model keypoints (N, 3) of the part ``name`` (with ``mesh``, a user's), float32."""
    from jaxvs.sensing import objects

    user = part(mesh)
    obj = objects.get(name) if user is None else user.load(name)
    return np.asarray(obj.keypoints, DTYPE)
