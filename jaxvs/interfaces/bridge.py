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
"""

from __future__ import annotations

import dataclasses
import functools
import ipaddress
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from jaxvs import xla_options

if TYPE_CHECKING:
    from jaxvs.sensing.objects import UserPart

__all__ = [
    "PROTOCOL_VERSION",
    "DEFAULT_BIND",
    "REFINES",
    "ServoConfig",
    "Curve",
    "Server",
    "Client",
    "Reply",
    "ProtocolError",
    "ImageDetectorUnavailable",
    "load_image_detector",
    "limit_velocity",
    "is_local_endpoint",
    "parse_header",
    "default_desired_pose",
    "generate_keys",
]

log = logging.getLogger("jaxvs.bridge")

PROTOCOL_VERSION = 1
DEFAULT_BIND = "tcp://127.0.0.1:5555"
STATUSES = ("ok", "stale", "lost", "error")
REQUEST_TYPES = ("ping", "configure", "reset", "frame", "teach")
TEACH_STATUSES = ("collecting", "ok", "lost", "error")
METHODS = ("ekf", "pbvs", "ibvs")
MAX_PARTS = 4  # header + at most one image payload, with room for a routing envelope
_DTYPE = np.float32  # the servo runs in float32 (the filter is SPD-stable there; see test_ekf)
_ZERO6 = (0.0,) * 6


def default_desired_pose(distance: float = 0.15) -> np.ndarray:
    """The camera ``distance`` m above the object looking down its z axis (``T_cdo``, 4x4)."""
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[2, 3] = distance
    return T


class ProtocolError(ValueError):
    """A malformed request; ``field`` names what was wrong (``"header"`` for the message itself)."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


class ImageDetectorUnavailable(RuntimeError):
    """Image frames cannot be served (no ``keypoint_net`` or no weights)."""


