"""One frame of the network detector: render, detect, optionally refine on the edges.

Each function takes the detector's :class:`Setup` (what :func:`network_detector` fixes when it
makes the detector) and works on one trial (``vmap`` batches them; the render callback then
receives the whole batch). A frame

1. renders the eye-in-hand image of the trial's scene at the true camera pose, at the
   controller's resolution (:func:`image_of`, through ``jax.pure_callback``);
2. runs the network and RANSAC voting (:func:`keypoint_net.voting.detect`) on the accelerator,
   on the image's box average at the network's size (:func:`first_stage`), and maps the
   keypoints and covariances back to the controller's camera;
3. with a second stage, lets a second network see a crop of the full image around the part,
   placed by the controller's prediction or by step 2's detection, whose keypoints replace
   step 2's (:func:`from_network`);
4. with ``refine="edges"``, refines the pose on the full image's edges from the controller's
   prediction and PnP on the keypoints (:func:`refine_with_network`) and reports the keypoints
   of the refined pose (:func:`measure_guided`).

Everything is fixed-shape: a keypoint that is not measured is masked out with ``z`` 0 and ``Q``
the identity, never NaN.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import camera, detector, edges, pnp
from keypoint_net import crop as _crop
from keypoint_net import voting
from keypoint_net.closed_loop.cameras import network_view
from keypoint_net.closed_loop.options import NOT_A_POSE, NetworkDetectorState, Stage2

__all__ = [
    "Setup",
    "image_of",
    "from_network",
    "refine_with_network",
    "from_pose",
    "recorded",
    "measure",
    "measure_active",
    "measure_guided",
    "measure_refined",
]


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """What every frame of one network detector needs, fixed when it is made
    (:func:`keypoint_net.closed_loop.network_detector`, which documents the options).

    Attributes:
      params, cov_scale, model_cfg, vote_cfg: the full-frame network's weights and settings.
      scale: controller pixels per network pixel (an int).
      width, height: the controller image, px.
      covariance: one of :data:`jaxvs.detector.COVARIANCES`.
      K: (3, 3) the controller camera; X: (N, 3) the part's model keypoints, m.
      sphere: ``(centre (3,), radius)`` of the part in its frame, m: the second stage's window.
      subsets: (pnp_subsets, N) bool, the keypoints of each PnP start of the refinement.
      pnp_subsets: how many subset starts (0: none).
      edge_model, refine_cfg: the part's :class:`jaxvs.edges.EdgeModel` (or None) and the
        refinement's :class:`jaxvs.edges.RefineConfig`.
      stage2, stage2_params, stage2_cov_scale: the second stage (None: none).
      host: the render callback ``(T_co, frame, seed, centre, half, C, valid, distractor,
        adverse, active) -> images`` (:func:`keypoint_net.closed_loop.pools.host_render`).
      out_type: the callback's result, (height, width, 3) uint8.
    """

    params: object
    cov_scale: object
    model_cfg: object
    vote_cfg: object
    scale: int
    width: int
    height: int
    covariance: str
    K: np.ndarray
    X: np.ndarray
    sphere: tuple
    subsets: np.ndarray
    pnp_subsets: int
    edge_model: edges.EdgeModel | None
    refine_cfg: edges.RefineConfig
    stage2: Stage2 | None
    stage2_params: object
    stage2_cov_scale: object
    host: Callable
    out_type: jax.ShapeDtypeStruct


def image_of(c: Setup, st: NetworkDetectorState, T_co, active):
    """The frame ``st.frame`` of the trial's scene at ``T_co`` (4, 4): (height, width, 3) uint8,
    rendered on the host; black where not ``active``."""
    o = st.occluders
    return jax.pure_callback(
        c.host, c.out_type, T_co, st.frame, st.seed, o.centre, o.half, o.C, o.valid,
        st.distractor, st.adverse, jnp.asarray(active, bool), vmap_method="broadcast_all",
    )  # fmt: skip


def consts(c: Setup, dtype):
    """The controller camera ``K`` (3, 3) and the model keypoints (N, 3) in ``dtype``."""
    return jnp.asarray(c.K, dtype), jnp.asarray(c.X, dtype)


def measurement(c: Setup, z, Q, ok, dtype) -> detector.Measurement:
    """Keypoints ``z`` (N, 2) px and ``Q`` (N, 2, 2) px^2 in the controller image as a
    measurement: ``ok`` and finite and in the image, the others masked out."""
    z, Q = z.astype(dtype), Q.astype(dtype)
    ok = ok & jnp.all(jnp.isfinite(z), -1) & camera.in_image(z, c.width, c.height)
    z = jnp.where(ok[:, None], z, 0.0)
    Q = jnp.where(ok[:, None, None], Q, jnp.eye(2, dtype=dtype))
    meas = detector.Measurement(z=z, Q=Q, mask=ok, frame_ok=jnp.any(ok))
    return detector.isotropic(meas) if c.covariance == "isotropic" else meas


def first_stage(c: Setup, image, key, dtype) -> detector.Measurement:
    """The full-frame network's keypoints in the controller image."""
    kp = voting.detect(c.params, network_view(image, c.scale), key, c.model_cfg, c.vote_cfg,
                       c.cov_scale)  # fmt: skip
    z, Q = voting.upscale(kp.uv, kp.cov, c.scale)
    return measurement(c, z, Q, kp.ok, dtype)


