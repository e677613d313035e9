"""PnP from the shipped networks' keypoints: does another weighting or outlier rejection help?

Not in the paper. On the held-out renders that ``jaxvs eval-keypoints`` scores (the data seed +
20000, normal condition), the shipped network and voting give keypoints and covariances once;
the poses are then solved four ways and scored as ``eval-keypoints`` scores them
(:func:`keypoint_net.evaluate.pose_metrics`: Huber ``jaxvs.pnp.solve``, ADD(-S)-0.1d and the
2D projection < 5 px):

- ``network``: weighted by the network's calibrated covariances (``eval-keypoints``' own pose);
- ``isotropic``: every keypoint of an image given the same covariance ``s^2 I``, ``s^2`` the mean
  of that image's covariance eigenvalues (the network's scale, none of its relative weights);
- ``ransac``: OpenCV's ``solvePnPRansac`` (EPnP, 200 iterations, ``--ransac-px``) picks the
  inliers, which are then solved as ``network``;
- ``oracle``: only the keypoints within ``--oracle-px`` of the true projection, solved as
  ``network`` (uses the ground truth: an upper bound for any outlier rejection).

If ``oracle`` is far below the ADD ceiling at the same pixel accuracy
(``experiments/add_ceiling.py``), the keypoints that survive any rejection are themselves too
inaccurate, and no PnP choice can rescue the pose: the network has to be better. Beside the
poses: the Spearman correlation of each keypoint's predicted sigma (``sqrt(tr(cov) / 2)``) with
its actual error, over all usable keypoints and within each image (mean over images): what the
covariances know about which keypoints are wrong.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from experiments import _common as c
from keypoint_net import evaluate, pipeline, render, weights

NAME = "pnp_weighting"
VARIANTS = ("network", "isotropic", "ransac", "oracle")


def _spearman(a, b) -> float:
    """Spearman rank correlation of two 1-D samples (ties broken by order)."""
    ra = np.argsort(np.argsort(a)).astype(float)
    rb = np.argsort(np.argsort(b)).astype(float)
    return float(np.corrcoef(ra, rb)[0, 1])


def _spearman_within(sigma, err, ok) -> float:
    """Mean over images (with 3 or more usable keypoints) of the Spearman correlation of the
    keypoints' predicted sigma and actual error: whether the network ranks its keypoints."""
    r = [_spearman(s[m], e[m]) for s, e, m in zip(sigma, err, ok, strict=True) if m.sum() >= 3]
    return float(np.nanmean(r)) if r else float("nan")


def _ransac_inliers(kps, X_o, K, threshold_px: float) -> np.ndarray:
    """(N, K) bool: OpenCV RANSAC's inliers among each image's usable keypoints (none if it fails)."""
    import cv2

    ok = np.asarray(kps.ok)
    uv = np.asarray(kps.uv, np.float64)
    X = np.asarray(X_o, np.float64)
    K = np.asarray(K, np.float64)
    out = np.zeros_like(ok)
    for i in range(len(ok)):
        idx = np.flatnonzero(ok[i])
        if len(idx) < 4:
            continue
        found, _, _, inl = cv2.solvePnPRansac(
            X[idx], uv[i, idx], K, None, reprojectionError=threshold_px, iterationsCount=200,
            flags=cv2.SOLVEPNP_EPNP,
        )  # fmt: skip
        if found and inl is not None and len(inl) >= 4:
            out[i, idx[inl.ravel()]] = True
    return out


