"""The named servo strategies an evaluation compares (:data:`METHODS`), and those whose
detector runs in a mode of its own (:data:`DETECTOR_MODES`)."""

from __future__ import annotations

__all__ = ["METHODS", "DETECTOR_MODES"]

# name -> (controller family, options). Table I uses ibvs, pbvs, ekf.
METHODS: dict[str, tuple[str, dict]] = {
    "ibvs": ("ibvs", dict(mode="current")),
    "ibvs-mean": ("ibvs", dict(mode="mean")),
    "pbvs": ("pbvs", dict(robust="none")),
    "pbvs-huber": ("pbvs", dict(robust="huber")),
    "pbvs-cauchy": ("pbvs", dict(robust="cauchy")),
    "pbvs-ab": ("pbvs", dict(robust="cauchy", alpha_beta=(0.5, 0.5**2 / 1.5))),
    "ekf": ("ekf", dict(gate=0.99, init_robust="cauchy")),
    "ekf-nogate": ("ekf", dict(gate=None, init_robust="cauchy")),
    "ekf-paper": ("ekf", dict(gate=None, propagation="paper", init_robust="cauchy")),
    "ekf-plain-init": ("ekf", dict(gate=0.99)),
    "ekf-reinit": ("ekf", dict(gate=0.99, init_robust="cauchy", reinit_after=15)),
    "mbt": ("pbvs", dict(robust="none")),
}
"""Named strategies. ``ekf`` is our default EKF-PBVS (consistent propagation, 99 % Mahalanobis
gate, initialised by a Cauchy-robust PnP); ``ekf-paper`` is the paper's literal filter (its
propagation, no gating; the paper does not say how its PnP initialisation treats outliers, so it
shares ours, and the ablations isolate one change at a time); ``ekf-plain-init`` is ``ekf``
initialised by the plain PnP (the paper's initialisation); ``ekf-reinit`` is ``ekf`` with the
lockout recovery of :func:`jaxvs.servo.ekf_controller` (``reinit_after=15``, as ``jaxvs serve``'s
``lost_frames``); the baselines ``ibvs`` and ``pbvs``
are the paper's (PVNet-style uncertainty PnP without a robust kernel), ``pbvs-huber`` and
``pbvs-cauchy`` the same PBVS on a robust per-frame PnP, and ``pbvs-ab`` that PBVS on the
Cauchy PnP smoothed by a constant-velocity alpha-beta filter on SE(3) (``alpha = 0.5``,
``beta = alpha^2 / (2 - alpha)``, Kalata's relation; :mod:`jaxvs.alpha_beta`), the filter a
practitioner tries first. ``mbt`` is the model-based-tracker
baseline (ViSP's classic pipeline for textureless parts): PBVS on the pose of an edge tracker
initialised once from the network, which needs a detector with that mode
(:data:`DETECTOR_MODES`)."""

DETECTOR_MODES: dict[str, str] = {"mbt": "mbt"}
"""Methods whose detector runs in a mode of its own: method -> the mode.
:func:`jaxvs.evaluation.run_method` asks the detector factory for it with
``factory.with_mode(mode)`` (e.g. the keypoint-network plugin's factories, ``jaxvs evaluate
--detector network``); a factory without ``with_mode`` cannot run the method."""