def from_network(c: Setup, image, key, dtype, prior=None) -> detector.Measurement:
    """The keypoints: the full-frame network's, or with ``stage2`` the second stage's in
    the window of ``prior`` (where ``prior.ok``) or of the first stage's detection."""
    stage2 = c.stage2
    if stage2 is None:
        return first_stage(c, image, key, dtype)
    k1, k2 = jax.random.split(key)
    K, X_o = consts(c, dtype)
    meas1 = first_stage(c, image, k1, dtype)
    Q1 = detector.isotropic(meas1).Q
    T1, info1 = pnp.solve(meas1.z, Q1, X_o, K, mask=meas1.mask, robust="cauchy")
    c_o, r_o = jnp.asarray(c.sphere[0], dtype), jnp.asarray(c.sphere[1], dtype)
    by_pose = _crop.from_pose(T1, c_o, r_o, K, stage2.crop_cfg)
    by_kp = _crop.from_keypoints(meas1.z, meas1.mask, stage2.crop_cfg)
    use1 = info1.ok & by_pose.ok
    win = _crop.Crop(jnp.where(use1, by_pose.A, by_kp.A), use1 | by_kp.ok)
    if prior is not None:
        by_prior = _crop.from_pose(prior.T_co.astype(dtype), c_o, r_o, K, stage2.crop_cfg)
        take = prior.ok & by_prior.ok
        win = _crop.Crop(jnp.where(take, by_prior.A, win.A), take | win.ok)
    x = _crop.sample(image, win, stage2.crop_cfg)
    kp = voting.detect(c.stage2_params, x, k2, stage2.model_cfg, stage2.vote_cfg,
                       c.stage2_cov_scale)  # fmt: skip
    z, Q = _crop.to_image(kp.uv.astype(dtype), kp.cov.astype(dtype), win)
    return measurement(c, z, Q, kp.ok & win.ok, dtype)


def pnp_starts(c: Setup, meas: detector.Measurement, K, X_o):
    """PnP on all the network's keypoints (4, 4) and on each subset (pnp_subsets, 4, 4);
    a failed PnP is a pose behind the camera (not refined)."""
    Q = detector.isotropic(meas).Q
    bad = jnp.asarray(NOT_A_POSE, K.dtype)

    def solve(mask):
        T, info = pnp.solve(meas.z, Q, X_o, K, mask=mask, robust="cauchy")
        return jnp.where(info.ok, T, bad), info.ok

    T_all, ok_all = solve(meas.mask)
    if c.pnp_subsets:
        T_sub, _ = jax.vmap(solve)(meas.mask[None] & jnp.asarray(c.subsets))
    else:
        T_sub = jnp.zeros((0, 4, 4), K.dtype)
    return T_all, ok_all, T_sub


