"""The protocol's messages (PROTOCOL.md): a request's header (strict UTF-8 JSON), a
``configure`` request's fields, and the replies (every reply has the same keys; strict JSON out).

A frame's or a teach request's data is :mod:`jaxvs.bridge.frames`'; the checks of single fields
:mod:`jaxvs.bridge.fields`'. Each error is a :class:`ProtocolError` naming the field.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Callable
from typing import Any

import numpy as np

from jaxvs.interfaces.bridge import fields
from jaxvs.interfaces.bridge.config import METHODS, REQUEST_TYPES, ServoConfig, model_keypoints
from jaxvs.interfaces.bridge.fields import ProtocolError

__all__ = ["ProtocolError", "parse_header", "parse_configure", "reply", "encode_reply"]

log = logging.getLogger("jaxvs.bridge")


def _no_constants(name: str):
    """``json.loads``' ``parse_constant``: NaN, Infinity and -Infinity are refused."""
    raise ValueError(f"{name} is not valid JSON")


def _unique_keys(pairs):
    """``json.loads``' ``object_pairs_hook``: a key given twice is refused."""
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
        raise ProtocolError("header", f"must be a JSON object, got {fields.kind(h)}")
    if "type" not in h:
        raise ProtocolError("type", f"missing; one of {list(REQUEST_TYPES)}")
    if h["type"] not in REQUEST_TYPES:
        raise ProtocolError("type", f"must be one of {list(REQUEST_TYPES)}, got {h['type']!r}")
    return h


_CONFIG_PARSERS: dict[str, Callable[[Any, str], Any]] = {
    "object": lambda x, f: fields.choice(x, f, _object_names()),
    "method": lambda x, f: fields.choice(x, f, METHODS),
    "gate": lambda x, f: fields.optional(x, fields.probability, f),
    "init_robust": lambda x, f: fields.choice(x, f, _robust_kernels()),
    "covariance": lambda x, f: fields.choice(x, f, _covariances()),
    "K": fields.intrinsics,
    "width": lambda x, f: fields.integer(x, f, lo=1, hi=16384),
    "height": lambda x, f: fields.integer(x, f, lo=1, hi=16384),
    "T_cdo": lambda x, f: fields.desired_pose(x, f),
    "gain": lambda x, f: fields.number(x, f, lo=0, hi=100, lo_open=True),
    "dt": lambda x, f: fields.number(x, f, lo=0, hi=1.0, lo_open=True),
    "sigma_v": lambda x, f: fields.number(x, f, lo=0, hi=10, lo_open=True),
    "sigma_w": lambda x, f: fields.number(x, f, lo=0, hi=10, lo_open=True),
    # sigma_px^2 I must lie where explicit covariances must ([1e-6, 1e8] px^2): a smaller one
    # is zero in float32, and every keypoint would be dropped as having no covariance.
    "sigma_px": lambda x, f: fields.number(x, f, lo=1e-3, hi=1000),
    "entropy_threshold": lambda x, f: fields.optional(x, fields.number, f),
    "slow_factor": lambda x, f: fields.number(x, f, lo=0, hi=1),
    "entropy_lost": lambda x, f: fields.optional(x, fields.number, f),
    "min_keypoints": lambda x, f: fields.integer(x, f, lo=3, hi=1000),
    "lost_frames": lambda x, f: fields.integer(x, f, lo=1, hi=100000),
    "max_reinit_rmse_px": lambda x, f: fields.number(x, f, lo=0, lo_open=True),
    "max_depth": lambda x, f: fields.number(x, f, lo=0, hi=1000, lo_open=True),
    "max_age": lambda x, f: fields.optional(x, fields.number, f, lo=0, lo_open=True),
    "max_gap": lambda x, f: fields.integer(x, f, lo=0, hi=1000000),
    "v_max": fields.vector6_positive,
    "a_max": fields.vector6_positive,
    "teach_frames": lambda x, f: fields.integer(x, f, lo=1, hi=300),
}


def _covariances():
    """The ``covariance`` choices (:data:`jaxvs.detector.COVARIANCES`)."""
    from jaxvs.sensing.detector import COVARIANCES

    return COVARIANCES


def _robust_kernels():
    """The ``init_robust`` choices (:data:`jaxvs.pnp.ROBUST_KERNELS`)."""
    from jaxvs.estimation import pnp

    return pnp.ROBUST_KERNELS


def _object_names():
    """The built-in parts (:func:`jaxvs.objects.names`)."""
    from jaxvs.sensing import objects

    return objects.names()


def parse_configure(h: dict, current: ServoConfig) -> ServoConfig:
    """The new configuration: ``current`` with the fields of a configure header replaced.

    Raises:
      ProtocolError: a field unknown or out of its range (naming it), a principal point outside
        the image (``K``), more ``min_keypoints`` than the part has.
    """
    fields.check_fields(h, "configure", (), tuple(_CONFIG_PARSERS))
    user = (current.object,) if current.mesh is not None else ()
    parsers = {
        **_CONFIG_PARSERS,
        "object": lambda x, f: fields.choice(x, f, user + _object_names()),
    }
    changes = {k: parsers[k](v, k) for k, v in h.items() if k != "type"}
    if changes.get("object", current.object) != current.object:
        changes["mesh"] = None  # a built-in part
    cfg = dataclasses.replace(current, **changes)
    K = np.asarray(cfg.K)
    if not (0 <= K[0, 2] < cfg.width and 0 <= K[1, 2] < cfg.height):
        raise ProtocolError("K", "principal point (cx, cy) must lie inside the image")
    if cfg.min_keypoints > len(model_keypoints(cfg.object, cfg.mesh)):
        raise ProtocolError("min_keypoints", "exceeds the object's number of keypoints")
    return cfg


def encode_reply(message: dict) -> bytes:
    """A reply (:func:`reply`) as strict JSON (no NaN or Infinity literals, which PROTOCOL.md
    forbids and strict parsers refuse); a reply that would need one becomes an error reply
    saying so."""
    try:
        return json.dumps(message, allow_nan=False).encode()
    except ValueError:
        log.error("reply with a non-finite number replaced by an error: %r", message)
        bad = reply(
            message.get("type", "error"),
            "error",
            seq=message.get("seq"),
            error="internal: the reply held a non-finite number",
        )
        return json.dumps(bad, allow_nan=False).encode()


def _as_list(x):
    """An array as nested JSON lists of float64 numbers (None stays None)."""
    return None if x is None else np.asarray(x, np.float64).tolist()


def reply(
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


def no_payload(payloads):
    """A request that takes no payload frame has none."""
    if payloads:
        raise ProtocolError("payload", f"this request takes no payload, got {len(payloads)}")
