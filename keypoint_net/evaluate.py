"""Evaluation on held-out renders: keypoint error, 2D projection, ADD-0.1d of PnP poses, coverage.

Metrics (BOP / LINEMOD definitions, failures counted as misses):

- ``detect_rate``: images with a detected mask; ``kp_ok_rate``: usable keypoints.
- ``kp_err_px``: mean (and median) distance of the usable keypoints to the true projections.
- ``proj2d_5px``: fraction of images whose PnP pose projects the mesh vertices within a mean of
  5 px of their true projections.
- ``add_01d``: fraction of images with ADD (``jaxvs.metrics.add`` over mesh vertices) below 10 %
  of the part's diameter; the pose is ``jaxvs.pnp.solve`` from the keypoints weighted by their
  covariances (Huber-robust), ``info.ok`` False counting as a miss. For a part flagged
  ``symmetric`` (:class:`jaxvs.objects.ObjectModel`) ADD-S (``jaxvs.metrics.add_s``) instead, as
  BOP and LINEMOD score symmetric objects; ``add_metric`` says which (``"add"`` or ``"add-s"``).
- ``coverage95``: fraction of usable keypoints whose true position lies in the 95 % ellipse.
- ``add_01d_by_distance``: ``{"edges_m", "count", "add_01d"}``, ``add_01d`` per depth bin of the
  part's centre (:data:`DISTANCE_BINS`; ``None`` for an empty bin).
- ``isotropic``: the pose scores (``add_01d``, ``proj2d_5px``, ``pnp_ok_rate``,
  ``add_median_mm``) of the same keypoints with one covariance per image, the mean eigenvalue of
  its keypoints' (:func:`isotropic_covariances`): whether the network's per-keypoint weights
  help its PnP poses or hurt them.

:func:`add_ceiling` scores exact keypoints plus Gaussian pixel noise the same way: the ADD-0.1d
that keypoints of a given pixel accuracy allow on a camera and workspace.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _checks, detector, metrics, pnp, xla_options
from keypoint_net import calibrate, voting

__all__ = ["predict", "pose_metrics", "isotropic_covariances", "add_ceiling", "evaluate"]


@functools.partial(jax.jit, static_argnames=("model_cfg", "vote_cfg"))
def _detect(params, images, key, model_cfg, vote_cfg, cov_scale):
    return voting.detect(params, images, key, model_cfg, vote_cfg, cov_scale)


def predict(w, rgb: np.ndarray, batch: int = 8, seed: int = 0, cov_scale=None):
    """Keypoints (numpy :class:`keypoint_net.voting.Keypoints`) of images rgb (N, H, W, 3).

    ``w`` is a :class:`keypoint_net.weights.Weights`; ``cov_scale`` (> 0) overrides its scale.
    The last batch is padded so one compiled shape serves all.

    Raises:
      ValueError: ``rgb`` is not a non-empty batch of images, ``batch`` not an integer >= 1,
        or ``cov_scale`` not a finite number > 0.
    """
    _checks.integer(batch, "batch", 1)
    scale = w.cov_scale if cov_scale is None else cov_scale
    _checks.real(scale, "cov_scale", 0.0, lo_open=True)
    if np.ndim(rgb) != 4 or len(rgb) == 0:
        raise ValueError(f"rgb must be a batch of images (N >= 1, H, W, 3), got {np.shape(rgb)}")
    n = len(rgb)
    outs = []
    key = jax.random.PRNGKey(seed)
    for i in range(0, n, batch):
        x = rgb[i : i + batch]
        pad = batch - len(x)
        if pad:
            x = np.concatenate([x, np.zeros((pad, *x.shape[1:]), x.dtype)])
        k = jax.random.fold_in(key, i)
        r = _detect(w.params, jnp.asarray(x), k, w.model_cfg, w.vote_cfg, jnp.float32(scale))
        m = batch - pad
        outs.append(jax.tree_util.tree_map(lambda a, m=m: np.asarray(a)[:m], r))
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *outs)


@functools.partial(jax.jit, static_argnames=("robust",))
def _solve_all(z, Q, ok, X_o, K, robust="huber"):
    """PnP of each image's keypoints: ``(T (N, 4, 4), ok (N,))``."""

    def one(zi, Qi, oki):
        T, info = pnp.solve(zi, Qi, X_o, K, mask=oki, robust=robust)
        return T, info.ok

    return jax.vmap(one)(z, Q, ok)


def _project(K, T, X):
    p = jnp.einsum("...ij,nj->...ni", T[..., :3, :3], X) + T[..., None, :3, 3]
    z = jnp.maximum(p[..., 2], 1e-6)
    return jnp.stack([K[0, 0] * p[..., 0] / z + K[0, 2], K[1, 1] * p[..., 1] / z + K[1, 2]], -1)


@jax.jit
def _add_s(T, T_true, pts):
    """ADD-S of each pose, one image at a time (all pairwise distances of one image in memory)."""
    return jax.lax.map(lambda a: metrics.add_s(a[0], a[1], pts), (T, T_true))


