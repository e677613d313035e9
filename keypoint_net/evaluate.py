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
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import metrics, pnp
from keypoint_net import calibrate, voting

__all__ = ["predict", "pose_metrics", "evaluate"]


@functools.partial(jax.jit, static_argnames=("model_cfg", "vote_cfg"))
def _detect(params, images, key, model_cfg, vote_cfg, cov_scale):
    return voting.detect(params, images, key, model_cfg, vote_cfg, cov_scale)


def predict(w, rgb: np.ndarray, batch: int = 8, seed: int = 0, cov_scale=None):
    """Keypoints (numpy :class:`keypoint_net.voting.Keypoints`) of images rgb (N, H, W, 3).

    ``w`` is a :class:`keypoint_net.weights.Weights`; ``cov_scale`` overrides its scale.
    The last batch is padded so one compiled shape serves all.
    """
    scale = w.cov_scale if cov_scale is None else cov_scale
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


@jax.jit
def _solve_all(z, Q, ok, X_o, K):
    def one(zi, Qi, oki):
        T, info = pnp.solve(zi, Qi, X_o, K, mask=oki, robust="huber")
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


def pose_metrics(kps, T_true, obj, K, n_points: int = 500) -> dict:
    """PnP poses from keypoints ``kps`` and their ADD(-S)-0.1d and 2D-projection accuracies."""
    X_o = jnp.asarray(obj.keypoints, jnp.float32)
    Kj = jnp.asarray(K, jnp.float32)
    T, ok = _solve_all(
        jnp.asarray(kps.uv), jnp.asarray(kps.cov), jnp.asarray(kps.ok), X_o, Kj
    )  # fmt: skip
    verts = np.asarray(obj.mesh.vertices, np.float32)
    pts = jnp.asarray(verts[np.linspace(0, len(verts) - 1, min(n_points, len(verts))).astype(int)])
    T_true = jnp.asarray(T_true, jnp.float32)
    add = np.asarray(_add_s(T, T_true, pts) if obj.symmetric else metrics.add(T, T_true, pts))
    proj = np.asarray(
        jnp.mean(jnp.linalg.norm(_project(Kj, T, pts) - _project(Kj, T_true, pts), axis=-1), -1)
    )
    ok = np.asarray(ok) & np.isfinite(add)
    return {
        "add_metric": "add-s" if obj.symmetric else "add",
        "pnp_ok_rate": float(np.mean(ok)),
        "add_01d": float(np.mean(ok & (add < 0.1 * obj.diameter))),
        "proj2d_5px": float(np.mean(ok & (proj < 5.0))),
        "add_median_mm": float(np.median(np.where(ok, add, np.inf)) * 1e3),
    }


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
    res.update(pose_metrics(kps, dataset.T_co, obj, dataset.K))
    return res