# --------------------------------------------------------------------------------------------
# Configuration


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
    """

    object: str = "gear"
    mesh: str | UserPart | None = None
    method: str = "ekf"
    gate: float | None = 0.99
    init_robust: str = "cauchy"
    covariance: str = "reported"
    K: tuple = ((615.0, 0.0, 320.0), (0.0, 615.0, 240.0), (0.0, 0.0, 1.0))
    width: int = 640
    height: int = 480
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

    def to_json(self) -> dict:
        """The configuration as ``configure`` fields (``mesh``, server side, is not one)."""
        d = dataclasses.asdict(self)
        d.pop("mesh")
        d["K"] = [list(r) for r in self.K]
        d["T_cdo"] = [list(r) for r in self.T_cdo]
        d["v_max"] = list(self.v_max)
        d["a_max"] = list(self.a_max)
        return d


_STRUCTURAL = ("object", "method")


# --------------------------------------------------------------------------------------------
# Validation: every value from the wire goes through one of these; each error names its field.


def _numeric(x, shape) -> np.ndarray | None:
    """Fast path for nested lists of JSON numbers (the caller has ruled out booleans): a finite
    float64 array of ``shape``, or None (then the element-wise path finds and names the error)."""
    try:
        a = np.array(x)
    except (ValueError, TypeError, OverflowError):
        return None
    if a.shape != shape or a.dtype.kind not in "fi":
        return None
    a = a.astype(np.float64)
    return a if np.isfinite(a).all() else None


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _number(x, field: str, *, lo=None, hi=None, lo_open=False) -> float:
    if not _is_number(x):
        raise ProtocolError(field, f"must be a number, got {_kind(x)}")
    try:
        v = float(x)
    except OverflowError:
        v = math.inf
    if not math.isfinite(v):
        raise ProtocolError(field, f"must be finite, got {v}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ProtocolError(field, f"must be {'>' if lo_open else '>='} {lo}, got {v}")
    if hi is not None and v > hi:
        raise ProtocolError(field, f"must be <= {hi}, got {v}")
    return v


def _integer(x, field: str, *, lo=None, hi=None) -> int:
    if not isinstance(x, int) or isinstance(x, bool):
        raise ProtocolError(field, f"must be an integer, got {_kind(x)}")
    if lo is not None and x < lo:
        raise ProtocolError(field, f"must be >= {lo}, got {x}")
    if hi is not None and x > hi:
        raise ProtocolError(field, f"must be <= {hi}, got {x}")
    return x


def _optional(x, parse: Callable, field: str, **kw):
    return None if x is None else parse(x, field, **kw)


def _kind(x) -> str:
    if x is None:
        return "null"
    if isinstance(x, bool):
        return "a boolean"
    if isinstance(x, str):
        return "a string"
    if isinstance(x, list):
        return f"a list of {len(x)}"
    if isinstance(x, dict):
        return "an object"
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return type(x).__name__


def _array(x, field: str, shape: Sequence[int]) -> np.ndarray:
    """Nested JSON lists of finite numbers of exactly ``shape`` -> float64 array."""
    if not shape:
        return np.float64(_number(x, field))
    if not isinstance(x, list):
        raise ProtocolError(field, f"must be a list of {shape[0]}, got {_kind(x)}")
    if len(x) != shape[0]:
        raise ProtocolError(field, f"must have {shape[0]} entries, got {len(x)}")
    return np.array([_array(e, f"{field}[{i}]", shape[1:]) for i, e in enumerate(x)], np.float64)


def _vector6_positive(x, field: str) -> tuple:
    a = _array(x, field, (6,))
    for i, v in enumerate(a):
        if not v > 0:
            raise ProtocolError(f"{field}[{i}]", f"must be > 0, got {v}")
    return tuple(float(v) for v in a)


def _intrinsics(x, field: str) -> tuple:
    K = _array(x, field, (3, 3))
    if not (0 < K[0, 0] <= 1e6 and 0 < K[1, 1] <= 1e6):
        # 1e6 px: far beyond any lens, and well inside the servo's float32.
        raise ProtocolError(field, "focal lengths K[0][0] and K[1][1] must be in (0, 1e6] px")
    if not (K[0, 1] == 0 and K[1, 0] == 0 and K[2, 0] == 0 and K[2, 1] == 0 and K[2, 2] == 1):
        raise ProtocolError(field, "must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
    return tuple(map(tuple, K.tolist()))


def _pose(x, field: str) -> np.ndarray:
    """A 4x4 rigid transform (rotation orthonormal to 1e-4, det +1, last row 0 0 0 1)."""
    T = _array(x, field, (4, 4))
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ProtocolError(field, "last row must be [0, 0, 0, 1]")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise ProtocolError(field, "rotation block must be orthonormal with determinant +1")
    if np.abs(T[:3, 3]).max() > 100.0:
        raise ProtocolError(field, "translation must be within 100 m")
    return T


def _check_fields(h: dict, where: str, required: Sequence[str], optional: Sequence[str]) -> None:
    for name in required:
        if name not in h:
            raise ProtocolError(name, f"missing (required in a {where} request)")
    allowed = set(required) | set(optional) | {"type"}
    for name in h:
        if name not in allowed:
            raise ProtocolError(
                name, f"unexpected field in a {where} request; allowed: {sorted(allowed)}"
            )


def _no_constants(name: str):
    raise ValueError(f"{name} is not valid JSON")


def _unique_keys(pairs):
    d = {}
    for k, v in pairs:
        if k in d:
            raise ValueError(f"duplicate key {k!r}")
        d[k] = v
    return d


def parse_header(raw: bytes, max_bytes: int = 65536) -> dict:
    """Decode a header frame: UTF-8 JSON object, no NaN/Infinity literals, no duplicate keys."""
    if len(raw) > max_bytes:
        raise ProtocolError("header", f"is {len(raw)} bytes, more than the {max_bytes} allowed")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ProtocolError("header", f"is not UTF-8 ({err.reason} at byte {err.start})") from None
    try:
        h = json.loads(text, parse_constant=_no_constants, object_pairs_hook=_unique_keys)
    except RecursionError:
        raise ProtocolError("header", "JSON nested too deeply") from None
    except ValueError as err:  # JSONDecodeError is a ValueError
        raise ProtocolError("header", f"is not valid JSON ({err})") from None
    if not isinstance(h, dict):
        raise ProtocolError("header", f"must be a JSON object, got {_kind(h)}")
    if "type" not in h:
        raise ProtocolError("type", f"missing; one of {list(REQUEST_TYPES)}")
    if h["type"] not in REQUEST_TYPES:
        raise ProtocolError("type", f"must be one of {list(REQUEST_TYPES)}, got {h['type']!r}")
    return h


_CONFIG_PARSERS: dict[str, Callable[[Any, str], Any]] = {
    "object": lambda x, f: _choice(x, f, _object_names()),
    "method": lambda x, f: _choice(x, f, METHODS),
    "gate": lambda x, f: _optional(x, _probability, f),
    "init_robust": lambda x, f: _choice(x, f, _robust_kernels()),
    "covariance": lambda x, f: _choice(x, f, _covariances()),
    "K": _intrinsics,
    "width": lambda x, f: _integer(x, f, lo=1, hi=16384),
    "height": lambda x, f: _integer(x, f, lo=1, hi=16384),
    "T_cdo": lambda x, f: _desired_pose(x, f),
    "gain": lambda x, f: _number(x, f, lo=0, hi=100, lo_open=True),
    "dt": lambda x, f: _number(x, f, lo=0, hi=1.0, lo_open=True),
    "sigma_v": lambda x, f: _number(x, f, lo=0, hi=10, lo_open=True),
    "sigma_w": lambda x, f: _number(x, f, lo=0, hi=10, lo_open=True),
    # sigma_px^2 I must lie where explicit covariances must ([1e-6, 1e8] px^2): a smaller one
    # is zero in float32, and every keypoint would be dropped as having no covariance.
    "sigma_px": lambda x, f: _number(x, f, lo=1e-3, hi=1000),
    "entropy_threshold": lambda x, f: _optional(x, _number, f),
    "slow_factor": lambda x, f: _number(x, f, lo=0, hi=1),
    "entropy_lost": lambda x, f: _optional(x, _number, f),
    "min_keypoints": lambda x, f: _integer(x, f, lo=3, hi=1000),
    "lost_frames": lambda x, f: _integer(x, f, lo=1, hi=100000),
    "max_reinit_rmse_px": lambda x, f: _number(x, f, lo=0, lo_open=True),
    "max_depth": lambda x, f: _number(x, f, lo=0, hi=1000, lo_open=True),
    "max_age": lambda x, f: _optional(x, _number, f, lo=0, lo_open=True),
    "max_gap": lambda x, f: _integer(x, f, lo=0, hi=1000000),
    "v_max": _vector6_positive,
    "a_max": _vector6_positive,
    "teach_frames": lambda x, f: _integer(x, f, lo=1, hi=300),
}


def _probability(x, field) -> float:
    v = _number(x, field, lo=0, hi=1, lo_open=True)
    if v >= 1:
        raise ProtocolError(field, f"must be < 1, got {v}")
    return v


def _desired_pose(x, field) -> tuple:
    T = _pose(x, field)
    if T[2, 3] <= 0:
        raise ProtocolError(field, "the object must be in front of the camera (t_z > 0)")
    return tuple(map(tuple, T.tolist()))


def _choice(x, field, options):
    if not isinstance(x, str) or x not in options:
        raise ProtocolError(field, f"must be one of {list(options)}, got {x!r}")
    return x


def _covariances():
    from jaxvs.sensing.detector import COVARIANCES

    return COVARIANCES


def _robust_kernels():
    from jaxvs.estimation import pnp

    return pnp.ROBUST_KERNELS


def _object_names():
    from jaxvs.sensing import objects

    return objects.names()


def parse_configure(h: dict, current: ServoConfig) -> ServoConfig:
    """The new configuration: ``current`` with the fields of a configure header replaced."""
    _check_fields(h, "configure", (), tuple(_CONFIG_PARSERS))
    user = (current.object,) if current.mesh is not None else ()
    parsers = {**_CONFIG_PARSERS, "object": lambda x, f: _choice(x, f, user + _object_names())}
    changes = {k: parsers[k](v, k) for k, v in h.items() if k != "type"}
    if changes.get("object", current.object) != current.object:
        changes["mesh"] = None  # a built-in part
    cfg = dataclasses.replace(current, **changes)
    K = np.asarray(cfg.K)
    if not (0 <= K[0, 2] < cfg.width and 0 <= K[1, 2] < cfg.height):
        raise ProtocolError("K", "principal point (cx, cy) must lie inside the image")
    if cfg.min_keypoints > len(_model_keypoints(cfg.object, cfg.mesh)):
        raise ProtocolError("min_keypoints", "exceeds the object's number of keypoints")
    return cfg


@dataclasses.dataclass(frozen=True)
class _Frame:
    seq: int
    stamp: float
    dt: float | None
    z: np.ndarray | None  # (N, 2)
    Q: np.ndarray | None  # (N, 2, 2)
    mask: np.ndarray | None  # (N,)
    image: np.ndarray | None  # (H, W, 3) uint8


_IMAGE_DTYPES = ("uint8",)


def parse_frame(
    h: dict, payloads: Sequence[bytes], cfg: ServoConfig, n: int, fast: bool = False
) -> _Frame:
    """Validate a frame header (and its image payload) against the configuration.

    ``fast``: the raw header holds no JSON boolean (``true``/``false``), so nested lists may be
    converted by NumPy in one call (which would otherwise read ``true`` as 1.0).
    """
    _check_fields(h, "frame", ("seq", "stamp"), ("dt", "keypoints", "covariances", "image"))
    seq = _integer(h["seq"], "seq", lo=0, hi=2**53)
    stamp = _number(h["stamp"], "stamp", lo=0)
    dt = _optional(h.get("dt"), _number, "dt", lo=0, hi=1.0, lo_open=True)
    return _Frame(seq, stamp, dt, *_frame_data(h, payloads, cfg, n, fast))


def _frame_data(h: dict, payloads: Sequence[bytes], cfg: ServoConfig, n: int, fast=False):
    """``(z, Q, mask, image)`` of a frame or teach header: keypoints (+ covariances) with no
    payload, or an image with its payload (the others None)."""
    has_kp, has_img = "keypoints" in h, "image" in h
    if has_kp == has_img:
        raise ProtocolError("keypoints", "a frame carries either keypoints or an image, not both")
    if has_img:
        if "covariances" in h:
            raise ProtocolError("covariances", "not allowed with an image (the network gives them)")
        return None, None, None, _parse_image(h["image"], payloads, cfg)
    if payloads:
        raise ProtocolError("payload", f"a keypoint frame takes no payload, got {len(payloads)}")
    z, mask = _parse_keypoints(h["keypoints"], n, cfg, fast)
    Q = _parse_covariances(h.get("covariances"), mask, n, cfg, fast)
    return z, Q, mask, None


@dataclasses.dataclass(frozen=True)
class _TeachFrame:
    z: np.ndarray | None  # (N, 2)
    Q: np.ndarray | None  # (N, 2, 2)
    mask: np.ndarray | None  # (N,)
    image: np.ndarray | None  # (H, W, 3) uint8
    restart: bool


def parse_teach(h: dict, payloads: Sequence[bytes], cfg: ServoConfig, n: int) -> _TeachFrame:
    """Validate a teach header: a frame's ``keypoints`` (+ ``covariances``) or ``image``, no
    ``seq``/``stamp`` (the robot is held still), and ``restart`` (optional boolean: drop the
    frames collected so far first)."""
    _check_fields(h, "teach", (), ("keypoints", "covariances", "image", "restart"))
    restart = h.get("restart", False)
    if not isinstance(restart, bool):
        raise ProtocolError("restart", f"must be true or false, got {_kind(restart)}")
    return _TeachFrame(*_frame_data(h, payloads, cfg, n), restart)


def _parse_keypoints(x, n: int, cfg: ServoConfig, fast: bool = False):
    if not isinstance(x, list):
        raise ProtocolError("keypoints", f"must be a list of {n} [u, v] pairs, got {_kind(x)}")
    if len(x) != n:
        raise ProtocolError(
            "keypoints", f"must have {n} entries (object {cfg.object!r}), got {len(x)}"
        )
    if fast:  # no JSON boolean anywhere: numpy's own conversion is exact, check it vectorised
        z = _numeric(x, (n, 2))
        if z is not None and (z >= 0).all() and (z < (cfg.width, cfg.height)).all():
            return z, np.ones((n,), bool)
    z = np.zeros((n, 2), np.float64)
    mask = np.zeros((n,), bool)
    for i, p in enumerate(x):
        if p is None:
            continue  # not detected
        f = f"keypoints[{i}]"
        z[i] = _array(p, f, (2,))
        if not (0.0 <= z[i, 0] < cfg.width and 0.0 <= z[i, 1] < cfg.height):
            raise ProtocolError(
                f, f"({z[i, 0]:g}, {z[i, 1]:g}) is outside the {cfg.width}x{cfg.height} image"
            )
        mask[i] = True
    return z, mask


def _parse_covariances(
    x, mask: np.ndarray, n: int, cfg: ServoConfig, fast: bool = False
) -> np.ndarray:
    if x is None:
        return np.broadcast_to(np.eye(2) * cfg.sigma_px**2, (n, 2, 2)).copy()
    if not isinstance(x, list):
        raise ProtocolError("covariances", f"must be a list of {n} 2x2 matrices, got {_kind(x)}")
    if len(x) != n:
        raise ProtocolError("covariances", f"must have {n} entries, got {len(x)}")
    a = _numeric(x, (n, 2, 2)) if fast and mask.all() else None
    if a is not None:  # fast path: the checks below, vectorised
        d00, d11, d01, d10 = a[:, 0, 0], a[:, 1, 1], a[:, 0, 1], a[:, 1, 0]
        scale = np.maximum(np.maximum(np.abs(d00), np.abs(d11)), 1e-12)
        ok = (
            (np.abs(d01 - d10) <= 1e-6 * scale)
            & (d00 * d11 - d01 * d10 > 0)
            & (d00 >= 1e-6)
            & (d11 >= 1e-6)
            & (np.maximum(d00, d11) <= 1e8)
        )
        if ok.all():
            return a
    Q = np.broadcast_to(np.eye(2) * cfg.sigma_px**2, (n, 2, 2)).copy()
    for i, c in enumerate(x):
        f = f"covariances[{i}]"
        if c is None:
            if mask[i]:
                raise ProtocolError(f, f"is null but keypoints[{i}] is not")
            continue
        if not mask[i]:
            raise ProtocolError(f, f"must be null where keypoints[{i}] is null")
        a = _array(c, f, (2, 2))
        scale = max(abs(a[0, 0]), abs(a[1, 1]), 1e-12)
        if abs(a[0, 1] - a[1, 0]) > 1e-6 * scale:
            raise ProtocolError(f, "must be symmetric")
        det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
        if not (a[0, 0] > 0 and det > 0):
            raise ProtocolError(f, "must be positive definite")
        if a[0, 0] < 1e-6 or a[1, 1] < 1e-6 or max(a[0, 0], a[1, 1]) > 1e8:
            raise ProtocolError(f, "variances must lie in [1e-6, 1e8] px^2")
        Q[i] = a
    return Q


def _parse_image(x, payloads: Sequence[bytes], cfg: ServoConfig) -> np.ndarray:
    if not isinstance(x, dict):
        raise ProtocolError("image", f"must be an object {{shape, dtype}}, got {_kind(x)}")
    for k in x:
        if k not in ("shape", "dtype"):
            raise ProtocolError(f"image.{k}", "unexpected field; allowed: ['dtype', 'shape']")
    for k in ("shape", "dtype"):
        if k not in x:
            raise ProtocolError(f"image.{k}", "missing")
    shape = x["shape"]
    if not isinstance(shape, list) or len(shape) != 3:
        raise ProtocolError("image.shape", f"must be [H, W, 3], got {shape!r}")
    H, W, C = (_integer(s, f"image.shape[{i}]", lo=1, hi=16384) for i, s in enumerate(shape))
    if (H, W, C) != (cfg.height, cfg.width, 3):
        raise ProtocolError(
            "image.shape", f"must be [{cfg.height}, {cfg.width}, 3] (configured), got {shape}"
        )
    if x["dtype"] not in _IMAGE_DTYPES:
        raise ProtocolError(
            "image.dtype", f"must be one of {list(_IMAGE_DTYPES)}, got {x['dtype']!r}"
        )
    if len(payloads) != 1:
        raise ProtocolError(
            "payload", f"an image frame takes exactly 1 payload, got {len(payloads)}"
        )
    expected = H * W * C
    if len(payloads[0]) != expected:
        raise ProtocolError(
            "payload", f"is {len(payloads[0])} bytes, image.shape {shape} needs {expected}"
        )
    return np.frombuffer(payloads[0], np.uint8).reshape(H, W, C)


# --------------------------------------------------------------------------------------------
# Limits


def limit_velocity(v, v_last, v_max, a_max, dt):
    """Per-axis velocity then acceleration limits, each applied by a uniform scale.

    The target ``v`` is scaled by the largest ``s <= 1`` with ``|s v_i| <= v_max_i`` on every
    axis (:func:`jaxvs.control.saturate`, ViSP's ``vpRobot::saturateVelocities``: a uniform
    scale, unlike a per-axis clip, keeps the PBVS direction, so the path stays the geodesic
    one); then the step from the last command, ``dv = target - v_last``, by the largest factor
    with ``|dv_i| <= a_max_i dt``. The result lies on the segment between two points inside the
    velocity box, so both limits hold on every axis whenever ``v_last`` is inside the box. Works
    on NumPy or JAX arrays (it is traced inside the server's compiled step). Non-finite input
    gives zero.
    """
    import jax.numpy as jnp

    from jaxvs import control

    target = control.saturate(v, v_max)
    out = v_last + control.saturate(target - v_last, a_max * dt)
    ok = jnp.all(jnp.isfinite(v)) & jnp.all(jnp.isfinite(out))
    return jnp.where(ok, out, jnp.zeros_like(out))


# --------------------------------------------------------------------------------------------
# The compiled servo: one controller per (object, method), numeric configuration as arguments


def _part(mesh):
    """A ServoConfig's ``mesh`` (None, a path or a UserPart) as a UserPart or None."""
    from jaxvs.sensing import objects

    return objects.user_part(mesh)


@functools.lru_cache(maxsize=16)
def _model_keypoints(name: str, mesh=None) -> np.ndarray:
    from jaxvs.sensing import objects

    part = _part(mesh)
    obj = objects.get(name) if part is None else part.load(name)
    return np.asarray(obj.keypoints, _DTYPE)


def _params(cfg: ServoConfig) -> dict:
    f = lambda x: np.asarray(x, _DTYPE)  # noqa: E731
    inf = float("inf")
    thr = cfg.entropy_threshold if cfg.entropy_threshold is not None else inf
    return dict(
        K=f(cfg.K),
        gain=f(cfg.gain),
        sigma_v=f(cfg.sigma_v),
        sigma_w=f(cfg.sigma_w),
        threshold=f(thr),
        slow_factor=f(cfg.slow_factor),
        v_max=f(cfg.v_max),
        a_max=f(cfg.a_max),
        min_keypoints=np.asarray(cfg.min_keypoints, np.int32),
        max_rmse=f(cfg.max_reinit_rmse_px),
        max_depth=f(cfg.max_depth),
    )


# Prior standard deviations (m, rad) of the EKF when it starts from a reset's guess T_co.
_GUESS_SIGMA = (0.02, 0.02, 0.02, 0.2, 0.2, 0.2)


class _Compiled:
    """Jitted ``init`` and ``step`` for one object and method (fixed N), float32."""

    def __init__(
        self, object_name: str, method: str, mesh, gate, init_robust: str, covariance: str
    ):
        import jax
        import jax.numpy as jnp

        from jaxvs.episodes import servo
        from jaxvs.estimation import ekf, pnp
        from jaxvs.sensing import camera, detector

        self.object, self.method = object_name, method
        X_o = jnp.asarray(_model_keypoints(object_name, mesh))
        self.X_o = X_o
        self.n = int(X_o.shape[0])
        self.traces = {"init": 0, "step": 0, "teach": 0}
        P_guess = jnp.diag(jnp.square(jnp.asarray(_GUESS_SIGMA, jnp.float32)))

        def controller(p, dt):
            kw = dict(gain=p["gain"])
            if method in ("ekf", "pbvs"):
                kw["slowdown"] = servo.Slowdown(p["threshold"], p["slow_factor"])
            if method == "ekf":
                kw.update(sigma_v=p["sigma_v"], sigma_w=p["sigma_w"])
                # The server starts the filter itself (``init`` while it has no pose).
                kw.update(gate=gate, init_robust=init_robust, init_retry=False)
            return servo.make_controller(method, X_o, p["K"], dt, **kw)

        def measurement(z, Q, mask, refined):
            """The frame's keypoints; ``"isotropic"`` replaces the network's covariances (or a
            client's), but not the edge refinement's (``refined``, :class:`_EdgeRefiner`), whose
            covariances are the refined pose's and are kept, as the rendered loop does."""
            meas = detector.Measurement.create(z, Q, mask=mask)
            if covariance != "isotropic":
                return meas
            iso = detector.isotropic(meas)
            return jax.tree.map(lambda a, b: jnp.where(refined, a, b), meas, iso)

        def init(T_cdo, z, Q, mask, p, dt, guess, use_guess, refined):
            self.traces["init"] += 1  # runs only while tracing
            meas = measurement(z, Q, mask, refined)
            cs = controller(p, dt).init(T_cdo, meas)
            robust = init_robust if method == "ekf" else "none"
            T_fit, info = pnp.solve(z, meas.Q, X_o, p["K"], mask=mask, robust=robust)
            # Over the fit's inliers (all valid keypoints for "none"): one gross outlier does
            # not hold a robust start back.
            n_fit, rmse, depth = info.n_inliers, info.rmse_inliers_px, T_fit[2, 3]
            good = info.ok & (n_fit >= p["min_keypoints"]) & (rmse <= p["max_rmse"])
            good = good & (depth > 0) & (depth <= p["max_depth"])
            if method == "ekf":
                g = dataclasses.replace(
                    cs, filter=ekf.init(guess, P_guess), initialised=jnp.array(True)
                )
            else:
                g = dataclasses.replace(cs, T_prev=guess)
            cs = jax.tree.map(lambda a, b: jnp.where(use_guess, a, b), g, cs)
            return cs, good | use_guess, n_fit, rmse, depth

        def step(cs, z, Q, mask, p, dt, v_last, refined):
            self.traces["step"] += 1
            meas = measurement(z, Q, mask, refined)
            ctrl = controller(p, dt)
            cs, v, ex = ctrl.step(cs, meas)
            finite = (
                jnp.all(jnp.isfinite(v))
                & jnp.all(jnp.isfinite(ex.T_co_est))
                & jnp.all(jnp.isfinite(ex.Sigma_v))
                & jnp.isfinite(ex.entropy)  # +inf: Sigma_v is not positive definite
            )
            v_cmd = limit_velocity(v, v_last, p["v_max"], p["a_max"], dt)
            v_cmd = jnp.where(finite, v_cmd, 0.0).astype(v.dtype)
            if ctrl.applied is not None:  # the motion prior is what the robot is told, after limits
                cs = ctrl.applied(cs, v_cmd)
            # One flat vector: a single device-to-host transfer per frame (see _unpack).
            out = jnp.concatenate(
                [
                    v_cmd,
                    ex.Sigma_v.reshape(-1),
                    ex.T_co_est.reshape(-1),
                    jnp.stack([ex.entropy, ex.scale, ex.n_used, ex.ok, finite]).astype(v.dtype),
                ]
            )
            return cs, out

        def teach(z, Q, mask, p, dt, refined):
            """The taught ``T_cdo`` from F frames (F, N, 2) and its reprojection error: the
            median over the frames' keypoints (a few outliers do not refuse a good pose)."""
            self.traces["teach"] += 1
            meas = detector.Measurement(z=z, Q=Q, mask=mask, frame_ok=jnp.any(mask, -1))
            if covariance == "isotropic":  # one covariance per frame (F, N, 2, 2)
                iso = detector.isotropic(meas).Q  # but not of the edge-refined frames (F,)
                meas = dataclasses.replace(meas, Q=jnp.where(refined[:, None, None, None], Q, iso))
            T, ok = controller(p, dt).teach(meas)
            p_c = X_o @ T[:3, :3].T + T[:3, 3]
            r = jnp.linalg.norm(camera.project(p["K"], p_c)[None] - z, axis=-1)  # (F, N)
            med = jnp.nanmedian(jnp.where(mask, r, jnp.nan))
            ok = ok & jnp.all(p_c[:, 2] > 0) & jnp.isfinite(med)
            n_fit = jnp.sum(mask)
            return jnp.concatenate([T.reshape(-1), jnp.stack([ok, med, n_fit]).astype(T.dtype)])

        def prior(cs, p, dt):
            """The controller's prediction for the frame ``dt`` after its last one
            (:attr:`jaxvs.servo.Controller.prior`): ``T_co`` (4, 4), ``P`` (6, 6), ``ok``."""
            ctrl = controller(p, dt)
            if ctrl.prior is None:
                none = detector.Prior.none(jnp.float32)
                return none.T_co, none.P, none.ok
            pr = ctrl.prior(cs)
            return pr.T_co, pr.P, pr.ok

        self._prior = jax.jit(prior, compiler_options=xla_options.compiler_options())
        self._prior_compiled = False
        self._init = jax.jit(init, compiler_options=xla_options.compiler_options())
        self._teach = jax.jit(teach, compiler_options=xla_options.compiler_options())
        self._teach_frames_compiled: set[int] = set()
        self._device_put = jax.device_put
        self._step = jax.jit(step, compiler_options=xla_options.compiler_options())
        self._zero6 = jnp.zeros((6,), jnp.float32)

    def put(self, params: dict) -> dict:
        """Parameters as device arrays (once per configure, not per frame)."""
        return self._device_put(params)

    @staticmethod
    def unpack(out) -> dict:
        o = np.asarray(out)
        return dict(
            v=o[:6],
            Sigma_v=o[6:42].reshape(6, 6),
            pose=o[42:58].reshape(4, 4),
            entropy=float(o[58]),
            scale=float(o[59]),
            n_used=int(o[60]),
            ok=bool(o[61]),
            finite=bool(o[62]),
        )

    def zero_prior(self, cs):
        """The state with the motion prior set to rest (the robot was told zero velocity)."""
        if hasattr(cs, "v_prev"):
            return dataclasses.replace(cs, v_prev=self._zero6)
        return cs

    def init(self, T_cdo, z, Q, mask, params, dt, guess=None, refined=False):
        use = guess is not None
        g = np.asarray(guess if use else np.eye(4), _DTYPE)
        return self._init(
            np.asarray(T_cdo, _DTYPE),
            np.asarray(z, _DTYPE),
            np.asarray(Q, _DTYPE),
            np.asarray(mask, bool),
            params,
            np.asarray(dt, _DTYPE),
            g,
            np.asarray(use),
            np.asarray(refined, bool),
        )

    def step(self, cs, z, Q, mask, params, dt, v_last, refined=False):
        return self._step(
            cs,
            np.asarray(z, _DTYPE),
            np.asarray(Q, _DTYPE),
            np.asarray(mask, bool),
            params,
            np.asarray(dt, _DTYPE),
            np.asarray(v_last, _DTYPE),
            np.asarray(refined, bool),
        )

    def prior(self, cs, params, dt):
        """The controller's prediction for this frame, ``dt`` after the last:
        ``(T_co (4, 4), P (6, 6), ok)`` as NumPy (``ok`` False: no prediction)."""
        T, P, ok = self._prior(cs, params, np.asarray(dt, _DTYPE))
        return np.asarray(T), np.asarray(P), bool(ok)

    def teach(self, z, Q, mask, params, dt, refined=None) -> dict:
        """The taught pose from F frames: ``z`` (F, N, 2), ``Q`` (F, N, 2, 2), ``mask`` (F, N);
        ``refined`` (F,) the edge-refined frames (their covariances are kept)."""
        F = np.shape(z)[0]
        o = np.asarray(
            self._teach(
                np.asarray(z, _DTYPE),
                np.asarray(Q, _DTYPE),
                np.asarray(mask, bool),
                params,
                np.asarray(dt, _DTYPE),
                np.zeros(F, bool) if refined is None else np.asarray(refined, bool).reshape(F),
            )
        )
        return dict(T_cdo=o[:16].reshape(4, 4), ok=bool(o[16]), median_px=float(o[17]),
                    n_keypoints=int(o[18]))  # fmt: skip

    def _desired_view(self, cfg: ServoConfig):
        from jaxvs.sensing import camera

        T = np.asarray(cfg.T_cdo, np.float64)
        X = np.asarray(self.X_o, np.float64)
        p_c = X @ T[:3, :3].T + T[:3, 3]
        z = np.asarray(camera.project(np.asarray(cfg.K), p_c))
        return z, np.broadcast_to(np.eye(2), (self.n, 2, 2)), np.ones((self.n,), bool)

    def warm_up(self, cfg: ServoConfig, params: dict) -> None:
        """Compile both programs now (configure time), on the desired pose's projections."""
        z, Q, mask = self._desired_view(cfg)
        cs, *_ = self.init(cfg.T_cdo, z, Q, mask, params, cfg.dt)
        _, out = self.step(cs, z, Q, mask, params, cfg.dt, np.zeros(6))
        self.unpack(out)

    def warm_up_prior(self, cfg: ServoConfig, params: dict) -> None:
        """Compile the prior program now (a server that refines image frames needs it)."""
        if self._prior_compiled:
            return
        z, Q, mask = self._desired_view(cfg)
        cs, *_ = self.init(cfg.T_cdo, z, Q, mask, params, cfg.dt)
        self.prior(cs, params, cfg.dt)
        self._prior_compiled = True

    def warm_up_teach(self, cfg: ServoConfig, params: dict) -> None:
        """Compile the teach program for ``cfg.teach_frames`` frames (once per count)."""
        F = cfg.teach_frames
        if F in self._teach_frames_compiled:
            return
        z, Q, mask = self._desired_view(cfg)
        self.teach(
            np.broadcast_to(z, (F,) + z.shape),
            np.broadcast_to(Q, (F,) + Q.shape),
            np.broadcast_to(mask, (F,) + mask.shape),
            params,
            cfg.dt,
        )
        self._teach_frames_compiled.add(F)


# --------------------------------------------------------------------------------------------
# Image detection (keypoint_net)


def load_image_detector(object_name: str, weights: str | None = None, mesh=None):
    """``detect(image (H, W, 3) uint8) -> (z (N, 2), Q (N, 2, 2), mask (N,))`` from keypoint_net.

    Expects ``keypoint_net.load_detector(object_name, weights=None, mesh=None)`` returning such a
    callable (``mesh``, a user's part as :class:`ServoConfig` holds it, is passed only when given:
    the detector refuses weights trained for other keypoints than the part's).
    Raises :class:`ImageDetectorUnavailable` with the reason otherwise.
    """
    try:
        import keypoint_net
    except ImportError as err:
        raise ImageDetectorUnavailable(
            f"image frames need the keypoint_net package, which is not importable ({err}); "
            "send keypoints instead"
        ) from None
    factory = getattr(keypoint_net, "load_detector", None)
    if factory is None:
        raise ImageDetectorUnavailable(
            "keypoint_net has no load_detector(object, weights=None); send keypoints instead"
        )
    try:
        if mesh is None:
            return factory(object_name, weights=weights)
        return factory(object_name, weights=weights, mesh=_part(mesh))
    except Exception as err:  # missing weights, unknown object, other keypoints, ...
        raise ImageDetectorUnavailable(
            f"keypoint_net could not load a detector for {object_name!r}: {err}"
        ) from None


# --------------------------------------------------------------------------------------------
# Edge refinement of image frames (jaxvs.edges)


REFINES = ("none", "edges")
"""What the server does with an image frame's network keypoints (:class:`Server`'s ``refine``,
``jaxvs serve --refine``): uses them (``"none"``) or refines the pose on the image's edges first
(``"edges"``, :class:`_EdgeRefiner`)."""

_PNP_SUBSETS = 3  # as keypoint_net.closed_loop.NetworkDetector.pnp_subsets
_NOT_A_POSE = np.array(
    [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, -1.0], [0, 0, 0, 1.0]], _DTYPE
)  # behind the camera: a start that jaxvs.edges.refine leaves out


