"""The second stage: keypoints from a zoom-in crop around the part, mapped back to the image.

A full-frame network sees a part 29-157 px across at 320x240 and must cover that whole scale
range; the second stage sees a :mod:`keypoint_net.crop` window in which the part's image
diameter always covers the share ``fill`` of the crop (PVNet's, CosyPose's and GDR-Net's
zoom-in). The window comes from what the caller already believes about the part: a filter's
prediction (:func:`windows_from_poses`: its projected centre and radius) or, at the start and
after a loss, the first stage's detection (:func:`stage1_windows`: PnP on the full-frame
network's keypoints, else the keypoints' spread). The crop's keypoints and covariances are mapped
back to the camera image (``L cov L^T``, :func:`keypoint_net.crop.to_image`).

A second-stage weights file is an ordinary :mod:`keypoint_net.weights` file whose ``info`` holds
``"zoom"`` (the :class:`keypoint_net.crop.CropConfig` and the training jitter): its ``K`` and
``image_size`` are the camera image's, the network's input is the crop.

The part's window is the sphere of radius ``diameter / 2`` about its bounding-box centre (its
last model keypoint, :class:`jaxvs.objects.ObjectModel`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _checks
from keypoint_net import calibrate, voting
from keypoint_net import crop as _crop

__all__ = [
    "is_zoom",
    "crop_config",
    "part_sphere",
    "true_windows",
    "windows_from_poses",
    "perturbed_poses",
    "first_stage",
    "stage1_windows",
    "detect",
    "predict",
    "errors",
    "evaluate",
]


def is_zoom(w) -> bool:
    """Whether weights ``w`` (:class:`keypoint_net.weights.Weights`) are a second stage."""
    return isinstance(w.info, dict) and isinstance(w.info.get("zoom"), dict)


def crop_config(w) -> _crop.CropConfig:
    """The :class:`keypoint_net.crop.CropConfig` second-stage weights ``w`` were trained with.

    Raises:
      ValueError: ``w`` is not a second stage (:func:`is_zoom`).
    """
    if not is_zoom(w):
        raise ValueError("these weights are a full-frame network, not a second stage (no 'zoom')")
    return _crop.CropConfig(**w.info["zoom"]["crop"])


def part_sphere(obj) -> tuple[np.ndarray, float]:
    """``(centre_o (3,), radius_o)`` of the part's window sphere, object frame, m."""
    return np.asarray(obj.keypoints[-1], np.float64), 0.5 * float(obj.diameter)


def _windows(T_co, obj, K, cfg: _crop.CropConfig) -> _crop.Crop:
    c_o, r_o = part_sphere(obj)
    T = jnp.asarray(T_co, jnp.float32)
    Kj = jnp.asarray(K, jnp.float32)
    c = jnp.asarray(c_o, jnp.float32)
    return jax.vmap(lambda t: _crop.from_pose(t, c, jnp.float32(r_o), Kj, cfg))(T)


def true_windows(T_co, obj, K) -> tuple[np.ndarray, np.ndarray]:
    """Each render's true window: ``(centre (N, 2) px, radius (N,) px)`` of the part at poses
    ``T_co`` (N, 4, 4) seen through ``K`` (3, 3) (:func:`keypoint_net.crop.from_pose`, before
    the crop's ``fill``); what :func:`keypoint_net.train.train` jitters with ``zoom``."""
    c_o, r_o = part_sphere(obj)
    T = np.asarray(T_co, np.float64)
    K = np.asarray(K, np.float64)
    p = np.einsum("nij,j->ni", T[:, :3, :3], c_o) + T[:, :3, 3]
    z = np.maximum(p[:, 2], 1e-3)
    uv = np.stack([K[0, 0] * p[:, 0] / z + K[0, 1] * p[:, 1] / z + K[0, 2],
                   K[1, 1] * p[:, 1] / z + K[1, 2]], -1)  # fmt: skip
    return uv.astype(np.float32), (0.5 * (K[0, 0] + K[1, 1]) * r_o / z).astype(np.float32)


def windows_from_poses(T_co, obj, K, cfg: _crop.CropConfig) -> _crop.Crop:
    """The crops (batched :class:`keypoint_net.crop.Crop`) of the part at poses ``T_co``
    (N, 4, 4): a filter's predictions, say."""
    return _windows(T_co, obj, K, cfg)


def perturbed_poses(key, T_co, sigma_t: float = 0.005, sigma_r: float = 0.05) -> np.ndarray:
    """``T_co`` (N, 4, 4) moved by ``N(0, sigma_t^2)`` m per axis and turned by ``N(0,
    sigma_r^2)`` rad per axis (left perturbation): a tracking filter's predictions."""
    from jaxvs import so3

    T = jnp.asarray(T_co, jnp.float32)
    k_t, k_r = jax.random.split(key)
    dt = sigma_t * jax.random.normal(k_t, (T.shape[0], 3), T.dtype)
    dr = sigma_r * jax.random.normal(k_r, (T.shape[0], 3), T.dtype)
    C = (jax.vmap(so3.exp)(dr) @ T[:, :3, :3]).astype(T.dtype)
    out = T.at[:, :3, :3].set(C).at[:, :3, 3].add(dt)
    return np.asarray(out)


