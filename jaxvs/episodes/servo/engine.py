"""The closed-loop episode engine: :func:`episode` (a ``lax.scan`` over frames of measurement ->
controller step -> world step, with a real servo's stop logic), :func:`run` (vmapped over
trials) and :func:`score` (per-trial metrics)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs._checks import finite_positive, int_at_least, real_number
from jaxvs.episodes import scores
from jaxvs.episodes.servo.controller import Controller, Extras, tree_where
from jaxvs.episodes.worlds import World
from jaxvs.lie import se3, so3
from jaxvs.sensing.detector import Detector, Measurement, Prior, stateless

__all__ = ["DESIRED", "EpisodeConfig", "Episode", "episode", "run", "score"]

DESIRED = ("given", "taught")
"""The targets an episode servoes to (:attr:`EpisodeConfig.desired`)."""


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Episode length and stop logic.

    Attributes:
      steps: step cap (frames).
      dt: frame period, s (30 Hz, the paper's RealSense).
      v_tol_lin, v_tol_ang: convergence tolerances on ``|v_p|`` (m/s) and ``|w|`` (rad/s) of
        the twist averaged over the last ``window`` frames.
      window: frames (1/3 s at 30 Hz) over which the twist is averaged; convergence also needs
        ``window`` consecutive frames with a data-driven velocity (no dropped frames counted as
        "stopped"). Averaging is what a robot's own velocity estimate does: zero-mean jitter from
        per-frame noise is not motion, a drift is.
      desired: ``"given"`` (the paper's protocol): the controller servos to the trial's
        ``T_cdo``. ``"taught"``: teach-by-showing; the detector first takes ``teach_frames``
        images at the desired pose, and the controller servos to what its own perception makes
        of them (:attr:`jaxvs.servo.Controller.teach`). Success is judged against the trial's
        ``T_cdo`` either way. A failed teach (no frame gave a pose) aborts the episode: the
        robot does not move, ``Episode.teach_ok`` is False and the trial is not converged.
      teach_frames: images at the desired pose for ``desired="taught"`` (a robot held still
        there for a third of a second at 30 Hz by default).

    Raises:
      ValueError: ``steps``, ``window`` or ``teach_frames`` not an int >= 1, ``dt`` not a
        finite number > 0, a tolerance not a number > 0, an unknown ``desired``.
    """

    steps: int = 300
    dt: float = 1.0 / 30.0
    v_tol_lin: float = scores.V_TOL_LIN
    v_tol_ang: float = scores.V_TOL_ANG
    window: int = 10
    desired: str = "given"
    teach_frames: int = 10

    def __post_init__(self):
        for name in ("steps", "window"):
            int_at_least(getattr(self, name), name, 1)
        finite_positive(self.dt, "dt")
        for name in ("v_tol_lin", "v_tol_ang"):
            if not real_number(getattr(self, name), name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.desired not in DESIRED:
            raise ValueError(f"desired must be one of {DESIRED}, got {self.desired!r}")
        int_at_least(self.teach_frames, "teach_frames", 1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Episode:
    """A recorded episode. Per step (leading axis T): ``T_co`` (T, 4, 4) true pose when the frame
    was taken, ``v`` (T, 6) commanded twist, ``Sigma_v`` (T, 6, 6), ``entropy`` (T,), ``scale``
    (T,), ``est_te`` (T,) m and ``est_re`` (T,) rad errors of the controller's pose estimate,
    ``n_used`` (T,), ``ok`` (T,), ``active`` (T,) False once converged (frozen). Final:
    ``T_co_final`` (4, 4), ``v_final`` (6,) the twist averaged over the last window,
    ``converged`` and ``steps_run`` (frames before convergence or the cap). ``T_cdo`` (4, 4):
    the desired pose the controller servoed to (the trial's, or the taught one); ``teach_ok``
    () bool: False when teach-by-showing found no pose, and the episode was aborted (``T_cdo``
    is then the trial's, never used); always True for ``"given"``."""

    T_co: jax.Array
    v: jax.Array
    Sigma_v: jax.Array
    entropy: jax.Array
    scale: jax.Array
    est_te: jax.Array
    est_re: jax.Array
    n_used: jax.Array
    ok: jax.Array
    active: jax.Array
    T_co_final: jax.Array
    v_final: jax.Array
    converged: jax.Array
    steps_run: jax.Array
    T_cdo: jax.Array
    teach_ok: jax.Array


def _taught(k0, k_det, trial, det: Detector, controller: Controller, cfg: EpisodeConfig):
    """``(T_cdo (4, 4), teach_ok)`` of teach-by-showing: the controller's own estimate from
    ``cfg.teach_frames`` images at the trial's desired pose (the trial's ``T_cdo`` where it
    found none). The detector state of those images is dropped."""
    if controller.teach is None:
        raise ValueError('EpisodeConfig(desired="taught") needs a controller with teach')

    def look(ds, k):
        return det.measure(ds, k, trial.T_cdo)

    k_teach = jax.random.split(jax.random.fold_in(k0, 1), cfg.teach_frames)
    _, meas_d = jax.lax.scan(look, det.init(k_det, trial), k_teach)
    T_taught, teach_ok = controller.teach(meas_d)
    teach_ok = jnp.asarray(teach_ok, bool)
    T_cdo = jnp.where(teach_ok, T_taught.astype(trial.T_cdo.dtype), trial.T_cdo)
    return T_cdo, teach_ok


def _predicted(controller: Controller, dtype, cs) -> Prior:
    """The controller's prediction for the next frame, in the episode's dtype."""
    if controller.prior is None:
        return Prior.none(dtype)
    p = controller.prior(cs)
    return Prior(T_co=p.T_co.astype(dtype), P=p.P.astype(dtype), ok=jnp.asarray(p.ok, bool))


def _measure(det: Detector, ds, k, T_true, prior, done):
    """``(state, Measurement)`` of this step's frame: a guided detector is told the prediction
    and, like an active one, that a stopped episode's frame is discarded."""
    if det.measure_guided is not None:
        return det.measure_guided(ds, k, T_true, prior, ~done)
    if det.measure_active is None:
        return det.measure(ds, k, T_true)
    return det.measure_active(ds, k, T_true, ~done)


def _stop(cfg: EpisodeConfig, buf, v, ok, count, done):
    """The stop test: ``(buf_n, count_n, stop)``, the last ``window`` twists (window, 6) with
    ``v`` (6,), the data-driven frames in a row, and whether the episode stops here (stopped
    before, or ``window`` data-driven frames with the averaged twist under tolerance)."""
    buf_n = jnp.concatenate([buf[1:], v[None]], 0)
    v_mean = buf_n.mean(0)
    small = (jnp.linalg.norm(v_mean[:3]) < cfg.v_tol_lin) & (
        jnp.linalg.norm(v_mean[3:]) < cfg.v_tol_ang
    )
    count_n = jnp.where(ok, count + 1, 0)
    stop = done | ((count_n >= cfg.window) & small)
    return buf_n, count_n, stop


def _record(T_true, v, ex: Extras, done, zero6) -> dict:
    """One step's row of the :class:`Episode`."""
    C_est, t_est = se3.to_rt(ex.T_co_est)
    C_true, t_true = se3.to_rt(T_true)
    return dict(
        T_co=T_true,
        v=jnp.where(done, zero6, v),
        Sigma_v=ex.Sigma_v,
        entropy=ex.entropy,
        scale=ex.scale,
        est_te=jnp.linalg.norm(t_est - t_true),
        est_re=jnp.linalg.norm(so3.log(C_est @ C_true.T)),
        n_used=ex.n_used,
        ok=ex.ok,
        active=~done,
    )


@xb.full_precision
def episode(
    key,
    trial,
    world: World,
    detect: Detector | Callable[[jax.Array, jax.Array], Measurement],
    controller: Controller,
    cfg: EpisodeConfig = EpisodeConfig(),
) -> Episode:
    """One closed-loop episode (a ``lax.scan`` over ``cfg.steps`` frames).

    Args:
      key: PRNG key (the measurement noise of every frame derives from it).
      trial: a :class:`jaxvs.trials.Trial` (initial ``T_co``, desired ``T_cdo``).
      world: a :class:`jaxvs.worlds.World`.
      detect: a :class:`jaxvs.detector.Detector` (``init(key, trial)`` sees the whole trial or
        scenario), or a stateless ``detect(key, T_co) -> Measurement`` of the true pose.
        Each step's frame goes to its ``measure_guided`` if it has one, told the controller's
        prediction for that frame (:attr:`jaxvs.servo.Controller.prior` of the previous step's
        state, :meth:`jaxvs.detector.Prior.none` at the first step and for a controller without
        one), else to ``measure_active``, else to ``measure``
        (:class:`jaxvs.detector.Detector`).
      controller: a :class:`jaxvs.servo.Controller`.
      cfg: :class:`EpisodeConfig`.
    """
    det = detect if isinstance(detect, Detector) else stateless(detect)
    k0, k_run, k_det = jax.random.split(key, 3)
    w0 = world.reset(trial)
    T_cdo, teach_ok = trial.T_cdo, jnp.array(True)
    if cfg.desired == "taught":
        T_cdo, teach_ok = _taught(k0, k_det, trial, det, controller, cfg)
    ds0, meas0 = det.measure(det.init(k_det, trial), k0, world.T_co(w0))
    if cfg.desired == "taught":  # the start's PnP after the teach's (xb.after)
        meas0 = dataclasses.replace(meas0, z=xb.after(meas0.z, T_cdo))
    cs0 = controller.init(T_cdo, meas0)
    dtype = trial.T_co.dtype
    zero6 = jnp.zeros((6,), dtype)
    guided = det.measure_guided is not None

    def body(carry, k):
        w, ds, cs, count, done, buf, prior = carry
        T_true = world.T_co(w)
        ds_n, meas = _measure(det, ds, k, T_true, prior, done)
        cs_n, v, ex = controller.step(cs, meas)
        # The twist the world executes (its limits), which is the EKF's next motion prior.
        v_exec = v if world.limit is None else world.limit(v)
        if controller.applied is not None:
            cs_n = controller.applied(cs_n, v_exec)
        # Only a guided detector's program computes a prediction (else the carry's () stays).
        prior_n = tree_where(done, prior, _predicted(controller, dtype, cs_n)) if guided else prior
        buf_n, count_n, stop = _stop(cfg, buf, v, ex.ok, count, done)
        w_n = world.step(w, jnp.where(stop, zero6, v_exec), cfg.dt)
        carry_n = (
            tree_where(done, w, w_n),
            tree_where(done, ds, ds_n),
            tree_where(done, cs, cs_n),
            jnp.where(done, count, count_n),
            stop,
            jnp.where(done, buf, buf_n),
            prior_n,
        )
        return carry_n, _record(T_true, v, ex, done, zero6)

    buf0 = jnp.zeros((cfg.window, 6), dtype)
    # A failed teach starts the episode stopped: nothing moves, nothing is run.
    prior0 = Prior.none(dtype) if guided else ()  # no prediction for the first step's frame
    init = (w0, ds0, cs0, jnp.zeros((), jnp.int32), ~teach_ok, buf0, prior0)
    (w, _, _, _, done, buf, _), rec = jax.lax.scan(body, init, jax.random.split(k_run, cfg.steps))
    return Episode(
        **rec,
        T_co_final=world.T_co(w),
        v_final=buf.mean(0),
        converged=done & teach_ok,
        steps_run=jnp.sum(rec["active"]),
        T_cdo=T_cdo,
        teach_ok=teach_ok,
    )


@xb.full_precision
def run(
    key,
    trials,
    world: World,
    detect: Detector | Callable[[jax.Array, jax.Array], Measurement],
    controller: Controller,
    cfg: EpisodeConfig = EpisodeConfig(),
) -> Episode:
    """Episodes for a batch of trials (leading axis B), vmapped: one key per trial from ``key``."""
    B = trials.T_co.shape[0]
    keys = jax.random.split(key, B)
    return jax.vmap(lambda k, tr: episode(k, tr, world, detect, controller, cfg))(keys, trials)


@xb.full_precision
def score(
    ep: Episode,
    trial,
    points,
    diameter,
    cfg: EpisodeConfig = EpisodeConfig(),
    add_frac=0.1,
    *,
    te_max=0.010,
    re_max_deg=5.0,
):
    """Per-trial metrics of one episode (vmap for a batch): a dict of scalars.

    ``success`` (stopped and ADD < ``add_frac`` x diameter), ``success_camera`` (converged, and
    the final camera within ``te_max`` m and ``re_max_deg`` degrees of the desired one:
    :func:`jaxvs.metrics.camera_success`), ``te`` (m) and ``re`` (rad) of the final ``T_cdc``,
    ``lr`` (camera-centre path over the straight line from start to desired), ``add`` (m),
    ``path`` (m), ``converged``, ``steps``, ``teach_ok``.
    """
    positions = scores.camera_centre(ep.T_co)
    p_final = scores.camera_centre(ep.T_co_final)
    positions = jnp.concatenate([positions, p_final[None]], 0)
    mask = jnp.concatenate([ep.active, jnp.array([True])])
    p_desired = scores.camera_centre(trial.T_cdo)
    path = scores.path_length(positions, mask)
    lr = scores.length_ratio(positions, positions[0], p_desired, mask)
    ok = scores.success(
        ep.v_final,
        ep.T_co_final,
        trial.T_cdo,
        points,
        diameter,
        cfg.v_tol_lin,
        cfg.v_tol_ang,
        add_frac,
    )
    return dict(
        success=ok & ep.converged,
        success_camera=scores.camera_success(ep.T_co_final, trial.T_cdo, te_max, re_max_deg)
        & ep.converged,
        te=scores.translation_error(ep.T_co_final, trial.T_cdo),
        re=scores.rotation_error(ep.T_co_final, trial.T_cdo),
        lr=lr,
        add=scores.add(ep.T_co_final, trial.T_cdo, points),
        path=path,
        converged=ep.converged,
        steps=ep.steps_run,
        teach_ok=ep.teach_ok,
    )
