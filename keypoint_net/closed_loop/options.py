"""The network detector's options and its carry: what :class:`NetworkDetector` and
:func:`network_detector` take besides the weights, and what they keep from frame to frame."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import detector, edges
from keypoint_net import crop as _crop

__all__ = ["REFINES", "MODES", "REFINE_CFG", "Stage2", "NetworkDetectorState", "NOT_A_POSE",
           "initial_state", "check_options"]  # fmt: skip

REFINES = ("none", "edges")
"""What the network detector does with the network's keypoints (:class:`NetworkDetector`):
reports them (``"none"``) or refines the pose on the image's edges (``"edges"``,
:func:`jaxvs.edges.refine`) and reports the keypoints of the refined pose."""

MODES = ("network", "mbt")
"""The network detector's modes (:meth:`NetworkDetector.with_mode`): ``"network"`` detects in
every frame; ``"mbt"`` is a model-based edge tracker initialised once from the network."""

REFINE_CFG = edges.RefineConfig()
"""The edge refinement's settings of the rendered loop (the defaults of
:class:`jaxvs.edges.RefineConfig`); a network table records them (``refine_config``)."""


@dataclasses.dataclass(frozen=True)
class Stage2:
    """The static half of a second stage (:mod:`keypoint_net.zoom`): its network's and voting's
    configurations and the crop's; the weights' parameters and covariance scale are runtime
    arguments (:class:`NetworkDetector`)."""

    model_cfg: object
    vote_cfg: object
    crop_cfg: _crop.CropConfig


NOT_A_POSE = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, -1.0], [0, 0, 0, 1.0]])
"""(4, 4) a pose behind the camera: what a failed PnP or a lost track starts the edge refinement
from, a start that :func:`jaxvs.edges.refine` leaves out."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NetworkDetectorState:
    """The network detector's carry.

    Attributes:
      frame: () int32, the next frame's index (the scene's events and noise).
      seed: () int32, the trial's appearance seed.
      occluders, distractor, adverse: the trial's scene (:class:`jaxvs.scenarios.Scenario`).
      T_track: (4, 4) the latest trusted edge-refined pose (``"mbt"``: the tracked pose, or the
        PnP pose it was initialised at when the first refinement failed); arbitrary where not
        ``tracking``.
      tracking: () bool, ``T_track`` holds a pose.
      refine_ok: () bool, the latest frame's refinement was trusted (False without one).
      refine_rms: () the latest refinement's weighted RMS edge residual, px (inf without one).
    """

    frame: jax.Array
    seed: jax.Array
    occluders: object
    distractor: jax.Array
    adverse: jax.Array
    T_track: jax.Array
    tracking: jax.Array
    refine_ok: jax.Array
    refine_rms: jax.Array


def initial_state(key, scenario) -> NetworkDetectorState:
    """The carry of a trial before its first frame (``Detector.init``): frame 0, an appearance
    seed drawn from ``key``, the :class:`jaxvs.scenarios.Scenario`'s scene, no track."""
    dtype = jnp.asarray(scenario.T_co).dtype
    return NetworkDetectorState(
        frame=jnp.zeros((), jnp.int32),
        seed=jax.random.randint(key, (), 0, 2**31 - 1, jnp.int32),
        occluders=scenario.occluders,
        distractor=scenario.distractor,
        adverse=jnp.asarray(scenario.adverse, bool),
        T_track=jnp.eye(4, dtype=dtype),
        tracking=jnp.zeros((), bool),
        refine_ok=jnp.zeros((), bool),
        refine_rms=jnp.full((), jnp.inf, dtype),
    )


def check_options(covariance, refine="none", mode="network") -> None:
    """Raise a ValueError naming ``covariance``, ``refine`` or ``mode`` if it is not one of
    :data:`jaxvs.detector.COVARIANCES`, :data:`REFINES` or :data:`MODES`."""
    if covariance not in detector.COVARIANCES:
        raise ValueError(f"covariance must be one of {detector.COVARIANCES}, got {covariance!r}")
    if refine not in REFINES:
        raise ValueError(f"refine must be one of {REFINES}, got {refine!r}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
