"""The compiled servo: for one part, method, ``gate``, ``init_robust`` and ``covariance``, the
jitted programs a server runs (:class:`Compiled`), float32, fixed N.

- ``init``: the controller's start from a frame (PnP, or a reset's guess ``T_co``) and whether
  it is accepted (enough inliers, a small enough RMS error, a plausible depth);
- ``step``: one :mod:`jaxvs.servo` controller step and the limits
  (:func:`jaxvs.bridge.limit_velocity`); what the host reads of it (the command, its covariance,
  the pose, ...) is one flat vector laid out by :data:`STEP_REPLY` (:mod:`jaxvs.flat`): a single
  device-to-host transfer per frame;
- ``teach``: the desired pose from F frames (:attr:`jaxvs.servo.Controller.teach`), read through
  :data:`TEACH_REPLY`;
- ``prior``: the controller's prediction for the next frame (the edge refinement's first start).

The intrinsics, gains, noise, limits and ``dt`` are traced arguments (:func:`params`): a new
configuration of those does not recompile. The controller state stays a pytree between frames
(the host resets its motion prior, :meth:`Compiled.zero_prior`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import numpy as np

from jaxvs import flat, xla_options
from jaxvs.interfaces.bridge.config import DTYPE, ServoConfig, model_keypoints, part
from jaxvs.interfaces.bridge.limits import limit_velocity

__all__ = ["StepReply", "TeachReply", "STEP_REPLY", "TEACH_REPLY", "params", "Compiled", "compiled"]


class StepReply(NamedTuple):
    """What the host reads of one step (:data:`STEP_REPLY` packs it)."""

    v: Any  # (6,) the command, after the limits
    Sigma_v: Any  # (6, 6) the velocity covariance
    pose: Any  # (4, 4) the estimate T_co
    entropy: Any  # () the velocity's differential entropy, nats
    scale: Any  # () the slow-down factor applied (1: none)
    n_used: Any  # () int32, the keypoints that entered the estimate
    ok: Any  # () bool, the controller's own flag
    finite: Any  # () bool, every output finite (else the command is zero)


class TeachReply(NamedTuple):
    """What the host reads of a teach (:data:`TEACH_REPLY` packs it)."""

    T_cdo: Any  # (4, 4) the taught desired pose
    ok: Any  # () bool, a pose in front of the camera with a finite error
    median_px: Any  # () the median reprojection error over the frames' keypoints, px
    n_keypoints: Any  # () int32, the keypoints of all the frames


def _spec(shape=(), dtype=DTYPE):
    """A leaf of a layout: its shape and dtype."""
    return jax.ShapeDtypeStruct(shape, dtype)


STEP_REPLY = flat.FlatLayout.of(
    StepReply(_spec((6,)), _spec((6, 6)), _spec((4, 4)), _spec(), _spec(),
              _spec(dtype=np.int32), _spec(dtype=np.bool_), _spec(dtype=np.bool_))
)  # fmt: skip
"""The layout of a step's reply: one float32 vector (63,)."""
TEACH_REPLY = flat.FlatLayout.of(
    TeachReply(_spec((4, 4)), _spec(dtype=np.bool_), _spec(), _spec(dtype=np.int32))
)
"""The layout of a teach's reply: one float32 vector (19,)."""


def _pack(layout: flat.FlatLayout, leaves) -> jax.Array:
    """``leaves`` (in the layout's order), each as its leaf's dtype, packed (traced)."""
    leaves = [jax.numpy.asarray(x).astype(d) for x, d in zip(leaves, layout.dtypes, strict=True)]
    return layout.pack(jax.tree.unflatten(layout.treedef, leaves))


def params(cfg: ServoConfig) -> dict:
    """The traced parameters of a configuration, float32 (``min_keypoints`` int32)."""
    f = lambda x: np.asarray(x, DTYPE)  # noqa: E731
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


def _controller(method: str, X_o, gate, init_robust: str):
    """``controller(p, dt)``: the method's :class:`jaxvs.servo.Controller` for parameters ``p``."""
    from jaxvs.episodes import servo

    def controller(p, dt):
        kw = dict(gain=p["gain"])
        if method in ("ekf", "pbvs"):
            kw["slowdown"] = servo.Slowdown(p["threshold"], p["slow_factor"])
        if method == "ekf":
            kw.update(sigma_v=p["sigma_v"], sigma_w=p["sigma_w"])
            # The server starts the filter itself (``init`` while it has no pose).
            kw.update(gate=gate, init_robust=init_robust, init_retry=False)
        return servo.make_controller(method, X_o, p["K"], dt, **kw)

    return controller


