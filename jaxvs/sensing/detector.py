"""Keypoint measurements and detectors: the public names of the two modules below.

A detector turns what the camera sees into N keypoints with 2x2 covariances, as PVNet's voting
does.

- :mod:`jaxvs.sensing.measurement`: what a detector reports (:class:`Measurement`), what the
  estimator predicts for the frame (:class:`Prior`), the :class:`Detector` protocol
  (:func:`stateless`), and transformations of the measurements (:func:`map_measurements`,
  :func:`isotropic`, :data:`COVARIANCES`);
- :mod:`jaxvs.sensing.scene`: the synthetic detectors that stand in for the network in large
  batches (:func:`synthetic` with :class:`SyntheticNoise`; :func:`scene_detector` under a
  scenario's :class:`Conditions`, :data:`NORMAL` or :data:`ADVERSE`), and
  :func:`project_model`.
"""

from __future__ import annotations

from jaxvs.sensing.measurement import (
    COVARIANCES,
    Detector,
    Measurement,
    Prior,
    isotropic,
    map_measurements,
    stateless,
)
from jaxvs.sensing.scene import (
    ADVERSE,
    NORMAL,
    Conditions,
    SceneDetectorState,  # noqa: F401 (the scene detector's state, for annotations)
    SyntheticNoise,
    project_model,
    scene_detector,
    synthetic,
)

__all__ = [
    "Measurement",
    "Prior",
    "SyntheticNoise",
    "synthetic",
    "project_model",
    "Detector",
    "stateless",
    "isotropic",
    "map_measurements",
    "COVARIANCES",
    "Conditions",
    "NORMAL",
    "ADVERSE",
    "scene_detector",
]
