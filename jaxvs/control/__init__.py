"""Layer 4, control: the probabilistic PBVS law (:mod:`jaxvs.control.pbvs`, whose public names
this package re-exports as ``jaxvs.control``) and IBVS (:mod:`jaxvs.control.ibvs`)."""

from jaxvs.control import pbvs as _pbvs
from jaxvs.control.pbvs import *  # noqa: F403
from jaxvs.control.pbvs import __all__ as _pbvs_all

__all__ = list(_pbvs_all)
del _pbvs
