"""Servo strategies behind one contract, and the closed-loop episode engine.

A strategy is a ``Controller(init, step)`` pair of pure functions (optax's pattern):

- ``init(T_cdo, measurement) -> state``: from the desired pose and the first frame;
- ``step(state, measurement) -> (state, v_c, extras)``: one frame in, one camera twist out
  (6,) ``[v_p, w]`` m/s, rad/s, camera frame), with :class:`Extras` (velocity covariance and its
  entropy where the method has them).

Three values of that type reproduce the paper's comparison (Section VI-B), all fed by the same
keypoints: :func:`ibvs_controller`, :func:`pbvs_controller` (per-frame uncertainty-weighted PnP)
and :func:`ekf_controller` (the paper's method: EKF fused with the motion prior of the last command,
probabilistic PBVS, entropy-based slow-down).

An episode (:func:`episode`) is a ``lax.scan`` over time of: measurement -> controller step ->
world step, with a real servo's stop logic (converged when the twist stays below tolerance for a
window of steps, a step cap, everything frozen after convergence). :func:`run` vmaps it over
trials: a batch of episodes is one jitted call. The target is the trial's desired pose (the
paper's protocol) or, with ``EpisodeConfig(desired="taught")``, teach-by-showing: what the
controller's own perception (``Controller.teach``) makes of images taken at the desired pose,
which cancels a detector's error that repeats at the same view.

Modules, one concept each: :mod:`~jaxvs.episodes.servo.controller` (the contract, the
slow-down, shared helpers), :mod:`~jaxvs.episodes.servo.ekf_pbvs` (EKF-PBVS and its
:class:`EKFControllerConfig`), :mod:`~jaxvs.episodes.servo.pnp_pbvs` (PBVS on per-frame PnP,
alpha-beta PBVS, :func:`pnp_teacher`), :mod:`~jaxvs.episodes.servo.ibvs_keypoints` (IBVS),
:mod:`~jaxvs.episodes.servo.methods` (:func:`make_controller`) and
:mod:`~jaxvs.episodes.servo.engine` (:func:`episode`, :func:`run`, :func:`score`).
"""

from jaxvs.episodes.servo.controller import Controller, Extras, Slowdown
from jaxvs.episodes.servo.controller import only_where as _only_where  # noqa: F401  (tests, notes)
from jaxvs.episodes.servo.ekf_pbvs import EKFControllerConfig, EKFControllerState, ekf_controller
from jaxvs.episodes.servo.engine import DESIRED, Episode, EpisodeConfig, episode, run, score
from jaxvs.episodes.servo.ibvs_keypoints import ibvs_controller
from jaxvs.episodes.servo.methods import METHODS, make_controller
from jaxvs.episodes.servo.pnp_pbvs import PnPControllerState, pbvs_controller, pnp_teacher

__all__ = [
    "Controller",
    "Extras",
    "EpisodeConfig",
    "Episode",
    "Slowdown",
    "EKFControllerConfig",
    "EKFControllerState",
    "PnPControllerState",
    "ekf_controller",
    "pbvs_controller",
    "ibvs_controller",
    "make_controller",
    "episode",
    "run",
    "score",
    "METHODS",
    "DESIRED",
    "pnp_teacher",
]
