"""Fig. 5: one episode on "zigzag" per method: pose error and velocity over time, and the 3D
camera path against the straight line to the desired camera centre (the camera-centre path of
the geodesic PBVS law). The image panels (paper Fig. 5 a-c): the eye-in-hand camera's initial,
desired and final (EKF-PBVS) images, rendered with :class:`keypoint_net.scene.ServoScene` at 640 x
480, with the keypoints' projections at the desired pose (green) and at the shown pose (red)."""

from __future__ import annotations

import math
import os
import sys

import jax
import numpy as np

from experiments import _common as c
from jaxvs import evaluation, metrics, plots

NAME = "fig5_episode"
METHODS = ("ibvs", "pbvs", "ekf")
OBJECT = "zigzag"


def _line_deviation(p, a, b):
    """Largest distance (m) of the points p (T, 3) from the segment a -> b."""
    d = b - a
    s = np.clip(((p - a) @ d) / max(float(d @ d), 1e-12), 0.0, 1.0)
    return float(np.max(np.linalg.norm(p - (a + s[:, None] * d), axis=-1)))


def _image_panels(batch, T_co0, T_cdo, T_final, condition, path):
    """Initial, desired and final camera images with the keypoints drawn; returns ``path``."""
    from jaxvs import objects
    from keypoint_net import render, scene

    cfg = render.RenderConfig(height=480, width=640)
    sc = batch.scenario
    o = sc.occluders
    params = scene.SceneParams(
        *(np.asarray(a[0]) for a in (o.centre, o.half, o.C, o.valid)),
        np.asarray(sc.distractor[0]), condition == "adverse", 0,
    )  # fmt: skip
    X = np.asarray(objects.get(OBJECT).keypoints, float)
    with scene.ServoScene(OBJECT, cfg) as r:
        K = r.K
        shots = [("initial", T_co0, 0), ("desired", T_cdo, 0), ("final (EKF-PBVS)", T_final, 299)]
        images = [(t, r.render(T, f, params), T) for t, T, f in shots]

    def project(T):
        p = X @ T[:3, :3].T + T[:3, 3]
        return p[:, :2] / p[:, 2:] * np.diag(K)[:2] + K[:2, 2]

    plt = c.plt()
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    uv_d = project(T_cdo)
    for a, (title, img, T) in zip(ax, images, strict=True):
        a.imshow(img)
        a.scatter(*uv_d.T, s=18, facecolors="none", edgecolors="lime", label="desired")
        a.scatter(*project(T).T, s=8, c="red", label="at this pose")
        a.set_title(title)
        a.set_xlim(0, cfg.width)
        a.set_ylim(cfg.height, 0)
        a.axis("off")
    ax[0].legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    p = c.parser(NAME, __doc__.splitlines()[0], condition=True)
    args = p.parse_args(argv)
    sizes, timer = c.start(args)
    # A chunk of trials (the first, Table I's first trial of the part in this condition, is the
    # episode shown): the same compiled program as Table I.
    k_batch, key = c.keys(args.seed)
    batch = evaluation.make_batch(k_batch, [OBJECT], [args.condition], c.QUICK_CHUNK)
    T_cdo = np.asarray(batch.scenario.T_cdo[0], float)
    T_co0 = np.asarray(batch.scenario.T_co[0], float)
    examples, out = {}, {}
    for m in METHODS:
        sc, ex = evaluation.run_method(m, batch, key, cfg=sizes.cfg, chunk=sizes.chunk, keep=1)
        examples[m] = ex
        ep = jax.tree.map(lambda x: np.asarray(x)[0], ex)
        n = max(int(ep.steps_run), 1)
        te = np.asarray(metrics.translation_error(ep.T_co[:n], T_cdo)) * 1e3
        re = np.rad2deg(np.asarray(metrics.rotation_error(ep.T_co[:n], T_cdo)))
        centres = c.camera_centres(np.concatenate([ep.T_co[:n], ep.T_co_final[None]]))
        goal = c.camera_centres(T_cdo)
        out[m] = dict(
            success=bool(sc["success"][0]),
            converged=bool(sc["converged"][0]),
            steps=int(sc["steps"][0]),
            seconds_to_stop=float(sc["steps"][0]) * sizes.cfg.dt,
            te_final_mm=float(sc["te"][0]) * 1e3,
            re_final_deg=math.degrees(float(sc["re"][0])),
            lr=float(sc["lr"][0]),
            max_deviation_from_straight_line_mm=1e3 * _line_deviation(centres, centres[0], goal),
            series=dict(
                t_s=(np.arange(n) * sizes.cfg.dt).tolist(),
                te_mm=te.tolist(),
                re_deg=re.tolist(),
                v=np.asarray(ep.v[:n]).tolist(),
            ),
        )
    os.makedirs(args.out, exist_ok=True)
    final = jax.tree.map(lambda x: np.asarray(x)[0], examples["ekf"]).T_co_final
    panels = _image_panels(batch, T_co0, T_cdo, np.asarray(final, float), args.condition,
                           os.path.join(args.out, "fig5_images.png"))  # fmt: skip
    figs = [
        panels,
        plots.episode_errors(
            examples, T_cdo, sizes.cfg.dt, os.path.join(args.out, "fig5_errors.png")
        ),
        plots.trajectories(
            examples, batch.scenario.T_cdo[:1], os.path.join(args.out, "fig5_trajectory.png")
        ),
    ]
    data = dict(
        experiment=NAME,
        object=OBJECT,
        condition=args.condition,
        seed=args.seed,
        sizes=sizes.as_dict(),
        initial_te_mm=1e3 * float(metrics.translation_error(T_co0, T_cdo)),
        initial_re_deg=math.degrees(float(metrics.rotation_error(T_co0, T_cdo))),
        methods=out,
        figures=[os.path.basename(f) for f in figs],
        image_panels="fig5_images.png: initial, desired and final (EKF-PBVS) camera images "
        "rendered by keypoint_net.scene.ServoScene (the episode itself used the synthetic "
        "scene detector)",
        seconds=timer(),
    )
    path = c.write_json(args.out, "fig5.json", data)
    for m, r in out.items():
        print(
            f"{m:<5} success={r['success']} steps={r['steps']} TE={r['te_final_mm']:.2f} mm "
            f"RE={r['re_final_deg']:.2f} deg LR={r['lr']:.3f} "
            f"max dev {r['max_deviation_from_straight_line_mm']:.1f} mm"
        )
    print(f"wrote {path} ({data['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