def _check_refine_camera(cfg: ServoConfig) -> None:
    """With edge refinement the image is searched at ``K``: ``K`` must be the intrinsics of the
    ``width`` x ``height`` image the client sends, whose principal point lies in the middle half
    of it (the check :func:`jaxvs.edges.refine` makes of a concrete ``K``)."""
    cx, cy = cfg.K[0][2], cfg.K[1][2]
    w, h = cfg.width, cfg.height
    if not (0.25 * w <= cx <= 0.75 * w and 0.25 * h <= cy <= 0.75 * h):
        raise ProtocolError(
            "K",
            f"with edge refinement (refine 'edges') K must be the intrinsics of the {w}x{h} "
            f"images the client sends: its principal point ({cx:g}, {cy:g}) must lie in the "
            f"middle half of the image, [{0.25 * w:g}, {0.75 * w:g}] x [{0.25 * h:g}, "
            f"{0.75 * h:g}]",
        )


class _EdgeRefiner:
    """The edge refinement of one part's image frames, float32 (what
    ``keypoint_net.closed_loop``'s ``refine="edges"`` does in the rendered loop).

    From an image frame's network keypoints and the controller's prediction for the frame
    (:attr:`jaxvs.servo.Controller.prior`, where it has one), :meth:`__call__` refines the pose
    on the image's edges (:func:`jaxvs.edges.refine`, default :class:`jaxvs.edges.RefineConfig`)
    from the starts: the prediction's pose, a Cauchy-robust PnP (:func:`jaxvs.pnp.solve`, the
    :func:`jaxvs.detector.isotropic` covariances) on the network's keypoints, and the same PnP
    on each of three fixed subsets of them (subset ``j`` leaves out the keypoints ``i`` with
    ``i % 3 == j``); without a prediction the full PnP is the first start. Where the refinement
    is trusted (:attr:`jaxvs.edges.RefineInfo.ok`) the keypoints are
    :func:`jaxvs.edges.keypoints` of the refined pose (every keypoint in front of the camera
    and inside the image; the rest masked), else the network's unchanged.

    The part's :func:`jaxvs.edges.model` is built once (host side, seconds; cached); one
    program per image size, compiled by :meth:`warm_up` when the server is configured; ``K``
    is a traced argument (a ``configure`` of the intrinsics does not recompile).
    """

    def __init__(self, object_name: str, mesh=None, refine_cfg=None):
        import jax
        import jax.numpy as jnp

        from jaxvs.estimation import edges, pnp
        from jaxvs.sensing import camera, detector, objects

        part = _part(mesh)
        obj = objects.get(object_name) if part is None else part.load(object_name)
        self.object = object_name
        self.cfg = edges.RefineConfig() if refine_cfg is None else refine_cfg
        self.edge_model = edges.model(obj, dtype=jnp.float32)
        X_o = jnp.asarray(_model_keypoints(object_name, mesh))
        n = int(X_o.shape[0])
        subsets = jnp.asarray(np.stack([np.arange(n) % _PNP_SUBSETS != j
                                        for j in range(_PNP_SUBSETS)]))  # fmt: skip
        cfg = self.cfg
        self._sizes: set[tuple[int, int]] = set()

        def run(image, z, Q, mask, K, T_prior, prior_ok, em):
            height, width = image.shape[:2]
            dtype = z.dtype
            Q_iso = detector.isotropic(detector.Measurement.create(z, Q, mask=mask)).Q
            bad = jnp.asarray(_NOT_A_POSE, dtype)

            def solve(m):
                T, info = pnp.solve(z, Q_iso, X_o, K, mask=m, robust="cauchy")
                return jnp.where(info.ok, T, bad)

            T_pnp = solve(mask)
            T_sub = jax.vmap(solve)(mask[None] & subsets)
            start0 = jnp.where(prior_ok, T_prior, T_pnp)
            others = jnp.concatenate([jnp.where(prior_ok, T_pnp, bad)[None], T_sub])
            T_ref, info = edges.refine(image, start0, em, K, cfg, starts=others)
            z_e, Q_e = edges.keypoints(T_ref, info.cov, X_o, K)
            _, depth = detector.project_model(T_ref, X_o, K)
            finite = jnp.all(jnp.isfinite(z_e), -1) & jnp.all(jnp.isfinite(Q_e), (-1, -2))
            inside = camera.in_image(jnp.where(finite[:, None], z_e, -1.0), width, height)
            m_e = finite & (depth > 1e-3) & inside
            z_e = jnp.where(m_e[:, None], z_e, 0.0)
            Q_e = jnp.where(m_e[:, None, None], Q_e, jnp.eye(2, dtype=dtype))
            ok = info.ok
            return (
                jnp.where(ok, z_e, z),
                jnp.where(ok, Q_e, Q),
                jnp.where(ok, m_e, mask),
                ok,
                info.rms_px,
                T_ref,
            )

        self._run = jax.jit(run, compiler_options=xla_options.compiler_options())

    def __call__(self, image, z, Q, mask, K, prior=None) -> tuple:
        """``(z, Q, mask, refined, rms_px, T_co)``: the keypoints to use, whether they are the
        refined pose's, the refinement's weighted RMS edge residual (px, inf without one) and
        its pose; ``prior`` an optional ``(T_co (4, 4), ok)`` first start."""
        T_p, ok_p = (np.eye(4), False) if prior is None else prior
        out = self._run(
            np.asarray(image, np.uint8),
            np.asarray(z, _DTYPE),
            np.asarray(Q, _DTYPE),
            np.asarray(mask, bool),
            np.asarray(K, _DTYPE),
            np.asarray(T_p, _DTYPE),
            np.asarray(ok_p, bool),
            self.edge_model,
        )
        z, Q, mask, ok, rms, T = (np.asarray(a) for a in out)
        return (z.astype(np.float64), Q.astype(np.float64), mask.astype(bool), bool(ok),
                float(rms), T.astype(np.float64))  # fmt: skip

    def warm_up(self, cfg: ServoConfig) -> None:
        """Compile the program for ``cfg``'s image size now (once per size)."""
        size = (cfg.width, cfg.height)
        if size in self._sizes:
            return
        n = len(_model_keypoints(cfg.object, cfg.mesh))
        self(np.zeros((cfg.height, cfg.width, 3), np.uint8), np.zeros((n, 2)),
             np.broadcast_to(np.eye(2), (n, 2, 2)), np.zeros(n, bool), cfg.K)  # fmt: skip
        self._sizes.add(size)