def first_stage(w1, rgb, batch: int = 8):
    """The full-frame network ``w1`` on camera images ``rgb`` (N, H, W, 3) uint8, area-averaged
    to ``w1``'s size (``H`` an integer multiple of it): numpy
    :class:`keypoint_net.voting.Keypoints` in the camera image's pixels, and that image's ``K``
    (3, 3) (:func:`keypoint_net.closed_loop.controller_K` of the weights').

    Raises:
      ValueError: ``rgb`` is not a multiple of the weights' image size.
    """
    from keypoint_net import evaluate

    rgb = np.asarray(rgb)
    H, W = w1.image_size
    s = rgb.shape[1] // H
    if s < 1 or rgb.shape[1:3] != (s * H, s * W):
        raise ValueError(f"rgb must be {w1.image_size} or an integer multiple, got {rgb.shape}")
    small = rgb if s == 1 else rgb.reshape(-1, H, s, W, s, 3).mean((2, 4)).round()
    kps = evaluate.predict(w1, small.astype(np.uint8), batch)
    uv, cov = voting.upscale(kps.uv, kps.cov, float(s))
    K = np.asarray(w1.K, np.float64) * np.array([[s, 1, s], [1, s, s], [1, 1, 1]])
    K[0, 2] += 0.5 * (s - 1)
    K[1, 2] += 0.5 * (s - 1)
    return kps._replace(uv=uv, cov=cov), K


def stage1_windows(w1, rgb, obj, cfg: _crop.CropConfig, batch: int = 8, first=None) -> _crop.Crop:
    """The crops the first stage gives: the full-frame network ``w1`` on ``rgb`` (N, H, W, 3)
    uint8 (:func:`first_stage`), a Cauchy-robust PnP on its keypoints (one covariance per
    image, :func:`keypoint_net.evaluate.isotropic_covariances`), the window at that pose;
    where PnP fails, the keypoints' own window (:func:`keypoint_net.crop.from_keypoints`).

    ``first``: :func:`first_stage`'s result for these images, where the caller has it.

    Raises:
      ValueError: ``rgb`` is not a multiple of the weights' image size.
    """
    from keypoint_net import evaluate

    kps, K = first_stage(w1, rgb, batch) if first is None else first
    uv, cov = kps.uv, evaluate.isotropic_covariances(kps)  # as the rendered loop solves it
    X_o = jnp.asarray(obj.keypoints, jnp.float32)
    T, solved = evaluate._solve_all(jnp.asarray(uv, jnp.float32), jnp.asarray(cov, jnp.float32),
                                    jnp.asarray(kps.ok), X_o, jnp.asarray(K, jnp.float32),
                                    robust="cauchy")  # fmt: skip
    by_pose = _windows(T, obj, K, cfg)
    by_kp = jax.vmap(lambda z, m: _crop.from_keypoints(z, m, cfg))(
        jnp.asarray(uv, jnp.float32), jnp.asarray(kps.ok)
    )
    use = jnp.asarray(solved) & by_pose.ok
    A = jnp.where(use[:, None, None], by_pose.A, by_kp.A)
    return _crop.Crop(A=A, ok=use | by_kp.ok)


@functools.partial(jax.jit, static_argnames=("model_cfg", "vote_cfg", "crop_cfg"))
def _detect(params, images, A, ok, key, model_cfg, vote_cfg, crop_cfg, cov_scale):
    def one(img, a, o, k):
        win = _crop.Crop(A=a, ok=o)
        x = _crop.sample(img, win, crop_cfg)
        kp = voting.detect(params, x, k, model_cfg, vote_cfg, cov_scale)
        uv, cov = _crop.to_image(kp.uv, kp.cov, win)
        good = kp.ok & o & jnp.all(jnp.isfinite(uv), -1)
        uv = jnp.where(good[:, None], uv, 0.0)
        cov = jnp.where(good[:, None, None], cov, kp.cov)
        return kp._replace(uv=uv, cov=cov, ok=good, detected=kp.detected & o)

    keys = jax.random.split(key, images.shape[0])
    return jax.vmap(one)(images, A, ok, keys)


def detect(w, image, win: _crop.Crop, key, cov_scale=None) -> voting.Keypoints:
    """Second-stage keypoints of one camera ``image`` (H, W, 3) uint8 in the window ``win``:
    :class:`keypoint_net.voting.Keypoints` in the image's pixels (``ok`` False everywhere where
    ``win.ok`` is False). Jittable in ``image``, ``win`` and ``key``."""
    scale = w.cov_scale if cov_scale is None else cov_scale
    out = _detect(w.params, jnp.asarray(image)[None], win.A[None], jnp.asarray(win.ok)[None],
                  key, w.model_cfg, w.vote_cfg, crop_config(w), jnp.float32(scale))  # fmt: skip
    return jax.tree_util.tree_map(lambda a: a[0], out)