def part_result(name: str, count: int, ransac_px: float, oracle_px: float, workers=None) -> dict:
    """The four variants' pose scores on ``count`` held-out normal renders of part ``name``."""
    w = weights.load(name)
    obj = weights.object_model(w, name)
    rc = w.info["render"]
    cfg = render.RenderConfig.from_dict(rc)
    seed = int(w.info.get("data_seed", 0)) + pipeline.EVAL_OFFSET
    ds = pipeline.dataset(name, seed, count, cfg, occlude=False, workers=workers, progress=False)
    kps = evaluate.predict(w, ds.rgb)
    err = np.linalg.norm(np.asarray(kps.uv) - ds.keypoints, axis=-1)
    ok = np.asarray(kps.ok)
    variants = {
        "network": kps,
        "isotropic": kps._replace(cov=evaluate.isotropic_covariances(kps)),
        "ransac": kps._replace(ok=ok & _ransac_inliers(kps, obj.keypoints, ds.K, ransac_px)),
        "oracle": kps._replace(ok=ok & (err < oracle_px)),
    }
    sigma = np.sqrt(0.5 * np.trace(np.asarray(kps.cov), axis1=-2, axis2=-1))
    scores = {k: evaluate.pose_metrics(v, ds.T_co, obj, ds.K) for k, v in variants.items()}
    for k, v in variants.items():
        used = np.asarray(v.ok)
        scores[k]["keypoints_used"] = float(used.mean())
        scores[k]["kp_err_median_px"] = float(np.median(err[used])) if used.any() else None
    return dict(
        n_images=int(count),
        eval_seed=seed,
        kp_err_median_px=float(np.median(err[ok])),
        kp_over_10px=float(np.mean(err[ok] > 10.0)),
        error_sigma_spearman=_spearman(sigma[ok], err[ok]),
        error_sigma_spearman_within_image=_spearman_within(sigma, err, ok),
        weights_sha256=c.weights_sha256(name),
        variants=scores,
    )


def _figure(res: dict, path: str) -> None:
    plt = c.plt()
    names = list(res["parts"])
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    width = 0.8 / len(VARIANTS)
    for j, v in enumerate(VARIANTS):
        x = np.arange(len(names)) + (j - (len(VARIANTS) - 1) / 2) * width
        for a, key, scale in ((ax[0], "add_median_mm", 1.0), (ax[1], "proj2d_5px", 100.0)):
            y = [scale * res["parts"][n]["variants"][v][key] for n in names]
            a.bar(x, y, width, label=v)
    for a, label in ((ax[0], "median ADD(-S) (mm)"), (ax[1], "2D projection < 5 px (%)")):
        a.set_xticks(np.arange(len(names)), names)
        a.set_ylabel(label)
    ax[0].set_yscale("log")
    ax[1].legend(fontsize=8)
    fig.suptitle("PnP from the shipped networks' keypoints, held-out normal renders", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = c.parser(NAME, __doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=None, help="held-out renders per part")
    p.add_argument("--ransac-px", type=float, default=6.0, help="RANSAC inlier threshold, px")
    p.add_argument("--oracle-px", type=float, default=10.0, help="oracle's keypoint error cap, px")
    p.add_argument("--workers", type=int, default=None, help="render processes")
    args = p.parse_args(argv)
    sizes, timer = c.start(args)
    count = args.count or (12 if args.quick else 150)
    parts = {}
    for name in sizes.objects:
        r = part_result(name, count, args.ransac_px, args.oracle_px, args.workers)
        parts[name] = r
        row = "  ".join(
            f"{k} {v['add_median_mm']:6.1f} mm / {100 * v['proj2d_5px']:4.1f} %"
            for k, v in r["variants"].items()
        )
        print(f"{name:<10} median ADD / proj<5px: {row}", flush=True)
    res = dict(
        experiment=NAME,
        quick=bool(args.quick),
        count=count,
        ransac_px=args.ransac_px,
        oracle_px=args.oracle_px,
        definitions=__doc__.split("\n\n", 2)[1],
        parts=parts,
        figures=["pnp_weighting.png"],
    )
    os.makedirs(args.out, exist_ok=True)
    _figure(res, os.path.join(args.out, "pnp_weighting.png"))
    return c.finish(args.out, "pnp_weighting.json", res, timer)


if __name__ == "__main__":
    sys.exit(main())
