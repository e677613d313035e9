"""Model-based edge refinement of a pose: ViSP's moving edges, in JAX, for any CAD part.

A textureless part has sharp edges whose 3D position is known exactly. Given a predicted pose
``T_co`` (an EKF's prior, or PnP on a network's keypoints), :func:`refine` projects the part's
edge points, searches along each projected edge normal for the image edge (ViSP's moving edges,
``vpMe``), and solves the pose by robust iteratively reweighted Gauss-Newton on SE(3), coarse to
fine over an image pyramid, from one or several starts.

The edge model (:func:`model`, :mod:`jaxvs.edge_model`; host side, once per part) samples points
along

- **crease edges**: mesh edges whose dihedral angle (between the two faces' normals) exceeds
  ``crease_deg``; visible when at least one of the two faces turns towards the camera;
- **silhouette candidates**: smoother edges (a tessellated cylinder's facets), visible only where
  one face turns towards the camera and the other away (the occluding contour),

with their tangents and both face normals. Self-occlusion (a concave part hiding its own edges)
is precomputed by ray casting from ``n_views`` directions around the part at ``ref_distance``;
at run time the table row of the nearest direction applies.

Refinement, per pyramid level ``l`` (image scale ``2^-l``, coarsest first), ``iterations``
times:

1. project the visible edge points ``x_i`` and the unit normal ``n_i`` of each projected edge;
2. sample the image gradient (per colour channel, averaged along the edge) along ``x_i + k
   n_i``, ``k = -R..R`` level pixels (``R = search_px``), and keep the nearest strong local
   maximum whose direction is within 45 degrees of ``n_i`` (a sub-pixel peak by a parabola
   through the neighbours): the signed distance ``e_i`` from ``x_i`` to the edge, in
   full-resolution pixels. The coarser levels use only the occluding contour, or every
   visible edge (:attr:`RefineConfig.coarse`);
3. one Gauss-Newton step on ``sum_i w_i (e_i - n_i^T H_i dx)^2`` (``H_i = dx_i/d[dt, dphi]``,
   :func:`jaxvs.ekf.measurement_jacobian`) with Tukey or Cauchy weights ``w_i`` at a scale from
   the residuals' median absolute deviation, injected as the filter's error state:
   ``t + dt``, ``exp(dphi^) C``.

A search range of ``R`` level pixels is ``R 2^l`` full-resolution pixels: three levels and
``R = 6`` reach 24 px. Each start (given, or ``jitter`` ones about ``T_co``) is refined along
several paths: coarse to fine on the contour alone (the wider basin), coarse to fine on every
edge (the more precise from a near start), at the finest level alone (a start already in
its basin keeps it) and, with ``wide_path`` (:data:`WIDE`), on the contour from one more,
coarser level (the widest basin); the pose with the lowest final robust residual wins. The
finest-level path runs first: where it is trusted and has hardly moved its start (a tracked
pose), the coarse paths are skipped (:attr:`RefineConfig.early_accept_px`), and with them the
coarser levels' gradients.

``info.cov`` is ``s^2 (sum_i w_i a_i^T a_i)^-1 n_used / n_ind`` (``a_i = n_i^T H_i``, ``s^2`` the
weighted residual variance): neighbouring edge points share their errors (blur, the model's
tessellation, shading), so the points are counted as ``n_ind`` independent ones
(:attr:`RefineConfig.independent_points`, calibrated on held-out renders, BENCHMARKS.md).
:func:`keypoints` turns the refined pose into keypoints and covariances for the EKF.

Images are ``(H, W)`` grey or ``(H, W, 3)`` RGB ``uint8``; pixel ``(u, v)`` is the centre of
column ``u``, row ``v`` (OpenCV's convention, :mod:`jaxvs.camera`).

The package: :mod:`~jaxvs.estimation.edges.config` (:class:`RefineConfig`, its presets,
:class:`RefineInfo`), :mod:`~jaxvs.estimation.edges.search` (visibility and the moving-edge
search), :mod:`~jaxvs.estimation.edges.solve` (the robust Gauss-Newton step and a pose's
assessment), :mod:`~jaxvs.estimation.edges.paths` (the coarse-to-fine paths and the choice among
them) and :mod:`~jaxvs.estimation.edges.refinement` (:func:`refine`, :func:`keypoints`).
"""

from jaxvs import _backend as xb
from jaxvs.estimation.edges.config import (  # noqa: F401 (COARSE, SELECT: module attributes)
    COARSE,
    KERNELS,
    PATHS,
    SELECT,
    SINGLE_PATH,
    TRACKING,
    WIDE,
    RefineConfig,
    RefineInfo,
)
from jaxvs.estimation.edges.refinement import keypoints, refine
from jaxvs.sensing.edge_image import prepare
from jaxvs.sensing.edge_model import EdgeModel, model

model = xb.full_precision(model)  # re-exported, at full precision like the module's own
prepare = xb.full_precision(prepare)

__all__ = [
    "EdgeModel",
    "RefineConfig",
    "RefineInfo",
    "SINGLE_PATH",
    "TRACKING",
    "WIDE",
    "PATHS",
    "model",
    "refine",
    "keypoints",
    "prepare",
    "KERNELS",
]
