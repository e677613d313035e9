"""The servo methods by name: :data:`METHODS` and :func:`make_controller`."""

from __future__ import annotations

from jaxvs import _backend as xb
from jaxvs.episodes.servo.controller import Controller
from jaxvs.episodes.servo.ekf_pbvs import ekf_controller
from jaxvs.episodes.servo.ibvs_keypoints import ibvs_controller
from jaxvs.episodes.servo.pnp_pbvs import pbvs_controller

__all__ = ["METHODS", "make_controller"]

METHODS = ("ibvs", "pbvs", "ekf")
"""The servo methods of the paper's comparison, by name (:func:`make_controller`)."""


@xb.full_precision
def make_controller(method: str, X_o, K, dt: float, **kwargs) -> Controller:
    """``"ibvs"``, ``"pbvs"`` or ``"ekf"`` with keyword options of the matching factory."""
    if method == "ekf":
        return ekf_controller(X_o, K, dt, **kwargs)
    if method == "pbvs":
        return pbvs_controller(X_o, K, dt=dt, **kwargs)  # dt: the alpha-beta option's period
    if method == "ibvs":
        return ibvs_controller(X_o, K, **kwargs)
    raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")