@xla_options.full_precision
def _pose_errors(uv, cov, ok, T_true, obj, K, n_points: int = 500):
    """Per image: PnP solved, ADD(-S) (m) and mean 2D-projection error (px) of the PnP pose.

    ``uv`` (N, K, 2), ``cov`` (N, K, 2, 2), ``ok`` (N, K); ``T_true`` (N, 4, 4).
    Returns numpy ``(solved (N,) bool, add (N,), proj (N,))``; a failed solve is not solved.
    Products at full float32 precision (a GPU's default, TF32, moves the scores).
    """
    X_o = jnp.asarray(obj.keypoints, jnp.float32)
    Kj = jnp.asarray(K, jnp.float32)
    T, solved = _solve_all(
        jnp.asarray(uv, jnp.float32), jnp.asarray(cov, jnp.float32), jnp.asarray(ok), X_o, Kj
    )
    verts = np.asarray(obj.mesh.vertices, np.float32)
    pts = jnp.asarray(verts[np.linspace(0, len(verts) - 1, min(n_points, len(verts))).astype(int)])
    T_true = jnp.asarray(T_true, jnp.float32)
    add = np.asarray(_add_s(T, T_true, pts) if obj.symmetric else metrics.add(T, T_true, pts))
    proj = np.asarray(
        jnp.mean(jnp.linalg.norm(_project(Kj, T, pts) - _project(Kj, T_true, pts), axis=-1), -1)
    )
    return np.asarray(solved) & np.isfinite(add), add, proj


def _pose_scores(solved, add, proj, obj) -> dict:
    return {
        "add_metric": "add-s" if obj.symmetric else "add",
        "pnp_ok_rate": float(np.mean(solved)),
        "add_01d": float(np.mean(solved & (add < 0.1 * obj.diameter))),
        "proj2d_5px": float(np.mean(solved & (proj < 5.0))),
        "add_median_mm": float(np.median(np.where(solved, add, np.inf)) * 1e3),
    }


DISTANCE_BINS = (0.1, 0.2, 0.3, 0.45)
"""Depth bins (m) of the part's centre for ``by_distance``: the renders' 0.1-0.45 m range, with
the servo's goal (0.15 m above the part, :mod:`jaxvs.trials`) in the first."""


def _centre_depth(T_co, obj) -> np.ndarray:
    T_co = np.asarray(T_co, np.float64)
    return T_co[..., 2, 3] + T_co[..., 2, :3] @ np.asarray(obj.keypoints[-1], np.float64)


def _by_distance(hits, depth, edges) -> dict:
    """ADD-0.1d per depth bin: ``hits`` (S, N) bool over S settings, ``depth`` (N,) m."""
    edges = [float(e) for e in edges]
    which = np.digitize(depth, edges[1:-1])
    bins = range(len(edges) - 1)
    return {
        "edges_m": edges,
        "count": [int(np.sum(which == b)) for b in bins],
        "add_01d": [
            [float(np.mean(h[which == b])) if np.any(which == b) else None for b in bins]
            for h in hits
        ],
    }


def isotropic_covariances(kps) -> np.ndarray:
    """(N, K, 2, 2): each image's keypoints given one covariance, ``s^2 I`` with ``s^2`` the mean
    eigenvalue of its usable keypoints' covariances (:func:`jaxvs.detector.isotropic` per image)."""
    meas = detector.Measurement(
        z=jnp.asarray(kps.uv), Q=jnp.asarray(kps.cov), mask=jnp.asarray(kps.ok),
        frame_ok=jnp.any(jnp.asarray(kps.ok), -1),
    )  # fmt: skip
    return np.asarray(detector.isotropic(meas).Q)


def pose_metrics(kps, T_true, obj, K, n_points: int = 500) -> dict:
    """PnP poses from keypoints ``kps`` and their ADD(-S)-0.1d and 2D-projection accuracies."""
    errs = _pose_errors(kps.uv, kps.cov, kps.ok, T_true, obj, K, n_points)
    return _pose_scores(*errs, obj)


