"""jaxvs: perception-control coupled visual servoing as pure, jittable JAX functions.

The public API is listed here, and only here. Each folder of the package is a layer, importing
only from its own layer and those below (ARCHITECTURE.md draws it; a test checks it):

  ========================  ====================================================================
  layer (folder)            public modules (``jaxvs.<name>``)
  ========================  ====================================================================
  0  ``jaxvs/*.py``          ``xla_options``, ``cache``, ``flat``, ``plugins``
  1  ``lie``                 ``so3``, ``se3``: rotation and rigid-motion groups, exp/log, Jacobians
  2  ``sensing``             ``camera``, ``raycast``, ``objects``, ``detector``, ``edge_model``,
                             ``edge_image``, ``demo_part``: the pinhole camera, CAD parts,
                             measurements and detectors, images
  3  ``estimation``          ``ekf``, ``pnp``, ``edges``, ``alpha_beta``: poses from measurements
  4  ``control``             ``control`` (probabilistic PBVS), ``ibvs``
  5  ``episodes``            ``trials``, ``scenarios``, ``worlds``, ``panda``, ``servo``,
                             ``metrics``: one closed-loop episode and how it is scored
  6  ``evaluation``          ``evaluation``, ``report``, ``plots``: batched Monte-Carlo tables
  7  ``interfaces``          ``cli``, ``parts``, ``bridge``, ``bridge_cli``: the command line, the
                             robot bridge
  ========================  ====================================================================

``from jaxvs import so3`` and ``import jaxvs.so3`` give the module in its layer
(:mod:`jaxvs.lie.so3`). Packages such as ``keypoint_net`` plug in through :mod:`jaxvs.plugins`;
jaxvs imports none of them by name.
"""

from jaxvs import _aliases

MODULES = {
    "xla_options": "jaxvs.xla_options",
    "cache": "jaxvs.cache",
    "flat": "jaxvs.flat",
    "plugins": "jaxvs.plugins",
    "so3": "jaxvs.lie.so3",
    "se3": "jaxvs.lie.se3",
    "camera": "jaxvs.sensing.camera",
    "raycast": "jaxvs.sensing.raycast",
    "objects": "jaxvs.sensing.objects",
    "detector": "jaxvs.sensing.detector",
    "edge_model": "jaxvs.sensing.edge_model",
    "edge_image": "jaxvs.sensing.edge_image",
    "demo_part": "jaxvs.sensing.demo_part",
    "ekf": "jaxvs.estimation.ekf",
    "pnp": "jaxvs.estimation.pnp",
    "edges": "jaxvs.estimation.edges",
    "alpha_beta": "jaxvs.estimation.alpha_beta",
    "control": "jaxvs.control",
    "ibvs": "jaxvs.control.ibvs",
    "trials": "jaxvs.episodes.trials",
    "scenarios": "jaxvs.episodes.scenarios",
    "worlds": "jaxvs.episodes.worlds",
    "panda": "jaxvs.episodes.panda",
    "servo": "jaxvs.episodes.servo",
    "metrics": "jaxvs.evaluation.metrics",
    "evaluation": "jaxvs.evaluation",
    "report": "jaxvs.evaluation.report",
    "plots": "jaxvs.evaluation.plots",
    "cli": "jaxvs.interfaces.cli",
    "parts": "jaxvs.interfaces.parts",
    "bridge": "jaxvs.interfaces.bridge",
    "bridge_cli": "jaxvs.interfaces.bridge_cli",
}
"""The public modules: ``jaxvs.<name>`` -> the module in its layer."""

_aliases.install(MODULES)

from jaxvs.control import (  # noqa: E402
    entropy,
    pbvs_velocity,
    scale_velocity,
    velocity_covariance,
)
from jaxvs.estimation.ekf import EKFState  # noqa: E402
from jaxvs.lie import se3, so3  # noqa: E402
from jaxvs.sensing import camera  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "EKFState",
    "MODULES",
    "camera",
    "entropy",
    "pbvs_velocity",
    "scale_velocity",
    "se3",
    "so3",
    "velocity_covariance",
    *(m for m in MODULES if m not in ("camera", "se3", "so3")),
]


def __getattr__(name: str):
    return _aliases.attribute(name, MODULES)


def __dir__():
    return sorted(set(globals()) | set(MODULES))
