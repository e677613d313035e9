"""The servo state machine behind the socket (:class:`Servo`; no I/O: testable on its own).

It holds the configuration and its compiled programs (:mod:`jaxvs.bridge.programs`), the
controller state, the last command and the sequence of the frames seen, and answers each frame
with ``ok`` (a velocity, after the limits), ``stale`` or ``lost`` (zero velocity); a teach
request collects frames until ``teach_frames`` of them set the desired pose. Anything but an
``ok`` tells the robot to stop: the next command ramps up from zero.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from jaxvs.interfaces.bridge import detection, programs
from jaxvs.interfaces.bridge.config import DTYPE, ServoConfig
from jaxvs.interfaces.bridge.fields import ProtocolError
from jaxvs.interfaces.bridge.frames import Frame, TeachFrame
from jaxvs.interfaces.bridge.protocol import reply

__all__ = ["Servo"]


class Servo:
    """The servo state machine (module docstring).

    Args:
      cfg: the configuration (its programs are compiled now, if not already in this process).
      image_detector: ``detect(image) -> (z, Q, mask)``, or the reason image frames are
        unavailable (a str).
      clock: seconds, the clock that frame ``stamp`` values are compared with.
      refiner: the image frames' edge refinement (:class:`jaxvs.bridge.detection.EdgeRefiner`),
        or None (the network's keypoints).
    """

    def __init__(
        self,
        cfg: ServoConfig,
        image_detector,
        clock: Callable[[], float],
        refiner: detection.EdgeRefiner | None = None,
    ):
        self.clock = clock
        self.image_detector = image_detector
        self.refiner = refiner  # image frames' edge refinement (None: the network's keypoints)
        self.compiled: dict[tuple, programs.Compiled] = {}
        self.apply_config(cfg)

    # -- configuration -------------------------------------------------------------------
    def apply_config(self, cfg: ServoConfig) -> None:
        """Use ``cfg`` from now on (compiling what it needs first); the servo resets."""
        key = programs.key(cfg)
        self.compiled[key] = programs.compiled(cfg)
        params = self.compiled[key].put(programs.params(cfg))
        self.compiled[key].warm_up_teach(cfg, params)
        if self.refiner is not None:  # an image frame must not wait for XLA either
            self.compiled[key].warm_up_prior(cfg, params)
            self.refiner.warm_up(cfg)
        self.cfg, self.params, self.c = cfg, params, self.compiled[key]
        self.teach_buffer: list[tuple] = []  # (z, Q, mask, refined) of a teach in progress
        self.reset(None)

    def reset(self, guess) -> None:
        """Forget the pose, the sequence and the last command; start from ``guess`` ``T_co``
        (4, 4) or, None, from the next frame's PnP."""
        self.cs = None  # no pose: the next frame (re-)initialises
        self.guess = guess
        self.last_seq: int | None = None
        self.last_stamp: float | None = None
        self.v_last = np.zeros(6, DTYPE)
        self.bad_frames = 0
        self.lost_reason = "no pose yet: waiting for the first frame"

    def robot_told_to_stop(self) -> None:
        """The robot was told zero velocity: so is the controller's motion prior."""
        self.v_last = np.zeros(6, DTYPE)
        if self.cs is not None:
            self.cs = self.c.zero_prior(self.cs)

    # -- frames --------------------------------------------------------------------------
    def frame(self, f: Frame) -> dict:
        """The reply to one frame: ``ok`` with the command, or ``stale``/``lost`` with zero.

        Raises:
          ProtocolError: a ``stamp`` far in the future, an image the detector refuses (the
            sequence stays where it was).
        """
        cfg = self.cfg
        stale = self._stale(f, self.clock())
        if stale is not None:
            return stale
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

        started_from = None
        if self.cs is None:
            accepted, started_from = self._start(z, Q, mask, dt, refined)
            if not accepted:
                return self._stop("lost", f.seq, self.lost_reason, **diag)

        step_mask = mask if started_from is None else np.zeros_like(mask)
        cs, out = self.c.step(self.cs, z, Q, step_mask, self.params, dt, self.v_last, refined)
        out = self.c.unpack(out)
        if started_from is not None:
            out["n_used"] = started_from
        reason = self._lost(out)
        if reason is not None:
            self.cs = None
            self.lost_reason = f"lost: {reason}; reset or send keypoints for PnP re-initialisation"
            return self._stop("lost", f.seq, self.lost_reason, **diag)
        self.cs = cs
        self.v_last = out["v"].astype(DTYPE)
        return reply(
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

    def _stale(self, f: Frame, now: float) -> dict | None:
        """The ``stale`` reply to a frame out of order or too old (None: neither)."""
        cfg = self.cfg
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
        return None

    def _start(self, z, Q, mask, dt, refined) -> tuple[bool, int | None]:
        """(Re-)initialise from this frame (PnP, or a reset's guess): ``(accepted,
        started_from)``, ``started_from`` the PnP's keypoint count where the EKF started from
        this frame's keypoints (its update must not count them a second time: the step
        predicts only, and the reply's ``n_used`` is the PnP's), else None. Not accepted: the
        reason is in :attr:`lost_reason`."""
        cfg = self.cfg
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
            return False, None
        started_from = int(n_valid) if self.guess is None and cfg.method == "ekf" else None
        self.cs, self.guess, self.bad_frames = cs, None, 0
        self.v_last = np.zeros(6, DTYPE)
        return True, started_from

    def _lost(self, out: dict) -> str | None:
        """Why the servo is lost after a step with reply ``out`` (None: it is not); counts the
        bad frames in a row."""
        cfg = self.cfg
        # A bad frame: too few usable keypoints, or (PBVS, IBVS) no pose from this frame's PnP,
        # whose zero velocity and previous pose are no servo (the EKF predicts through it).
        bad = out["n_used"] < cfg.min_keypoints or (cfg.method != "ekf" and not out["ok"])
        self.bad_frames = self.bad_frames + 1 if bad else 0
        if not out["finite"]:
            return "the estimate became non-finite or its velocity covariance degenerate"
        if cfg.entropy_lost is not None and out["entropy"] > cfg.entropy_lost:
            return (
                f"velocity entropy {float(out['entropy']):.2f} nats above entropy_lost "
                f"{cfg.entropy_lost}"
            )
        if self.bad_frames >= cfg.lost_frames:
            return (
                f"{self.bad_frames} consecutive frames with fewer than {cfg.min_keypoints} "
                "usable keypoints"
            )
        return None

    # -- teach-by-showing ------------------------------------------------------------------
    def teach(self, f: TeachFrame) -> dict:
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
            return reply("teach", "collecting", **counts)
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
            return reply(
                "teach",
                "lost",
                error=f"teach-by-showing failed ({why}, from {F} frames); T_cdo unchanged",
                median_px=None if not math.isfinite(med) else med,
                **counts,
            )
        T = out["T_cdo"].astype(np.float64)
        T[3] = (0.0, 0.0, 0.0, 1.0)
        self.apply_config(dataclasses.replace(cfg, T_cdo=tuple(map(tuple, T.tolist()))))
        return reply("teach", "ok", T_cdo=T.tolist(), median_px=med, **counts)

    def _advance(self, f: Frame) -> None:
        self.last_seq, self.last_stamp = f.seq, f.stamp

    def _stop(self, status: str, seq, message: str, **extra) -> dict:
        self.robot_told_to_stop()
        return reply("frame", status, seq=seq, error=message, **extra)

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
        """The network's keypoints refined on the image's edges (:attr:`refiner`):
        ``(z, Q, mask, refined, reply fields)``."""
        z, Q, mask, ok, rms, _ = self.refiner(image, z, Q, mask, self.cfg.K, prior)
        fields = {"refined": ok, "refine_rms_px": rms if math.isfinite(rms) else None}
        return z, Q, mask, ok, fields

    def _detect(self, image):
        """The image detector's keypoints (:func:`jaxvs.bridge.detection.detect`)."""
        return detection.detect(self.image_detector, image, self.c.n)
