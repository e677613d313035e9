"""The rendered closed loop: jaxvs episodes whose keypoints come from images and the network.

:func:`network_detector` is a :class:`jaxvs.detector.Detector`, so the unchanged episode engine
(:func:`jaxvs.servo.episode`, ``lax.scan`` over time, ``vmap`` over trials) runs on pixels. At
every frame of every trial it

1. renders the eye-in-hand image of the trial's scene at the true camera pose, at the
   controller's resolution (:class:`keypoint_net.scene.ServoScene`, MuJoCo, on the host through
   ``jax.pure_callback``; with ``vmap`` the callback receives the whole batch and spreads it
   over a process pool; trials whose episode has stopped are not rendered, since the engine
   discards their measurement: :attr:`jaxvs.detector.Detector.measure_active`);
2. runs the network and RANSAC voting (:func:`keypoint_net.voting.detect`) on the accelerator,
   batched over trials, on the image's box average at the network's size
   (:func:`network_view`);
3. maps the keypoints and covariances from the network's pixels to the controller's camera;
   with a second stage (``zoom``, :mod:`keypoint_net.zoom`) a second network then sees a crop
   of the full image around the part, placed by the controller's prediction or by step 2's
   detection, and its keypoints replace step 2's;
4. optionally (``refine="edges"``) refines the pose on the full image's edges from the
   controller's prediction and PnP on the keypoints (:func:`jaxvs.edges.refine`) and reports
   the keypoints of the refined pose;

and hands them to the controller as a :class:`jaxvs.detector.Measurement`. Mode ``"mbt"`` is
the model-based-tracker baseline instead: the network initialises the pose once, the edges
track it from then on (:func:`network_detector`).

The EKF's motion prior stays the velocity actually commanded (the engine's coupling); the images
follow the motion the controller caused.

Cameras. The network works at its weights' image size (240 x 320, the D435 colour camera at half
resolution, ``K_r``). The scene is rendered, and the controllers and the edge refinement run, in
the full 480 x 640 image of :func:`controller_K` (:func:`image_config`: the same field of view):
``u = s u_r + (s - 1) / 2`` with ``s = 2`` (pixel centres), covariances times ``s^2``. MuJoCo's
principal point is ``((W - 1) / 2, (H - 1) / 2)`` at either size, which is that map exactly.

Host resources. Render pools are kept per (part, image settings, workers) in a module-level
cache, like compiled programs; :func:`close_pools` frees them.

Modules (one concept each): :mod:`~keypoint_net.closed_loop.cameras` (the two cameras and the
map between them), :mod:`~keypoint_net.closed_loop.pools` (host side: render scenes and pools),
:mod:`~keypoint_net.closed_loop.options` (options and the detector's carry),
:mod:`~keypoint_net.closed_loop.frames` (one frame: network, second stage, edge refinement),
:mod:`~keypoint_net.closed_loop.mbt` (the model-based-tracker mode),
:mod:`~keypoint_net.closed_loop.factory` (:func:`network_detector`, :class:`NetworkDetector`),
:mod:`~keypoint_net.closed_loop.parts` (:func:`detectors` of named parts and their weights).
"""

from __future__ import annotations

from keypoint_net.closed_loop.cameras import SCALE, controller_K, image_config, network_view
from keypoint_net.closed_loop.factory import NetworkDetector, network_detector
from keypoint_net.closed_loop.options import (
    MODES,
    REFINE_CFG,
    REFINES,
    NetworkDetectorState,
    Stage2,
)
from keypoint_net.closed_loop.parts import ZOOM_DIR, detectors
from keypoint_net.closed_loop.pools import close_pools, render_batch

__all__ = [
    "NetworkDetector",
    "NetworkDetectorState",
    "network_detector",
    "network_view",
    "image_config",
    "REFINES",
    "REFINE_CFG",
    "MODES",
    "controller_K",
    "detectors",
    "render_batch",
    "close_pools",
    "SCALE",
    "Stage2",
    "ZOOM_DIR",
]