def predict(w, rgb, wins: _crop.Crop, batch: int = 8, seed: int = 0, cov_scale=None):
    """Second-stage keypoints (numpy :class:`keypoint_net.voting.Keypoints`, image pixels) of
    images ``rgb`` (N, H, W, 3) uint8 in windows ``wins`` (batched, N). The last batch is padded
    so one compiled shape serves all.

    Raises:
      ValueError: ``w`` is not a second stage, ``rgb`` not a batch of images, ``wins`` not N.
    """
    cfg = crop_config(w)
    _checks.integer(batch, "batch", 1)
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or len(rgb) == 0 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (N >= 1, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    A, ok = np.asarray(wins.A, np.float32), np.asarray(wins.ok, bool)
    if A.shape != (len(rgb), 2, 3) or ok.shape != (len(rgb),):
        raise ValueError(f"wins must hold {len(rgb)} windows, got A {A.shape}, ok {ok.shape}")
    scale = jnp.float32(w.cov_scale if cov_scale is None else cov_scale)
    key = jax.random.PRNGKey(seed)
    outs = []
    for i in range(0, len(rgb), batch):
        sl = slice(i, i + batch)
        x, a, o = rgb[sl], A[sl], ok[sl]
        pad = batch - len(x)
        if pad:
            x = np.concatenate([x, np.zeros((pad, *x.shape[1:]), x.dtype)])
            a = np.concatenate([a, np.repeat(a[:1], pad, 0)])
            o = np.concatenate([o, np.zeros(pad, bool)])
        r = _detect(w.params, jnp.asarray(x), jnp.asarray(a), jnp.asarray(o),
                    jax.random.fold_in(key, i), w.model_cfg, w.vote_cfg, cfg, scale)  # fmt: skip
        m = batch - pad
        outs.append(jax.tree_util.tree_map(lambda v, m=m: np.asarray(v)[:m], r))
    return jax.tree_util.tree_map(lambda *v: np.concatenate(v), *outs)


def errors(kps, truth) -> dict:
    """Keypoint-error figures of ``kps`` against the true keypoints ``truth`` (N, K, 2) px:
    ``median_px``, ``p90_px`` and ``mean_px`` over the usable keypoints, ``gross_rate`` (the share
    of usable keypoints more than 10 px off in images whose median is under 2 px: the wrong tooth
    or cell), ``coverage95`` (true keypoints inside their 95 % ellipse), ``ok_rate``."""
    err = np.linalg.norm(np.asarray(kps.uv) - np.asarray(truth), axis=-1)
    ok = np.asarray(kps.ok)
    if not ok.any():
        nan = float("nan")
        return dict(median_px=nan, p90_px=nan, mean_px=nan, gross_rate=nan, coverage95=nan,
                    ok_rate=0.0)  # fmt: skip
    med_img = np.array(
        [np.median(e[o]) if o.any() else np.inf for e, o in zip(err, ok, strict=True)]
    )
    gross = ok & (err > 10.0) & (med_img < 2.0)[:, None]
    return dict(
        median_px=float(np.median(err[ok])),
        p90_px=float(np.percentile(err[ok], 90)),
        mean_px=float(np.mean(err[ok])),
        gross_rate=float(np.sum(gross) / np.sum(ok)),
        coverage95=float(calibrate.coverage(kps.uv, kps.cov, truth, ok)),
        ok_rate=float(np.mean(ok)),
    )


def evaluate(w, dataset, obj, stage1=None, seed: int = 0, sigma_t=0.005, sigma_r=0.05) -> dict:
    """Second-stage figures (:func:`errors`) of weights ``w`` on ``dataset`` (a
    :class:`keypoint_net.data.Dataset` of camera-size renders of part ``obj``), per window
    source: ``"prior"``, a tracking filter's prediction (:func:`perturbed_poses`, ``sigma_t``
    m and ``sigma_r`` rad); ``"stage1"`` (with the full-frame weights ``stage1``), the first
    stage's detection (:func:`stage1_windows`); and ``"true"``, the unperturbed window. With
    ``stage1``, ``"first_stage"`` holds the full-frame network's own figures on the same
    images, for comparison."""
    cfg = crop_config(w)
    key = jax.random.PRNGKey(seed)
    out = {"n_images": int(len(dataset))}
    sources = {
        "true": windows_from_poses(dataset.T_co, obj, dataset.K, cfg),
        "prior": windows_from_poses(
            perturbed_poses(key, dataset.T_co, sigma_t, sigma_r), obj, dataset.K, cfg
        ),
    }
    if stage1 is not None:
        first = first_stage(stage1, dataset.rgb)  # once: its figures and its windows
        sources["stage1"] = stage1_windows(stage1, dataset.rgb, obj, cfg, first=first)
        out["first_stage"] = errors(first[0], dataset.keypoints)
    for name, wins in sources.items():
        kps = predict(w, dataset.rgb, wins, seed=seed)
        out[name] = errors(kps, dataset.keypoints)
    out["prior_sigma"] = {"t_m": float(sigma_t), "r_rad": float(sigma_r)}
    return out
