"""jaxvs: perception-control coupled visual servoing as pure, jittable JAX functions.

Modules (one concept each; see README.md):
  so3, se3    rotation and rigid-motion groups, exp/log, Jacobians
  camera      pinhole projection and its Jacobian
  ekf         keypoint EKF on SE(3): init, predict, update
  control     probabilistic PBVS: velocity, velocity covariance, entropy, slow-down
  alpha_beta  constant-velocity alpha-beta smoothing of a pose on SE(3) (a baseline's filter)
  flat        one buffer in, one buffer out: a step's pytree carry as one flat vector
  edges       model-based edge refinement of a pose on an image (edge_model, edge_image)
  cache       the folder of compiled programs and renders; enable() turns the XLA cache on
"""

from jaxvs import alpha_beta, cache, camera, control, edges, ekf, flat, se3, so3
from jaxvs.control import (
    entropy,
    pbvs_velocity,
    scale_velocity,
    velocity_covariance,
)
from jaxvs.ekf import EKFState

__version__ = "0.1.0"

__all__ = [
    "EKFState",
    "alpha_beta",
    "cache",
    "camera",
    "control",
    "edges",
    "ekf",
    "entropy",
    "flat",
    "pbvs_velocity",
    "scale_velocity",
    "se3",
    "so3",
    "velocity_covariance",
]
