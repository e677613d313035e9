"""Fig. 6: the 3D camera paths of IBVS, PBVS and EKF-PBVS on the paper's four parts (cat, gear,
pipe, connector), each on Table I's first trial of that part in the condition, with the straight
line to the desired camera centre (the path of the geodesic PBVS law) and, per method, the path
length ratio (LR) and the path's largest distance from that line. The synthetic keypoint model,
as in Table I; the same compiled program as Fig. 5 and Table I."""

from __future__ import annotations

import os
import sys

import jax
import numpy as np

from experiments import _common as c
from experiments.fig5_episode import _line_deviation
from jaxvs import evaluation

NAME = "fig6_trajectories"
METHODS = ("ibvs", "pbvs", "ekf")
LABELS = {"ibvs": "IBVS", "pbvs": "PBVS", "ekf": "EKF-PBVS (ours)"}
PARTS = ("cat", "gear", "pipe", "connector")  # the paper's Fig. 6 a-d


def _episode_paths(part, condition, key, k_batch, sizes) -> tuple[dict, np.ndarray]:
    """Each method's camera-centre path (T, 3) on the part's first trial and its figures, and
    the desired camera centre (3,)."""
    # A chunk of trials whose first is Table I's first trial of this part and condition.
    batch = evaluation.make_batch(k_batch, [part], [condition], c.QUICK_CHUNK)
    goal = c.camera_centres(np.asarray(batch.scenario.T_cdo[0], float))
    out = {}
    for m in METHODS:
        sc, ex = evaluation.run_method(m, batch, key, cfg=sizes.cfg, chunk=sizes.chunk, keep=1)
        ep = jax.tree.map(lambda x: np.asarray(x)[0], ex)
        n = max(int(ep.steps_run), 1)
        path = c.camera_centres(np.concatenate([ep.T_co[:n], ep.T_co_final[None]]))
        out[m] = dict(
            path=path,
            success=bool(sc["success"][0]),
            converged=bool(sc["converged"][0]),
            steps=int(sc["steps"][0]),
            lr=float(sc["lr"][0]),
            te_final_mm=1e3 * float(sc["te"][0]),
            max_deviation_from_straight_line_mm=1e3 * _line_deviation(path, path[0], goal),
        )
    return out, goal


def _figure(results, goals, condition, path) -> str:
    plt = c.plt()
    fig = plt.figure(figsize=(4.6 * len(results), 5.0))
    colours = {"ibvs": "tab:red", "pbvs": "tab:blue", "ekf": "tab:green"}
    for i, (part, runs) in enumerate(results.items()):
        ax = fig.add_subplot(1, len(results), i + 1, projection="3d")
        start = runs[METHODS[0]]["path"][0]
        goal = goals[part]
        ax.plot(*np.stack([start, goal]).T, "k--", lw=1.0, label="straight line (geodesic PBVS)")
        for m in METHODS:
            r = runs[m]
            ax.plot(*r["path"].T, color=colours[m], lw=1.4,
                    label=f"{LABELS[m]} (LR {r['lr']:.2f})")  # fmt: skip
        ax.scatter(*start, color="k", marker="o", s=25, label="initial camera centre")
        ax.scatter(*goal, color="k", marker="*", s=90, label="desired camera centre")
        ax.scatter(0, 0, 0, color="0.4", marker="s", s=25, label="part (object origin)")
        ax.set_title(f'"{part}"', fontsize=11)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(
        f"Camera paths in the object frame, {condition} condition, Table I's first trial of each "
        "part (synthetic keypoints)"
    )
    fig.subplots_adjust(left=0.02, right=0.98, top=0.88, bottom=0.04, wspace=0.1)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    p = c.parser(NAME, __doc__.splitlines()[0], condition=True)
    args = p.parse_args(argv)
    sizes, timer = c.start(args)
    k_batch, key = c.keys(args.seed)
    results, goals = {}, {}
    for part in PARTS:
        results[part], goals[part] = _episode_paths(part, args.condition, key, k_batch, sizes)
    os.makedirs(args.out, exist_ok=True)
    figure = _figure(results, goals, args.condition, os.path.join(args.out, "fig6.png"))
    data = dict(
        experiment=NAME,
        condition=args.condition,
        seed=args.seed,
        sizes=sizes.as_dict(),
        parts={
            part: {m: {k: v for k, v in r.items() if k != "path"} for m, r in runs.items()}
            for part, runs in results.items()
        },
        figures=[os.path.basename(figure)],
        note="lr: camera-centre path length over the straight line from start to the desired "
        "centre; max_deviation_from_straight_line_mm: the path's largest distance from that line",
        seconds=timer(),
    )
    out = c.write_json(args.out, "fig6.json", data)
    for part, runs in data["parts"].items():
        print(
            f"{part:<10} "
            + "  ".join(
                f"{m} LR {r['lr']:.3f} dev {r['max_deviation_from_straight_line_mm']:.1f} mm"
                f"{'' if r['success'] else ' (failed)'}"
                for m, r in runs.items()
            )
        )
    print(f"wrote {out} ({data['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
