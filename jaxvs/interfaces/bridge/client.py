"""The Python client of the bridge (:class:`Client`, a ZeroMQ ``REQ`` socket) and its
:class:`Reply`: what a robot controller written in Python runs (PROTOCOL.md, "In Python")."""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np

from jaxvs.interfaces.bridge import keys
from jaxvs.interfaces.bridge.config import DEFAULT_BIND

__all__ = ["Reply", "Client"]

_ZERO6 = (0.0,) * 6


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
        """``status == "ok"``: the only reply whose velocity may be applied."""
        return self.status == "ok"

    @staticmethod
    def from_json(d: dict) -> Reply:
        """The reply of a decoded JSON reply ``d``."""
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
            keys.connect_curve(self._sock, server_key, client_secret)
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
        """Liveness; ``raw`` holds the configuration, the model keypoints, what is compiled."""
        return self.request({"type": "ping"})

    def configure(self, **fields) -> Reply:
        """Set these :class:`jaxvs.bridge.ServoConfig` fields (arrays and NumPy numbers as JSON);
        waits ``configure_timeout`` (it may compile)."""
        return self.request(
            {"type": "configure", **_jsonable(fields)}, timeout=self.configure_timeout
        )

    def reset(self, T_co=None) -> Reply:
        """Forget the pose (start from the guess ``T_co`` (4, 4) if given); ``seq`` restarts."""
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
        """Close the socket and its context."""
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
