"""Detector factories: how each compiled trial builds its detector. The synthetic scene
detector (:func:`scene_detector`, :class:`SceneDetector`) is the default; a plugin's factories
(rendered images and a trained network) plug in the same way.

A detector factory is a hashable callable ``factory(batch, K, args) -> Detector`` called inside
the compiled trial with one trial's :class:`jaxvs.evaluation.Batch` row, the camera ``K``
(3, 3) and the runtime ``args`` (a pytree shared by all trials, e.g. network weights).
"""

from __future__ import annotations

import dataclasses

from jaxvs._checks import real_number
from jaxvs.evaluation.batch import Batch
from jaxvs.evaluation.methods import DETECTOR_MODES
from jaxvs.sensing import detector

__all__ = ["SceneDetector", "scene_detector", "detector_for"]


@dataclasses.dataclass(frozen=True)
class SceneDetector:
    """A detector factory (see :func:`scene_detector`) of the synthetic scene detector with its
    static options: ``persistent``, the fraction of the keypoint noise that persists over an
    episode (:func:`jaxvs.detector.scene_detector`). ``SceneDetector()`` is the default's model;
    hashable, so one compiled program per option value.

    Raises:
      ValueError: ``persistent`` not a number in [0, 1].
    """

    persistent: float = 0.0

    def __post_init__(self):
        if not 0.0 <= real_number(self.persistent, "persistent") <= 1.0:
            raise ValueError(f"persistent must be a fraction in [0, 1], got {self.persistent!r}")

    def __call__(self, b: Batch, K, args) -> detector.Detector:
        return detector.scene_detector(b.X_o, K, persistent=self.persistent)


def scene_detector(b: Batch, K, args) -> detector.Detector:
    """The default detector factory: :func:`jaxvs.detector.scene_detector`, the synthetic model
    of keypoints under each trial's scene (``args`` unused). See the module's docstring."""
    return detector.scene_detector(b.X_o, K)


def detector_for(method: str, factory):
    """``factory`` in the mode ``method`` needs (:data:`jaxvs.evaluation.DETECTOR_MODES`), or
    as it is.

    Raises:
      ValueError: ``method`` needs a mode and ``factory`` has no ``with_mode``.
    """
    mode = DETECTOR_MODES.get(method)
    if mode is None:
        return factory
    with_mode = getattr(factory, "with_mode", None)
    if with_mode is None:
        raise ValueError(
            f"method {method!r} needs a detector with a {mode!r} mode (a factory with "
            f"with_mode, e.g. the keypoint-network plugin's: jaxvs evaluate --detector network), "
            f"got {factory!r}"
        )
    return with_mode(mode)