def _measurement(covariance: str):
    """``measurement(z, Q, mask, refined)``: a frame's :class:`jaxvs.detector.Measurement`."""
    import jax.numpy as jnp

    from jaxvs.sensing import detector

    def measurement(z, Q, mask, refined):
        """The frame's keypoints; ``"isotropic"`` replaces the network's covariances (or a
        client's), but not the edge refinement's (``refined``, :mod:`jaxvs.bridge.detection`),
        whose covariances are the refined pose's and are kept, as the rendered loop does."""
        meas = detector.Measurement.create(z, Q, mask=mask)
        if covariance != "isotropic":
            return meas
        iso = detector.isotropic(meas)
        return jax.tree.map(lambda a, b: jnp.where(refined, a, b), meas, iso)

    return measurement


def _init_program(method, init_robust, X_o, controller, measurement, P_guess, traces):
    """``init(T_cdo, z, Q, mask, p, dt, guess, use_guess, refined)`` -> ``(state, accepted,
    n_fit, rmse, depth)``: the start from a frame's PnP, or from ``guess`` where ``use_guess``."""
    import jax.numpy as jnp

    from jaxvs.estimation import ekf, pnp

    def init(T_cdo, z, Q, mask, p, dt, guess, use_guess, refined):
        traces["init"] += 1  # runs only while tracing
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

    return init


def _step_program(controller, measurement, traces):
    """``step(state, z, Q, mask, p, dt, v_last, refined)`` -> ``(state, reply (63,))``: one
    controller step, the limits from the last command ``v_last``, the reply packed
    (:data:`STEP_REPLY`)."""
    import jax.numpy as jnp

    def step(cs, z, Q, mask, p, dt, v_last, refined):
        traces["step"] += 1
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
        reply = (v_cmd, ex.Sigma_v, ex.T_co_est, ex.entropy, ex.scale, ex.n_used, ex.ok, finite)
        return cs, _pack(STEP_REPLY, reply)

    return step


def _teach_program(covariance, X_o, controller, traces):
    """``teach(z, Q, mask, p, dt, refined)`` -> the reply (19,) (:data:`TEACH_REPLY`)."""
    import jax.numpy as jnp

    from jaxvs.sensing import camera, detector

    def teach(z, Q, mask, p, dt, refined):
        """The taught ``T_cdo`` from F frames (F, N, 2) and its reprojection error: the
        median over the frames' keypoints (a few outliers do not refuse a good pose)."""
        traces["teach"] += 1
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
        return _pack(TEACH_REPLY, (T, ok, med, n_fit))

    return teach


def _prior_program(controller):
    """``prior(state, p, dt)`` -> ``(T_co (4, 4), P (6, 6), ok)``."""
    import jax.numpy as jnp

    from jaxvs.sensing import detector

    def prior(cs, p, dt):
        """The controller's prediction for the frame ``dt`` after its last one
        (:attr:`jaxvs.servo.Controller.prior`): ``T_co`` (4, 4), ``P`` (6, 6), ``ok``."""
        ctrl = controller(p, dt)
        if ctrl.prior is None:
            none = detector.Prior.none(jnp.float32)
            return none.T_co, none.P, none.ok
        pr = ctrl.prior(cs)
        return pr.T_co, pr.P, pr.ok

    return prior


