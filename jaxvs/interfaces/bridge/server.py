"""The servo server on a ZeroMQ ``ROUTER`` socket (:class:`Server`): it reads each request,
answers it through the servo state machine (:mod:`jaxvs.bridge.servo`) and never raises on bad
input: a malformed request is an ``error`` reply naming the field, and the robot is stopped."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from jaxvs import _checks
from jaxvs.interfaces.bridge import detection, fields, keys
from jaxvs.interfaces.bridge.config import DEFAULT_BIND, PROTOCOL_VERSION, REFINES, ServoConfig
from jaxvs.interfaces.bridge.detection import ImageDetectorUnavailable
from jaxvs.interfaces.bridge.fields import ProtocolError
from jaxvs.interfaces.bridge.frames import parse_frame, parse_teach
from jaxvs.interfaces.bridge.keys import Curve
from jaxvs.interfaces.bridge.protocol import (
    encode_reply,
    no_payload,
    parse_configure,
    parse_header,
    reply,
)
from jaxvs.interfaces.bridge.servo import Servo

__all__ = ["Server"]

log = logging.getLogger("jaxvs.bridge")
_DEFAULT_CONFIG = ServoConfig()


class Server:
    """The servo server on a ZeroMQ ``ROUTER`` socket.

    Args:
      config: the initial :class:`ServoConfig` (the object and method are compiled now).
      bind: endpoint; anything but loopback or ``ipc://`` needs ``curve``.
      curve: :class:`Curve` keys (CURVE authentication and encryption), or None.
      image_detector: ``detect(image) -> (z, Q, mask)`` for image frames; None tries
        :func:`jaxvs.bridge.load_image_detector` (the :mod:`jaxvs.plugins` plugin's, with
        ``keypoint_weights``) and otherwise answers image frames with the reason.
      keypoint_weights: the weights file of that detector; None: the object's shipped weights.
        Named weights must load: otherwise the server raises :class:`ImageDetectorUnavailable`
        rather than start, and a ``configure`` of another object that they do not fit is an
        ``object`` error that changes nothing.
      max_header_bytes, max_message_bytes: larger requests are answered with an error; ten times
        ``max_message_bytes`` in one frame disconnects the peer (ZMQ_MAXMSGSIZE).
      clock: seconds, the clock that frame ``stamp`` values are compared with.
      refine: one of :data:`REFINES` (``jaxvs serve --refine``). ``"edges"``: every image frame's
        (and image teach frame's) network keypoints are refined on the image's edges
        (:class:`jaxvs.bridge.detection.EdgeRefiner`: :func:`jaxvs.edges.refine` from the
        controller's prediction for the frame and PnP on the keypoints), and the controller gets the refined pose's
        keypoints where the refinement is trusted, else the network's; the replies to those
        frames add ``refined`` and ``refine_rms_px``. The part's edge model is built here (and
        again for a ``configure`` of another object), on the host. It needs image frames (an
        image detector) and a ``K`` that is the intrinsics of the ``width`` x ``height`` images
        the client sends (principal point in the middle half of the image).
      refine_cfg: the refinement's :class:`jaxvs.edges.RefineConfig` (None: its defaults), e.g.
        one of :data:`jaxvs.edges.PATHS` (``jaxvs serve --refine-paths``):
        :data:`jaxvs.edges.SINGLE_PATH` (faster from a start a few pixels off, converges less
        often), :data:`jaxvs.edges.TRACKING` (faster from a tracking prior) or
        :data:`jaxvs.edges.WIDE` (a wider basin); BENCHMARKS.md, "Edge refinement", has their
        times.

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
        config: ServoConfig = _DEFAULT_CONFIG,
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
        _checks.choice(refine, "refine", REFINES)
        if refine_cfg is not None:
            from jaxvs.estimation import edges

            if not isinstance(refine_cfg, edges.RefineConfig):
                raise ValueError(
                    f"refine_cfg must be a jaxvs.edges.RefineConfig or None, got "
                    f"{type(refine_cfg).__name__}"
                )
        self.refine_cfg = refine_cfg
        if refine == "edges":
            detection.check_refine_camera(config)
        if curve is None and not keys.is_local_endpoint(bind):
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
                image_detector = detection.load_image_detector(
                    config.object, keypoint_weights, config.mesh
                )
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
            refiner = detection.edge_refiner(config, refine_cfg)
        self.servo = Servo(config, image_detector, clock, refiner)
        self.requests = 0
        self._socket = None
        self._auth = None
        self._ctx = None
        self._stop = threading.Event()
        self.endpoint: str | None = None
        self._frame_status: str | None = None

    def _log_reply(self, answer: dict) -> None:
        """An INFO line (``jaxvs serve --verbose`` shows them) for every request but a
        frame, and for a frame whose status differs from the previous frame's (the robot
        starting, stopping, getting lost and found again), with the reason."""
        type_, status, err = answer.get("type"), answer.get("status"), answer.get("error")
        if type_ == "frame":
            if status == self._frame_status:
                return
            self._frame_status = status
            type_ = f"frame seq {answer.get('seq')}"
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
        return reply(type_, "error", error=msg)

    def _on_ping(self, h, payloads):
        fields.check_fields(h, "ping", (), ())
        no_payload(payloads)
        s = self.servo
        return reply(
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
        no_payload(payloads)
        cfg = parse_configure(h, self.servo.cfg)
        if self.refine == "edges":
            detection.check_refine_camera(cfg)
        detector = self.servo.image_detector
        if not self._detector_injected and cfg.object != self.servo.cfg.object:
            try:
                detector = detection.load_image_detector(cfg.object, self._weights, cfg.mesh)
            except ImageDetectorUnavailable as err:
                if self._weights is not None:  # the server's named weights: refuse, change nothing
                    raise ProtocolError(
                        "object",
                        f"{err} (the server's keypoint weights {self._weights!r}); "
                        "configuration unchanged",
                    ) from None
                detector = str(err)
        if self.refine == "edges":  # another part, another edge model (none: no image frames)
            self.servo.refiner = (
                detection.edge_refiner(cfg, self.refine_cfg) if callable(detector) else None
            )
        self.servo.apply_config(cfg)
        self.servo.image_detector = detector
        return reply("configure", "ok", config=cfg.to_json())

    def _on_reset(self, h, payloads):
        fields.check_fields(h, "reset", (), ("T_co",))
        no_payload(payloads)
        guess = fields.optional(h.get("T_co"), fields.pose, "T_co")
        if guess is not None and guess[2, 3] <= 0:
            raise ProtocolError("T_co", "the object must be in front of the camera (t_z > 0)")
        self.servo.reset(guess)
        return reply("reset", "ok")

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
            self._auth = keys.serve_curve(self._ctx, sock, self.curve)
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
            answer = self.handle(parts)
            self._log_reply(answer)
            try:
                sock.send_multipart(envelope + [encode_reply(answer)], zmq.NOBLOCK)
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
        """Stop serving (and the thread of :meth:`serve_in_thread`); close the socket."""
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
