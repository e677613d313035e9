"""Layer 6, evaluation: batched Monte-Carlo tables, re-exported here as ``jaxvs.evaluation``:

- :mod:`~jaxvs.evaluation.batch`: the trials as data (:class:`Batch`, :func:`make_batch`,
  :func:`trial_keys`, :func:`resolve_parts`, the camera :data:`D435_K`);
- :mod:`~jaxvs.evaluation.methods`: the named strategies (:data:`METHODS`,
  :data:`DETECTOR_MODES`);
- :mod:`~jaxvs.evaluation.world`: the world by name (:data:`WORLDS`, :func:`make_world`,
  :func:`reachable`, :func:`default_world`);
- :mod:`~jaxvs.evaluation.detectors`: detector factories (:func:`scene_detector`,
  :class:`SceneDetector`);
- :mod:`~jaxvs.evaluation.running`: one method on a batch (:func:`run_method`);
- :mod:`~jaxvs.evaluation.summary`: the results and Table I (:func:`summarize_scores`,
  :func:`format_table`, :data:`REFERENCE`);
- :mod:`~jaxvs.evaluation.monte_carlo`: the whole evaluation (:func:`evaluate`,
  :func:`check_arguments`).

Beside them: the statistics over many episodes (:mod:`jaxvs.evaluation.statistics`, with the
episode scores as ``jaxvs.metrics``), the report (``jaxvs.report``) and figures
(``jaxvs.plots``).
"""

from jaxvs.evaluation.batch import (
    D435_K,
    Batch,
    intrinsics,
    make_batch,
    resolve_parts,
    trial_keys,
)
from jaxvs.evaluation.detectors import SceneDetector, scene_detector
from jaxvs.evaluation.methods import DETECTOR_MODES, METHODS
from jaxvs.evaluation.monte_carlo import check_arguments, evaluate
from jaxvs.evaluation.running import run_method
from jaxvs.evaluation.summary import REFERENCE, format_table, summarize_scores
from jaxvs.evaluation.world import WORLDS, default_world, make_world, reachable

__all__ = [
    "METHODS",
    "DETECTOR_MODES",
    "Batch",
    "make_batch",
    "resolve_parts",
    "trial_keys",
    "run_method",
    "evaluate",
    "check_arguments",
    "summarize_scores",
    "D435_K",
    "WORLDS",
    "default_world",
    "make_world",
    "reachable",
    "SceneDetector",
    "scene_detector",
    "format_table",
    "intrinsics",
    "REFERENCE",
]