def from_pose(c: Setup, T, cov, ok, K, X_o) -> detector.Measurement:
    """The keypoints of pose ``T`` (4, 4) with its covariance ``cov`` (6, 6)
    (:func:`jaxvs.edges.keypoints`) where ``ok``: every keypoint in front of the camera and in
    the image; none where not ``ok``."""
    z, Q = edges.keypoints(T, cov, X_o, K)
    _, depth = detector.project_model(T, X_o, K)
    finite = jnp.all(jnp.isfinite(z), -1) & jnp.all(jnp.isfinite(Q), (-1, -2))
    m = ok & finite & (depth > 1e-3) & camera.in_image(jnp.where(finite[:, None], z, -1.0),
                                                       c.width, c.height)  # fmt: skip
    z = jnp.where(m[:, None], z, 0.0)
    Q = jnp.where(m[:, None, None], Q, jnp.eye(2, dtype=K.dtype))
    return detector.Measurement(z=z, Q=Q, mask=m, frame_ok=jnp.any(m))


def refine_with_network(c: Setup, image, key, dtype, T_first, first_ok):
    """Network, PnP starts and one refinement; ``T_first`` (where ``first_ok``) is the
    first start (and the second stage's window), the full PnP the next. Returns the network's
    measurement, the full PnP's pose and success, the refined pose and its
    :class:`jaxvs.edges.RefineInfo`."""
    K, X_o = consts(c, dtype)
    guess = detector.Prior(T_co=T_first, P=jnp.eye(6, dtype=dtype), ok=first_ok)
    meas_n = from_network(c, image, key, dtype, guess)
    T_pnp, pnp_ok, T_sub = pnp_starts(c, meas_n, K, X_o)
    bad = jnp.asarray(NOT_A_POSE, dtype)
    start0 = jnp.where(first_ok, T_first, T_pnp)
    others = jnp.concatenate([jnp.where(first_ok, T_pnp, bad)[None], T_sub])
    T_ref, info = edges.refine(image, start0, c.edge_model, K, c.refine_cfg, starts=others)
    return meas_n, T_pnp, pnp_ok, T_ref, info


def recorded(st: NetworkDetectorState, info, T_track, tracking) -> NetworkDetectorState:
    """The carry after a refined frame: the next frame, the track, the refinement's outcome."""
    return dataclasses.replace(
        st, frame=st.frame + 1, T_track=T_track, tracking=tracking, refine_ok=info.ok,
        refine_rms=info.rms_px.astype(st.refine_rms.dtype),
    )  # fmt: skip


def measure_active(c: Setup, st: NetworkDetectorState, key, T_co, active):
    """``Detector.measure_active`` of ``refine="none"``: the network's keypoints."""
    image = image_of(c, st, T_co, active)
    meas = from_network(c, image, key, T_co.dtype)
    return dataclasses.replace(st, frame=st.frame + 1), meas


def measure(c: Setup, st: NetworkDetectorState, key, T_co):
    """``Detector.measure`` of ``refine="none"``."""
    return measure_active(c, st, key, T_co, True)


def measure_guided(c: Setup, st: NetworkDetectorState, key, T_co, prior, active):
    """``Detector.measure_guided`` of ``refine="edges"``: the keypoints of the refined pose
    where the refinement is trusted, else the network's."""
    dtype = T_co.dtype
    image = image_of(c, st, T_co, active)
    first = prior.T_co.astype(dtype)
    meas_n, _, _, T_ref, info = refine_with_network(c, image, key, dtype, first, prior.ok)
    K, X_o = consts(c, dtype)
    meas_e = from_pose(c, T_ref, info.cov, info.ok, K, X_o)
    meas = jax.tree.map(lambda a, b: jnp.where(info.ok, a, b), meas_e, meas_n)
    T_track = jnp.where(info.ok, T_ref, st.T_track)
    return recorded(st, info, T_track, st.tracking | info.ok), meas


def measure_refined(c: Setup, st: NetworkDetectorState, key, T_co):
    """``Detector.measure`` of ``refine="edges"``: :func:`measure_guided` without a prior."""
    return measure_guided(c, st, key, T_co, detector.Prior.none(T_co.dtype), True)