# Edge models and refinement programs per (object, mesh, settings), shared by the servers of a
# process.
_REFINERS: dict[tuple, _EdgeRefiner] = {}


def _edge_refiner(cfg: ServoConfig, refine_cfg=None) -> _EdgeRefiner:
    from jaxvs.estimation import edges

    # None and an explicit RefineConfig() are one setting: one edge model, one program.
    key = (cfg.object, _part(cfg.mesh), edges.RefineConfig() if refine_cfg is None else refine_cfg)
    if key not in _REFINERS:
        _REFINERS[key] = _EdgeRefiner(cfg.object, cfg.mesh, refine_cfg)
    return _REFINERS[key]


# --------------------------------------------------------------------------------------------
# The server


@dataclasses.dataclass(frozen=True)
class Curve:
    """ZeroMQ CURVE keys of a server: its secret certificate (from ``jaxvs keys``) and the folder
    of the public certificates of the clients allowed to connect."""

    server_secret: str
    clients: str


def is_local_endpoint(endpoint: str) -> bool:
    """True for ``ipc://``/``inproc://`` and ``tcp://`` on a loopback address (127.0.0.0/8,
    ::1, localhost); False for anything else, wildcards and interface names included."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    if not endpoint.startswith("tcp://"):
        return False
    host = endpoint[len("tcp://") :].rsplit(":", 1)[0]
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# Compiled programs are pure functions of (object, mesh, method, gate, init_robust, covariance): servers in
# one process share them.
_COMPILED: dict[tuple, _Compiled] = {}


class _Servo:
    """The servo state machine behind the socket (no I/O: testable on its own)."""

    def __init__(
        self,
        cfg: ServoConfig,
        image_detector,
        clock: Callable[[], float],
        refiner: _EdgeRefiner | None = None,
    ):
        self.clock = clock
        self.image_detector = image_detector
        self.refiner = refiner  # image frames' edge refinement (None: the network's keypoints)
        self.compiled: dict[tuple, _Compiled] = {}
        self.apply_config(cfg)

    # -- configuration -------------------------------------------------------------------
    def apply_config(self, cfg: ServoConfig) -> None:
        key = (cfg.object, _part(cfg.mesh), cfg.method, cfg.gate, cfg.init_robust, cfg.covariance)
        if key not in _COMPILED:
            c = _Compiled(
                cfg.object, cfg.method, cfg.mesh, cfg.gate, cfg.init_robust, cfg.covariance
            )
            c.warm_up(cfg, c.put(_params(cfg)))
            _COMPILED[key] = c
        self.compiled[key] = _COMPILED[key]
        params = self.compiled[key].put(_params(cfg))
        self.compiled[key].warm_up_teach(cfg, params)
        if self.refiner is not None:  # an image frame must not wait for XLA either
            self.compiled[key].warm_up_prior(cfg, params)
            self.refiner.warm_up(cfg)
        self.cfg, self.params, self.c = cfg, params, self.compiled[key]
        self.teach_buffer: list[tuple] = []  # (z, Q, mask, refined) of a teach in progress
        self.reset(None)

    def reset(self, guess) -> None:
        self.cs = None  # no pose: the next frame (re-)initialises
        self.guess = guess
        self.last_seq: int | None = None
        self.last_stamp: float | None = None
        self.v_last = np.zeros(6, _DTYPE)
        self.bad_frames = 0
        self.lost_reason = "no pose yet: waiting for the first frame"

    def robot_told_to_stop(self) -> None:
        self.v_last = np.zeros(6, _DTYPE)
        if self.cs is not None:
            self.cs = self.c.zero_prior(self.cs)

    # -- frames --------------------------------------------------------------------------
    def frame(self, f: _Frame) -> dict:
        cfg = self.cfg
        now = self.clock()
        if cfg.max_age is not None and f.stamp - now > 1.0:
            raise ProtocolError(
                "stamp", f"is {f.stamp - now:.3f} s in the future: synchronise the clocks"
            )
        if self.last_seq is not None and f.seq <= self.last_seq:
            return self._stop("stale", f.seq, f"out of order: seq {f.seq} after {self.last_seq}")
        if self.last_stamp is not None and f.stamp < self.last_stamp:
            return self._stop(
                "stale", f.seq, f"out of order: stamp {f.stamp} before {self.last_stamp}"
            )
        if cfg.max_age is not None and now - f.stamp > cfg.max_age:
            self._advance(f)
            return self._stop(
                "stale", f.seq, f"frame is {now - f.stamp:.3f} s old (max_age {cfg.max_age} s)"
            )
        # Detect before accepting the frame: an image the detector refuses is a malformed
        # request (an error that leaves the sequence where it was), not a frame.
        z, Q, mask = f.z, f.Q, f.mask
        if f.image is not None:
            z, Q, mask = self._detect(f.image)
        gap = None if self.last_seq is None else f.seq - self.last_seq - 1
        self._advance(f)
        if gap is not None and gap > cfg.max_gap:
            return self._stop("stale", f.seq, f"gap: {gap} frame(s) missing before seq {f.seq}")
        dt = f.dt if f.dt is not None else cfg.dt
        refined, diag = False, {}  # diag: the reply's refinement fields (image frames only)
        if f.image is not None and self.refiner is not None:
            z, Q, mask, refined, diag = self._refine(f.image, z, Q, mask, self._prior(dt))

        if self.cs is None:
            cs, accepted, n_valid, rmse, depth = self.c.init(
                cfg.T_cdo, z, Q, mask, self.params, dt, self.guess, refined
            )
            if not bool(accepted):
                self.lost_reason = (
                    f"no pose: PnP (re-)initialisation failed ({int(n_valid)} keypoints fit, "
                    f"RMS error {float(rmse):.1f} px, object depth {float(depth):.3g} m; needs "
                    f">= {cfg.min_keypoints}, <= {cfg.max_reinit_rmse_px} px and depth in "
                    f"(0, {cfg.max_depth}] m)"
                )
                return self._stop("lost", f.seq, self.lost_reason, **diag)
            # The EKF started from this frame's keypoints: its update must not count them a
            # second time (the step predicts only; the reply's n_used is the PnP's).
            started_from = int(n_valid) if self.guess is None and cfg.method == "ekf" else None
            self.cs, self.guess, self.bad_frames = cs, None, 0
            self.v_last = np.zeros(6, _DTYPE)
        else:
            started_from = None

        step_mask = mask if started_from is None else np.zeros_like(mask)
        cs, out = self.c.step(self.cs, z, Q, step_mask, self.params, dt, self.v_last, refined)
        out = self.c.unpack(out)
        if started_from is not None:
            out["n_used"] = started_from
        # A bad frame: too few usable keypoints, or (PBVS, IBVS) no pose from this frame's PnP,
        # whose zero velocity and previous pose are no servo (the EKF predicts through it).
        bad = out["n_used"] < cfg.min_keypoints or (cfg.method != "ekf" and not out["ok"])
        self.bad_frames = self.bad_frames + 1 if bad else 0
        reason = None
        if not out["finite"]:
            reason = "the estimate became non-finite or its velocity covariance degenerate"
        elif cfg.entropy_lost is not None and out["entropy"] > cfg.entropy_lost:
            reason = (
                f"velocity entropy {float(out['entropy']):.2f} nats above entropy_lost "
                f"{cfg.entropy_lost}"
            )
        elif self.bad_frames >= cfg.lost_frames:
            reason = (
                f"{self.bad_frames} consecutive frames with fewer than {cfg.min_keypoints} "
                "usable keypoints"
            )
        if reason is not None:
            self.cs = None
            self.lost_reason = f"lost: {reason}; reset or send keypoints for PnP re-initialisation"
            return self._stop("lost", f.seq, self.lost_reason, **diag)
        self.cs = cs
        self.v_last = out["v"].astype(_DTYPE)
        return _reply(
            "frame",
            "ok",
            seq=f.seq,
            velocity=out["v"],
            covariance=out["Sigma_v"],
            entropy=out["entropy"],
            slowed=out["scale"] < 1.0,
            pose=out["pose"],
            n_used=out["n_used"],
            **diag,
        )

    # -- teach-by-showing ------------------------------------------------------------------
    def teach(self, f: _TeachFrame) -> dict:
        """Collect one frame taken at the desired pose; after ``teach_frames`` of them, set
        ``T_cdo`` to the controller's estimate (the servo resets) or, when none is found,
        keep it and say why. The robot is told zero velocity throughout."""
        cfg = self.cfg
        self.robot_told_to_stop()
        z, Q, mask = (f.z, f.Q, f.mask) if f.image is None else self._detect(f.image)
        refined, diag = False, {}
        if f.image is not None and self.refiner is not None:  # no prediction: the robot is held
            z, Q, mask, refined, diag = self._refine(f.image, z, Q, mask, None)
        if f.restart:
            self.teach_buffer = []
        self.teach_buffer.append((z, Q, mask, refined))
        F = cfg.teach_frames
        counts = dict(frames=len(self.teach_buffer), needed=F, n_keypoints=int(np.sum(mask)))
        counts.update(diag)
        if len(self.teach_buffer) < F:
            return _reply("teach", "collecting", **counts)
        zs, Qs, masks, refs = (np.stack(a) for a in zip(*self.teach_buffer, strict=True))
        self.teach_buffer = []
        out = self.c.teach(zs, Qs, masks, self.params, cfg.dt, refs)
        counts["n_keypoints_total"] = out["n_keypoints"]  # over all F frames; n_keypoints: this one
        med = out["median_px"]
        if not out["ok"] or med > cfg.max_reinit_rmse_px:
            why = (
                "no pose in front of the camera"
                if not out["ok"]
                else f"median reprojection error {med:.1f} px > max_reinit_rmse_px "
                f"{cfg.max_reinit_rmse_px}"
            )
            return _reply(
                "teach",
                "lost",
                error=f"teach-by-showing failed ({why}, from {F} frames); T_cdo unchanged",
                median_px=None if not math.isfinite(med) else med,
                **counts,
            )
        T = out["T_cdo"].astype(np.float64)
        T[3] = (0.0, 0.0, 0.0, 1.0)
        self.apply_config(dataclasses.replace(cfg, T_cdo=tuple(map(tuple, T.tolist()))))
        return _reply("teach", "ok", T_cdo=T.tolist(), median_px=med, **counts)

    def _advance(self, f: _Frame) -> None:
        self.last_seq, self.last_stamp = f.seq, f.stamp

    def _stop(self, status: str, seq, message: str, **extra) -> dict:
        self.robot_told_to_stop()
        return _reply("frame", status, seq=seq, error=message, **extra)

    def _prior(self, dt: float):
        """The first start of this frame's edge refinement, ``(T_co, ok)``: the controller's
        prediction for the frame (:attr:`jaxvs.servo.Controller.prior`: the EKF's
        :func:`jaxvs.ekf.predict` with the last command over ``dt``, the one its step starts
        from; PBVS and IBVS: the last frame's PnP pose) while it has a pose, a reset's guess
        ``T_co`` before the first frame, else None."""
        if self.cs is not None:
            T, _, ok = self.c.prior(self.cs, self.params, dt)
            return T, ok
        if self.guess is not None:
            return np.asarray(self.guess, np.float64), True
        return None

    def _refine(self, image, z, Q, mask, prior):
        """The network's keypoints refined on the image's edges (:class:`_EdgeRefiner`):
        ``(z, Q, mask, refined, reply fields)``."""
        z, Q, mask, ok, rms, _ = self.refiner(image, z, Q, mask, self.cfg.K, prior)
        fields = {"refined": ok, "refine_rms_px": rms if math.isfinite(rms) else None}
        return z, Q, mask, ok, fields

    def _detect(self, image):
        try:
            z, Q, mask = self.image_detector(image)
        except ValueError as err:  # e.g. an image size the network was not trained for
            raise ProtocolError("image", f"the keypoint detector refused it: {err}") from None
        n = self.c.n
        z = np.asarray(z, np.float64).reshape(n, 2)
        Q = np.asarray(Q, np.float64).reshape(n, 2, 2)
        mask = np.asarray(mask, bool).reshape(n)
        ok = np.all(np.isfinite(z), -1) & np.all(np.isfinite(Q), (-1, -2))
        mask = mask & ok
        z = np.where(mask[:, None], z, 0.0)
        Q = np.where(mask[:, None, None], Q, np.eye(2))
        return z, Q, mask


def _encode_reply(reply: dict) -> bytes:
    """Strict JSON (no NaN or Infinity literals, which PROTOCOL.md forbids and strict parsers
    refuse); a reply that would need one becomes an error reply saying so."""
    try:
        return json.dumps(reply, allow_nan=False).encode()
    except ValueError:
        log.error("reply with a non-finite number replaced by an error: %r", reply)
        bad = _reply(
            reply.get("type", "error"),
            "error",
            seq=reply.get("seq"),
            error="internal: the reply held a non-finite number",
        )
        return json.dumps(bad, allow_nan=False).encode()


def _as_list(x):
    return None if x is None else np.asarray(x, np.float64).tolist()


def _reply(
    type_,
    status,
    *,
    seq=None,
    velocity=None,
    covariance=None,
    entropy=None,
    slowed=False,
    pose=None,
    error=None,
    **extra,
) -> dict:
    """Every reply has the same keys; ``velocity`` is zero unless ``status`` is ok."""
    v = np.zeros(6) if velocity is None or status != "ok" else velocity
    return {
        "type": type_,
        "seq": seq,
        "status": status,
        "velocity": _as_list(v),
        "covariance": _as_list(covariance),
        "entropy": entropy,
        "slowed": slowed,
        "pose": _as_list(pose),
        "error": error,
        **extra,
    }


class Server:
    """The servo server on a ZeroMQ ``ROUTER`` socket.

    Args:
      config: the initial :class:`ServoConfig` (the object and method are compiled now).
      bind: endpoint; anything but loopback or ``ipc://`` needs ``curve``.
      curve: :class:`Curve` keys (CURVE authentication and encryption), or None.
      image_detector: ``detect(image) -> (z, Q, mask)`` for image frames; None tries
        :func:`load_image_detector` (with ``keypoint_weights``) and otherwise answers image frames
        with the reason.
      keypoint_weights: the weights file of that detector; None: the object's shipped weights.
        Named weights must load: otherwise the server raises :class:`ImageDetectorUnavailable`
        rather than start, and a ``configure`` of another object that they do not fit is an
        ``object`` error that changes nothing.
      max_header_bytes, max_message_bytes: larger requests are answered with an error; ten times
        ``max_message_bytes`` in one frame disconnects the peer (ZMQ_MAXMSGSIZE).
      clock: seconds, the clock that frame ``stamp`` values are compared with.
      refine: one of :data:`REFINES` (``jaxvs serve --refine``). ``"edges"``: every image frame's
        (and image teach frame's) network keypoints are refined on the image's edges
        (:class:`_EdgeRefiner`: :func:`jaxvs.edges.refine` from the controller's prediction for
        the frame and PnP on the keypoints), and the controller gets the refined pose's
        keypoints where the refinement is trusted, else the network's; the replies to those
        frames add ``refined`` and ``refine_rms_px``. The part's edge model is built here (and
        again for a ``configure`` of another object), on the host. It needs image frames (an
        image detector) and a ``K`` that is the intrinsics of the ``width`` x ``height`` images
        the client sends (principal point in the middle half of the image).
      refine_cfg: the refinement's :class:`jaxvs.edges.RefineConfig` (None: its defaults;
        :data:`jaxvs.edges.SINGLE_PATH` is two to three times faster on a CPU from a start a
        few pixels off and converges less often, ``jaxvs serve --refine-paths one``;
        :data:`jaxvs.edges.TRACKING` about three times faster from a tracking prior,
        ``--refine-paths tracking``; :data:`jaxvs.edges.WIDE` a wider basin,
        ``--refine-paths wide``).

    Raises:
      ValueError: a non-loopback ``bind`` without ``curve``; an unknown ``refine``; a
        ``refine_cfg`` that is not a :class:`jaxvs.edges.RefineConfig`; with
        ``refine="edges"``, a ``config`` whose ``K`` does not fit its image size
        (:class:`ProtocolError` naming ``K``).
      ImageDetectorUnavailable: named ``keypoint_weights`` that do not load, or
        ``refine="edges"`` without an image detector.
    """

    def __init__(
        self,
        config: ServoConfig = ServoConfig(),
        *,
        bind: str = DEFAULT_BIND,
        curve: Curve | None = None,
        image_detector: Callable | None = None,
        keypoint_weights: str | None = None,
        max_header_bytes: int = 65536,
        max_message_bytes: int = 16 * 2**20,
        clock: Callable[[], float] = time.time,
        refine: str = "none",
        refine_cfg=None,
    ):
        if refine not in REFINES:
            raise ValueError(f"refine must be one of {list(REFINES)}, got {refine!r}")
        if refine_cfg is not None:
            from jaxvs.estimation import edges

            if not isinstance(refine_cfg, edges.RefineConfig):
                raise ValueError(
                    f"refine_cfg must be a jaxvs.edges.RefineConfig or None, got "
                    f"{type(refine_cfg).__name__}"
                )
        self.refine_cfg = refine_cfg
        if refine == "edges":
            _check_refine_camera(config)
        if curve is None and not is_local_endpoint(bind):
            raise ValueError(
                f"bind {bind!r} is not a loopback address: serving the network needs CURVE "
                "authentication (generate keys with `jaxvs keys`, pass --curve-secret and "
                "--curve-clients)"
            )
        self.bind = bind
        self.curve = curve
        self.max_header_bytes = max_header_bytes
        self.max_message_bytes = max_message_bytes
        self._detector_injected = image_detector is not None
        self._weights = keypoint_weights
        if image_detector is None:
            try:
                image_detector = load_image_detector(config.object, keypoint_weights, config.mesh)
            except ImageDetectorUnavailable as err:
                if keypoint_weights is not None:  # named weights that do not load: do not start
                    raise
                image_detector = str(err)
        self.refine = refine
        refiner = None
        if refine == "edges":
            if not callable(image_detector):
                raise ImageDetectorUnavailable(
                    f"edge refinement (refine 'edges') needs image frames, which are unavailable: "
                    f"{image_detector}"
                )
            refiner = _edge_refiner(config, refine_cfg)
        self.servo = _Servo(config, image_detector, clock, refiner)
        self.requests = 0
        self._socket = None
        self._auth = None
        self._ctx = None
        self._stop = threading.Event()
        self.endpoint: str | None = None
        self._frame_status: str | None = None

    def _log_reply(self, reply: dict) -> None:
        """An INFO line (``jaxvs serve --verbose`` shows them) for every request but a
        frame, and for a frame whose status differs from the previous frame's (the robot
        starting, stopping, getting lost and found again), with the reason."""
        type_, status, err = reply.get("type"), reply.get("status"), reply.get("error")
        if type_ == "frame":
            if status == self._frame_status:
                return
            self._frame_status = status
            type_ = f"frame seq {reply.get('seq')}"
        log.info("%s: %s%s", type_, status, f" ({err})" if err else "")

    # -- protocol (no I/O) -----------------------------------------------------------------
    def handle(self, parts: Sequence[bytes]) -> dict:
        """Answer one request (its frames, without the routing envelope). Never raises."""
        self.requests += 1
        type_ = None
        try:
            if not parts:
                raise ProtocolError("header", "missing (empty message)")
            size = sum(len(p) for p in parts)
            if size > self.max_message_bytes:
                raise ProtocolError(
                    "message", f"is {size} bytes, more than the {self.max_message_bytes} allowed"
                )
            if len(parts) > 2:
                raise ProtocolError("payload", f"at most 1 payload frame, got {len(parts) - 1}")
            h = parse_header(parts[0], self.max_header_bytes)
            type_ = h["type"]
            if type_ == "frame":
                fast = b"true" not in parts[0] and b"false" not in parts[0]
                return self._on_frame(h, list(parts[1:]), fast)
            return getattr(self, f"_on_{type_}")(h, list(parts[1:]))
        except ProtocolError as err:
            msg = str(err)
        except Exception as err:  # a bug must not stop the robot's server: answer and log
            log.exception("internal error")
            msg = f"internal: {type(err).__name__}: {err}"
        self.servo.robot_told_to_stop()
        return _reply(type_, "error", error=msg)

    def _on_ping(self, h, payloads):
        _check_fields(h, "ping", (), ())
        _no_payload(payloads)
        s = self.servo
        return _reply(
            "ping",
            "ok",
            protocol=PROTOCOL_VERSION,
            config=s.cfg.to_json(),
            keypoints=np.asarray(s.c.X_o, np.float64).tolist(),
            tracking=s.cs is not None,
            teaching=len(s.teach_buffer),
            image_frames=callable(s.image_detector),
            refine=self.refine,
            compiled=[
                {"object": o, "method": m, "gate": g, "init_robust": r, "covariance": q, **c.traces}
                for (o, _, m, g, r, q), c in s.compiled.items()
            ],
        )

    def _on_configure(self, h, payloads):
        _no_payload(payloads)
        cfg = parse_configure(h, self.servo.cfg)
        if self.refine == "edges":
            _check_refine_camera(cfg)
        detector = self.servo.image_detector
        if not self._detector_injected and cfg.object != self.servo.cfg.object:
            try:
                detector = load_image_detector(cfg.object, self._weights, cfg.mesh)
            except ImageDetectorUnavailable as err:
                if self._weights is not None:  # the server's named weights: refuse, change nothing
                    raise ProtocolError(
                        "object",
                        f"{err} (the server's keypoint weights {self._weights!r}); "
                        "configuration unchanged",
                    ) from None
                detector = str(err)
        if self.refine == "edges":  # another part, another edge model (none: no image frames)
            self.servo.refiner = _edge_refiner(cfg, self.refine_cfg) if callable(detector) else None
        self.servo.apply_config(cfg)
        self.servo.image_detector = detector
        return _reply("configure", "ok", config=cfg.to_json())

    def _on_reset(self, h, payloads):
        _check_fields(h, "reset", (), ("T_co",))
        _no_payload(payloads)
        guess = _optional(h.get("T_co"), _pose, "T_co")
        if guess is not None and guess[2, 3] <= 0:
            raise ProtocolError("T_co", "the object must be in front of the camera (t_z > 0)")
        self.servo.reset(guess)
        return _reply("reset", "ok")

    def _on_teach(self, h, payloads):
        f = parse_teach(h, payloads, self.servo.cfg, self.servo.c.n)
        if f.image is not None and not callable(self.servo.image_detector):
            raise ProtocolError(
                "image", f"image frames are unavailable: {self.servo.image_detector}"
            )
        return self.servo.teach(f)

    def _on_frame(self, h, payloads, fast=False):
        f = parse_frame(h, payloads, self.servo.cfg, self.servo.c.n, fast)
        if f.image is not None and not callable(self.servo.image_detector):
            raise ProtocolError(
                "image", f"image frames are unavailable: {self.servo.image_detector}"
            )
        return self.servo.frame(f)

    # -- sockets ---------------------------------------------------------------------------
    def start(self) -> str:
        """Bind the socket (and start the CURVE authenticator); return the bound endpoint."""
        import zmq

        self._ctx = zmq.Context()
        sock = self._ctx.socket(zmq.ROUTER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.MAXMSGSIZE, 10 * self.max_message_bytes)
        sock.setsockopt(zmq.ROUTER_MANDATORY, 0)
        if self.curve is not None:
            import zmq.auth
            from zmq.auth.thread import ThreadAuthenticator

            if not os.path.isdir(self.curve.clients):
                raise ValueError(f"curve clients folder {self.curve.clients!r} does not exist")
            public, secret = zmq.auth.load_certificate(self.curve.server_secret)
            if secret is None:
                raise ValueError(f"{self.curve.server_secret!r} holds no secret key")
            self._auth = ThreadAuthenticator(self._ctx)
            self._auth.start()
            self._auth.configure_curve(domain="*", location=self.curve.clients)
            sock.curve_secretkey = secret
            sock.curve_publickey = public
            sock.curve_server = True
        sock.bind(self.bind)
        self._socket = sock
        self.endpoint = sock.getsockopt_string(zmq.LAST_ENDPOINT)
        return self.endpoint

    def serve_forever(self, poll_ms: int = 100) -> None:
        """Answer requests until :meth:`stop` (or KeyboardInterrupt)."""
        import zmq

        if self._socket is None:
            self.start()
        sock = self._socket
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        while not self._stop.is_set():
            if not poller.poll(poll_ms):
                continue
            try:
                frames = sock.recv_multipart(zmq.NOBLOCK, copy=True)
            except zmq.Again:
                continue
            envelope, parts = _split_envelope(frames)
            reply = self.handle(parts)
            self._log_reply(reply)
            try:
                sock.send_multipart(envelope + [_encode_reply(reply)], zmq.NOBLOCK)
            except zmq.ZMQError as err:  # the peer went away
                log.warning("reply dropped: %s", err)

    def serve_in_thread(self) -> threading.Thread:
        """Start :meth:`serve_forever` in a daemon thread (for tests and notebooks)."""
        if self._socket is None:
            self.start()
        t = threading.Thread(target=self.serve_forever, daemon=True, name="jaxvs-bridge")
        t.start()
        self._thread = t
        return t

    def stop(self) -> None:
        self._stop.set()
        t = getattr(self, "_thread", None)
        if t is not None:
            t.join(5.0)
        if self._auth is not None:
            self._auth.stop()
        if self._socket is not None:
            self._socket.close(0)
        if self._ctx is not None:
            self._ctx.term()
        self._socket = self._ctx = self._auth = None


def _no_payload(payloads):
    if payloads:
        raise ProtocolError("payload", f"this request takes no payload, got {len(payloads)}")


def _split_envelope(frames: list[bytes]):
    """ROUTER frames -> (envelope to echo, request parts).

    The envelope is the routing identity and, for REQ peers, everything up to the first empty
    delimiter frame (REQ_CORRELATE adds a request id before it); a DEALER peer that sends no
    delimiter gets its identity only.
    """
    for i in range(1, len(frames)):
        if frames[i] == b"":
            return frames[: i + 1], frames[i + 1 :]
    return frames[:1], frames[1:]


# --------------------------------------------------------------------------------------------
# Keys


def generate_keys(directory: str, name: str) -> tuple[str, str]:
    """CURVE keypair files ``<name>.key`` (public) and ``<name>.key_secret`` in ``directory``."""
    import zmq.auth

    os.makedirs(directory, exist_ok=True)
    public, secret = zmq.auth.create_certificates(directory, name)
    os.chmod(secret, 0o600)
    return public, secret


# --------------------------------------------------------------------------------------------
# The client


@dataclasses.dataclass(frozen=True)
class Reply:
    """A server reply: ``status`` (ok | stale | lost | error), ``velocity`` (6,) always (zero
    unless ok), ``covariance`` (6, 6), ``entropy``, ``slowed``, ``pose`` (4, 4) for ok frames,
    ``error`` message otherwise, ``raw`` the whole JSON reply."""

    status: str
    seq: int | None
    velocity: np.ndarray
    covariance: np.ndarray | None
    entropy: float | None
    slowed: bool
    pose: np.ndarray | None
    error: str | None
    raw: dict

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @staticmethod
    def from_json(d: dict) -> Reply:
        arr = lambda x: None if x is None else np.asarray(x, np.float64)  # noqa: E731
        return Reply(
            status=d["status"],
            seq=d.get("seq"),
            velocity=np.asarray(d.get("velocity") or _ZERO6, np.float64),
            covariance=arr(d.get("covariance")),
            entropy=d.get("entropy"),
            slowed=bool(d.get("slowed", False)),
            pose=arr(d.get("pose")),
            error=d.get("error"),
            raw=d,
        )


class Client:
    """A REQ client of :class:`Server`.

    Args:
      endpoint: e.g. ``"tcp://127.0.0.1:5555"``.
      timeout: seconds to wait for a reply (``configure`` waits ``configure_timeout``: it may
        compile); a late reply raises TimeoutError and the client stays usable.
      server_key: the server's public certificate (``server.key``) for CURVE, with
      client_secret: this client's secret certificate (``<name>.key_secret``).
    """

    def __init__(
        self,
        endpoint: str = DEFAULT_BIND,
        *,
        timeout: float = 2.0,
        configure_timeout: float = 300.0,
        server_key: str | None = None,
        client_secret: str | None = None,
    ):
        import zmq

        self.endpoint = endpoint
        self.timeout = timeout
        self.configure_timeout = configure_timeout
        self._ctx = zmq.Context()
        self._sock = self._ctx.socket(zmq.REQ)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.REQ_RELAXED, 1)
        self._sock.setsockopt(zmq.REQ_CORRELATE, 1)
        if (server_key is None) != (client_secret is None):
            raise ValueError("CURVE needs both server_key and client_secret")
        if server_key is not None:
            import zmq.auth

            server_public, _ = zmq.auth.load_certificate(server_key)
            public, secret = zmq.auth.load_certificate(client_secret)
            if secret is None:
                raise ValueError(f"{client_secret!r} holds no secret key")
            self._sock.curve_serverkey = server_public
            self._sock.curve_publickey = public
            self._sock.curve_secretkey = secret
        self._sock.connect(endpoint)
        self._seq = -1

    def request(
        self, header: dict | bytes, *payloads: bytes, timeout: float | None = None
    ) -> Reply:
        """Send a header (a dict, or raw bytes as they are) and payloads; wait for the reply.

        Raises:
          TimeoutError: the request could not be sent, or no reply came, within ``timeout``
            (default: the client's) seconds.
        """
        import zmq

        raw = header if isinstance(header, bytes) else json.dumps(header).encode()
        wait = self.timeout if timeout is None else timeout
        # A REQ socket with no connected peer (none yet, or one that refused the CURVE
        # handshake and is being reconnected) blocks in send: bound that wait too.
        self._sock.setsockopt(zmq.SNDTIMEO, int(wait * 1000))
        try:
            self._sock.send_multipart([raw, *payloads])
        except zmq.Again:
            raise TimeoutError(f"could not send to {self.endpoint} within {wait} s") from None
        if not self._sock.poll(int(wait * 1000)):
            raise TimeoutError(f"no reply from {self.endpoint} within {wait} s")
        return Reply.from_json(json.loads(self._sock.recv_multipart()[-1]))

    def ping(self) -> Reply:
        return self.request({"type": "ping"})

    def configure(self, **fields) -> Reply:
        return self.request(
            {"type": "configure", **_jsonable(fields)}, timeout=self.configure_timeout
        )

    def reset(self, T_co=None) -> Reply:
        h = {"type": "reset"}
        if T_co is not None:
            h["T_co"] = np.asarray(T_co, np.float64).tolist()
        self._seq = -1
        return self.request(h)

    def frame(
        self, keypoints, covariances=None, *, mask=None, seq=None, stamp=None, dt=None
    ) -> Reply:
        """One keypoint frame: ``keypoints`` (N, 2) px, ``covariances`` (N, 2, 2) px^2 or None,
        ``mask`` (N,) False for undetected keypoints; ``seq`` defaults to the next number and
        ``stamp`` to now (``time.time()``)."""
        h = self._frame_header(seq, stamp, dt)
        return self.request({**h, **_keypoint_fields(keypoints, covariances, mask)})

    def teach(self, keypoints, covariances=None, *, mask=None, restart=False) -> Reply:
        """One teach-by-showing frame (the robot held at the desired pose): ``keypoints``
        (N, 2) px, ``covariances`` (N, 2, 2) px^2 or None, ``mask`` (N,). ``status`` is
        ``collecting`` until the ``teach_frames``-th, then ``ok`` (``raw["T_cdo"]``, now the
        servo's desired pose) or ``lost``; ``restart`` drops the frames collected so far.
        ``raw["n_keypoints"]`` is this frame's keypoint count in every reply; the last adds
        ``raw["n_keypoints_total"]``, the count over all the frames taught from."""
        h = {"type": "teach", "restart": bool(restart)}
        return self.request({**h, **_keypoint_fields(keypoints, covariances, mask)})

    def teach_image(self, image, *, restart=False) -> Reply:
        """One teach-by-showing image frame (H, W, 3) uint8 (see :meth:`teach`)."""
        img = np.ascontiguousarray(image)
        h = {"type": "teach", "restart": bool(restart)}
        h["image"] = {"shape": list(img.shape), "dtype": str(img.dtype)}
        return self.request(h, img.tobytes())

    def frame_image(self, image, *, seq=None, stamp=None, dt=None) -> Reply:
        """One image frame (H, W, 3) uint8, the configured ``height`` x ``width`` camera image
        that ``K`` describes; the server runs keypoint_net on it. A server started with
        ``--refine edges`` refines the pose on the image's edges and says whether the servo got
        the refined keypoints: ``raw["refined"]``, ``raw["refine_rms_px"]`` (PROTOCOL.md)."""
        img = np.ascontiguousarray(image)
        h = self._frame_header(seq, stamp, dt)
        h["image"] = {"shape": list(img.shape), "dtype": str(img.dtype)}
        return self.request(h, img.tobytes())

    def _frame_header(self, seq, stamp, dt) -> dict:
        self._seq = self._seq + 1 if seq is None else seq
        h = {"type": "frame", "seq": self._seq, "stamp": time.time() if stamp is None else stamp}
        if dt is not None:
            h["dt"] = dt
        return h

    def close(self) -> None:
        self._sock.close(0)
        self._ctx.term()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _keypoint_fields(keypoints, covariances, mask) -> dict:
    """``keypoints`` (and ``covariances``) header fields, ``null`` where ``mask`` is False."""
    kp = np.asarray(keypoints, np.float64)
    present = np.ones(len(kp), bool) if mask is None else np.asarray(mask, bool)
    h = {"keypoints": [p.tolist() if m else None for p, m in zip(kp, present, strict=True)]}
    if covariances is not None:
        cov = np.asarray(covariances, np.float64)
        h["covariances"] = [c.tolist() if m else None for c, m in zip(cov, present, strict=True)]
    return h


def _jsonable(d: dict) -> dict:
    """Arrays, tuples and NumPy scalars (``np.float32(0.5)``) as JSON lists and numbers."""
    return {
        k: (np.asarray(v).tolist() if isinstance(v, (np.ndarray, np.generic, tuple)) else v)
        for k, v in d.items()
    }