class Compiled:
    """Jitted ``init``, ``step``, ``teach`` and ``prior`` for one part and method (fixed N),
    float32 (module docstring); ``traces`` counts each program's compilations."""

    def __init__(
        self, object_name: str, method: str, mesh, gate, init_robust: str, covariance: str
    ):
        import jax.numpy as jnp

        self.object, self.method = object_name, method
        X_o = jnp.asarray(model_keypoints(object_name, mesh))
        self.X_o = X_o
        self.n = int(X_o.shape[0])
        self.traces = {"init": 0, "step": 0, "teach": 0}
        P_guess = jnp.diag(jnp.square(jnp.asarray(_GUESS_SIGMA, jnp.float32)))
        controller = _controller(method, X_o, gate, init_robust)
        measurement = _measurement(covariance)
        init = _init_program(method, init_robust, X_o, controller, measurement, P_guess,
                             self.traces)  # fmt: skip
        step = _step_program(controller, measurement, self.traces)
        teach = _teach_program(covariance, X_o, controller, self.traces)
        prior = _prior_program(controller)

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
        """A step's reply (63,) on the host: ``v`` (6,), ``Sigma_v`` (6, 6), ``pose`` (4, 4)
        as float32 views of one host copy, the scalars as Python numbers (:class:`StepReply`)."""
        r = STEP_REPLY.view(out)
        return dict(
            v=r.v,
            Sigma_v=r.Sigma_v,
            pose=r.pose,
            entropy=float(r.entropy),
            scale=float(r.scale),
            n_used=int(r.n_used),
            ok=bool(r.ok),
            finite=bool(r.finite),
        )

    def zero_prior(self, cs):
        """The state with the motion prior set to rest (the robot was told zero velocity)."""
        if hasattr(cs, "v_prev"):
            return dataclasses.replace(cs, v_prev=self._zero6)
        return cs

    def init(self, T_cdo, z, Q, mask, params, dt, guess=None, refined=False):
        """``(state, accepted, n_fit, rmse, depth)`` of a start from keypoints ``z`` (N, 2),
        ``Q`` (N, 2, 2), ``mask`` (N,), or from ``guess`` ``T_co`` (4, 4) when given."""
        use = guess is not None
        g = np.asarray(guess if use else np.eye(4), DTYPE)
        return self._init(
            np.asarray(T_cdo, DTYPE),
            np.asarray(z, DTYPE),
            np.asarray(Q, DTYPE),
            np.asarray(mask, bool),
            params,
            np.asarray(dt, DTYPE),
            g,
            np.asarray(use),
            np.asarray(refined, bool),
        )

    def step(self, cs, z, Q, mask, params, dt, v_last, refined=False):
        """``(state, reply (63,))`` of one frame (:meth:`unpack` reads the reply)."""
        return self._step(
            cs,
            np.asarray(z, DTYPE),
            np.asarray(Q, DTYPE),
            np.asarray(mask, bool),
            params,
            np.asarray(dt, DTYPE),
            np.asarray(v_last, DTYPE),
            np.asarray(refined, bool),
        )

    def prior(self, cs, params, dt):
        """The controller's prediction for this frame, ``dt`` after the last:
        ``(T_co (4, 4), P (6, 6), ok)`` as NumPy (``ok`` False: no prediction)."""
        T, P, ok = self._prior(cs, params, np.asarray(dt, DTYPE))
        return np.asarray(T), np.asarray(P), bool(ok)

    def teach(self, z, Q, mask, params, dt, refined=None) -> dict:
        """The taught pose from F frames: ``z`` (F, N, 2), ``Q`` (F, N, 2, 2), ``mask`` (F, N);
        ``refined`` (F,) the edge-refined frames (their covariances are kept)."""
        F = np.shape(z)[0]
        r = TEACH_REPLY.view(
            self._teach(
                np.asarray(z, DTYPE),
                np.asarray(Q, DTYPE),
                np.asarray(mask, bool),
                params,
                np.asarray(dt, DTYPE),
                np.zeros(F, bool) if refined is None else np.asarray(refined, bool).reshape(F),
            )
        )
        return dict(T_cdo=r.T_cdo, ok=bool(r.ok), median_px=float(r.median_px),
                    n_keypoints=int(r.n_keypoints))  # fmt: skip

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


# Compiled programs are pure functions of (object, mesh, method, gate, init_robust, covariance):
# servers in one process share them.
_COMPILED: dict[tuple, Compiled] = {}


def key(cfg: ServoConfig) -> tuple:
    """What the programs of ``cfg`` are compiled for: ``(object, part, method, gate,
    init_robust, covariance)``."""
    return (cfg.object, part(cfg.mesh), cfg.method, cfg.gate, cfg.init_robust, cfg.covariance)


def compiled(cfg: ServoConfig) -> Compiled:
    """The programs of ``cfg`` (:func:`key`), compiled on first use (``init`` and ``step``,
    :meth:`Compiled.warm_up`) and shared by the servers of a process."""
    k = key(cfg)
    if k not in _COMPILED:
        c = Compiled(cfg.object, cfg.method, cfg.mesh, cfg.gate, cfg.init_robust, cfg.covariance)
        c.warm_up(cfg, c.put(params(cfg)))
        _COMPILED[k] = c
    return _COMPILED[k]