def add_ceiling(
    obj,
    cfg=None,
    sigmas_px=(0.5, 1.0, 2.0, 4.0),
    count: int = 400,
    seed: int = 0,
    distance_bins=DISTANCE_BINS,
) -> dict:
    """The pose accuracy that keypoints of a given pixel accuracy allow on a camera and
    workspace, before any network is trained: what a network's ADD-0.1d should be read against.
    The errors here are independent and Gaussian; a network's are not (one wrong symmetry flip
    moves several keypoints together), so it is a guide rather than a strict bound.

    Poses ``T_co`` are drawn as the renders' (:func:`keypoint_net.render.sample_pose` under
    ``cfg``, default :data:`keypoint_net.render.DEFAULT`: its image size, field of view and
    distance range); the keypoints are the exact projections of ``obj.keypoints`` plus
    ``N(0, sigma^2 I)`` pixel noise, every one usable, and the poses are solved and scored as
    :func:`evaluate` scores the network's (``jaxvs.pnp.solve`` weighted by ``sigma^2 I``,
    Huber-robust; ADD-S for a symmetric part). The same poses and the same unit noise draws
    serve every ``sigma``, so the curve is monotone up to PnP's own failures.

    Args:
      obj: a :class:`jaxvs.objects.ObjectModel`.
      cfg: a :class:`keypoint_net.render.RenderConfig`.
      sigmas_px: noise standard deviations, px per axis (the median keypoint error of isotropic
        Gaussian noise is ``1.18 sigma``), each > 0.
      count: poses.
      distance_bins: edges (m) of the depth bins of ``by_distance``.

    Returns:
      ``{"sigma_px", "add_01d", "proj2d_5px", "add_median_mm"}`` (lists over ``sigmas_px``),
      ``"by_distance": {"edges_m", "count", "add_01d"}`` (``add_01d`` one list over the bins per
      sigma), ``"add_metric"``, ``"diameter_mm"``, ``"K"``, ``"image"`` ``[H, W]``, ``"count"``.

    Raises:
      ValueError: a ``sigma`` that is not positive, or ``count < 1``.
    """
    from keypoint_net import render

    cfg = render.DEFAULT if cfg is None else cfg
    sigmas = [float(s) for s in sigmas_px]
    if not sigmas or min(sigmas) <= 0 or not all(np.isfinite(sigmas)):
        raise ValueError(f"sigmas_px must be positive pixel deviations, got {sigmas_px!r}")
    if int(count) < 1:
        raise ValueError(f"count must be >= 1, got {count!r}")
    rng = np.random.default_rng(seed)
    K = render.camera_matrix(cfg)
    X_o = np.asarray(obj.keypoints, np.float64)
    T_true = np.stack([render.sample_pose(rng, obj, cfg) for _ in range(int(count))])
    p_c = np.einsum("nij,kj->nki", T_true[:, :3, :3], X_o) + T_true[:, None, :3, 3]
    uv = np.stack([K[0, 0] * p_c[..., 0] / p_c[..., 2] + K[0, 2],
                   K[1, 1] * p_c[..., 1] / p_c[..., 2] + K[1, 2]], -1)  # fmt: skip
    unit = rng.standard_normal(uv.shape)
    ok = np.ones(uv.shape[:2], bool)
    out = {"sigma_px": sigmas, "add_01d": [], "proj2d_5px": [], "add_median_mm": []}
    hits = []
    for s in sigmas:
        cov = np.broadcast_to(np.eye(2) * s * s, (*uv.shape[:2], 2, 2))
        solved, add, proj = _pose_errors(uv + s * unit, cov, ok, T_true, obj, K)
        sc = _pose_scores(solved, add, proj, obj)
        for k in ("add_01d", "proj2d_5px", "add_median_mm"):
            out[k].append(sc[k])
        hits.append(solved & (add < 0.1 * obj.diameter))
    out["by_distance"] = _by_distance(hits, _centre_depth(T_true, obj), distance_bins)
    out.update(
        add_metric="add-s" if obj.symmetric else "add",
        diameter_mm=float(obj.diameter * 1e3),
        K=K.tolist(),
        image=[cfg.height, cfg.width],
        count=int(count),
    )
    return out


def evaluate(w, dataset, obj, batch: int = 8, seed: int = 0) -> dict:
    """All metrics of the module docstring for weights ``w`` on ``dataset`` of part ``obj``."""
    kps = predict(w, dataset.rgb, batch, seed)
    truth = dataset.keypoints
    err = np.linalg.norm(kps.uv - truth, axis=-1)
    ok = kps.ok
    res = {
        "n_images": int(len(dataset)),
        "detect_rate": float(np.mean(kps.detected)),
        "kp_ok_rate": float(np.mean(ok)),
        "kp_err_px": float(np.mean(err[ok])) if ok.any() else float("nan"),
        "kp_err_median_px": float(np.median(err[ok])) if ok.any() else float("nan"),
        "coverage95": calibrate.coverage(kps.uv, kps.cov, truth, ok),
        "mean_occlusion": float(np.mean(dataset.occlusion)),
    }
    solved, add, proj = _pose_errors(kps.uv, kps.cov, kps.ok, dataset.T_co, obj, dataset.K)
    res.update(_pose_scores(solved, add, proj, obj))
    hit = solved & (add < 0.1 * obj.diameter)
    bins = _by_distance([hit], _centre_depth(dataset.T_co, obj), DISTANCE_BINS)
    res["add_01d_by_distance"] = {**bins, "add_01d": bins["add_01d"][0]}  # one list over bins
    iso = _pose_errors(kps.uv, isotropic_covariances(kps), kps.ok, dataset.T_co, obj, dataset.K)
    res["isotropic"] = {k: v for k, v in _pose_scores(*iso, obj).items() if k != "add_metric"}
    return res
