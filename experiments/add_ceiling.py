"""ADD-0.1d ceiling: the pose accuracy that keypoints of a given pixel accuracy allow on the
renders' camera and workspace, per part, before any network (the network's targets in context).

For each part, poses drawn as the training renders' (0.1-0.45 m, the upper hemisphere), exact
keypoint projections plus isotropic Gaussian noise of ``sigma`` px, PnP and ADD(-S)-0.1d as
``jaxvs eval-keypoints`` scores the network (:func:`keypoint_net.evaluate.add_ceiling`), at the
shipped camera (240x320, a RealSense D435 at half resolution) and at full resolution (480x640,
the same field of view: by pinhole scaling it equals 240x320 at half the noise, since the same
poses and noise draws serve both). The shipped weights' measured ADD-0.1d and median keypoint
error (manifest) are drawn beside the 240x320 curves; a second panel keeps the poses 0.1-0.2 m
deep, where the servo ends (``jaxvs.trials``: 0.15 m above the part).
"""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np

from experiments import _common as c
from jaxvs import objects
from keypoint_net import evaluate, render, weights

NAME = "add_ceiling"
SIGMAS_FULL = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
SIGMAS_QUICK = (0.5, 4.0)
RESOLUTIONS = {"240x320": (240, 320), "480x640": (480, 640)}
MEDIAN_PER_SIGMA = 1.1774  # median of |N(0, s^2 I_2)| / s = sqrt(2 ln 2)


def _shipped(name: str) -> dict | None:
    """The shipped weights' measured normal-condition metrics (``None`` without an entry)."""
    entry = weights.manifest().get(name)
    m = (entry or {}).get("metrics", {}).get("normal")
    if not m:
        return None
    return dict(
        add_01d=m["add_01d"],
        kp_err_median_px=m["kp_err_median_px"],
        crop=entry.get("crop"),
        steps=entry.get("steps"),
        device=entry.get("device"),
    )


def _figure(res: dict, sigmas, path: str) -> None:
    """Two panels at 240x320: all poses, and those 0.1-0.2 m deep (the servo's goal, 0.15 m)."""
    plt = c.plt()
    from matplotlib import ticker

    fig, ax = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
    for panel, a in enumerate(ax):
        for name, r in res["parts"].items():
            cur = r["ceiling"]["240x320"]
            y = cur["add_01d"] if panel == 0 else [row[0] for row in cur["by_distance"]["add_01d"]]
            y = np.array([np.nan if v is None else v for v in y], float)
            (line,) = a.plot(sigmas, 100 * y, "o-", label=name)
            shipped = r["shipped"]
            if panel == 0 and shipped:
                s_eq = shipped["kp_err_median_px"] / MEDIAN_PER_SIGMA
                a.plot([s_eq], [100 * shipped["add_01d"]], "x", ms=9, color=line.get_color())
        a.axhline(95, color="k", ls="--", lw=0.8, label="target, normal (95 %)")
        a.axhline(70, color="k", ls=":", lw=0.8, label="target, occluded (70 %)")
        a.set_xscale("log")
        a.xaxis.set_major_locator(ticker.LogLocator(base=2))
        a.xaxis.set_major_formatter(ticker.FormatStrFormatter("%g"))
        a.xaxis.set_minor_locator(ticker.NullLocator())
        a.set_xlabel("keypoint noise sigma (px per axis; median error = 1.18 sigma)")
    lo, hi = res["render_distance_m"]
    ax[0].set_title(f"240x320, all poses ({lo}-{hi} m); x: shipped weights", fontsize=10)
    ax[1].set_title("240x320, poses 0.1-0.2 m deep (the servo's goal is 0.15 m)", fontsize=10)
    ax[0].set_ylabel("ADD(-S)-0.1d (%), exact keypoints + noise, PnP")
    ax[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = c.parser(NAME, __doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=None, help="poses per part and resolution")
    args = p.parse_args(argv)
    sizes, timer = c.start(args)
    sigmas = SIGMAS_QUICK if args.quick else SIGMAS_FULL
    count = args.count or (60 if args.quick else 1000)
    parts = {}
    for name in sizes.objects:
        obj = objects.get(name)
        ceiling = {}
        for res_name, (h, w) in RESOLUTIONS.items():
            cfg = dataclasses.replace(render.DEFAULT, height=h, width=w)
            ceiling[res_name] = evaluate.add_ceiling(obj, cfg, sigmas, count, seed=args.seed)
        parts[name] = dict(ceiling=ceiling, shipped=_shipped(name))
        row = "  ".join(
            f"{k} " + " ".join(f"{100 * x:5.1f}" for x in v["add_01d"]) for k, v in ceiling.items()
        )
        print(f"{name:<10} ADD-0.1d % at sigma {list(sigmas)} px: {row}", flush=True)
    res = dict(
        experiment=NAME,
        seed=args.seed,
        quick=bool(args.quick),
        sigma_px=list(sigmas),
        count=count,
        render_distance_m=list(render.DEFAULT.distance),
        definitions="poses from keypoint_net.render.sample_pose; keypoints = exact projections "
        "+ N(0, sigma^2 I) px, all usable; jaxvs.pnp.solve weighted by sigma^2 I (Huber), ADD-S "
        "for symmetric parts; add_01d = fraction of poses with ADD < 0.1 diameter; the same "
        "poses and unit noise draws for every sigma; by_distance bins the part centre's depth",
        parts=parts,
        figures=["add_ceiling.png"],
    )
    os.makedirs(args.out, exist_ok=True)
    _figure(res, sigmas, os.path.join(args.out, "add_ceiling.png"))
    return c.finish(args.out, "add_ceiling.json", res, timer)


if __name__ == "__main__":
    sys.exit(main())
