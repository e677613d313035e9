"""Layer 6, evaluation: batched Monte-Carlo tables (:mod:`jaxvs.evaluation.monte_carlo`, whose
public names this package re-exports as ``jaxvs.evaluation``), their report
(:mod:`jaxvs.evaluation.report`) and figures (:mod:`jaxvs.evaluation.plots`)."""

from jaxvs.evaluation.monte_carlo import *  # noqa: F403
from jaxvs.evaluation.monte_carlo import __all__ as _all

__all__ = list(_all)
