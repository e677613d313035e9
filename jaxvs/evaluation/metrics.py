"""``jaxvs.metrics``: how an episode is scored (:mod:`jaxvs.episodes.scores`) and the statistics
over many (:mod:`jaxvs.evaluation.statistics`), under one name."""

from jaxvs.episodes.scores import *  # noqa: F403
from jaxvs.episodes.scores import __all__ as _scores
from jaxvs.evaluation.statistics import *  # noqa: F403
from jaxvs.evaluation.statistics import __all__ as _statistics

__all__ = [*_scores, *_statistics]
