"""Table I with the synthetic measurement model: SR (Wilson 95 % CI), TE, RE, LR (successes
only) for IBVS, PBVS and EKF-PBVS, normal and adverse, side by side with the paper's numbers.

``--detector network`` runs the same trials in the rendered closed loop
(:mod:`keypoint_net.closed_loop`: every frame rendered with MuJoCo, keypoints and covariances
from the shipped network) and writes ``table1_network.json``; ``--trials`` and ``--steps``
shrink it (each frame of each trial is a render and a network pass).
"""

from __future__ import annotations

import dataclasses
import math
import sys

import jax
import numpy as np

from experiments import _common as c
from jaxvs import evaluation

NAME = "table1_synthetic"
METHODS = ("ibvs", "pbvs", "ekf")
LABELS = {"ibvs": "IBVS", "pbvs": "PBVS", "ekf": "EKF-PBVS"}


def _fmt(mean, std, scale=1.0):
    return "n/a" if mean is None else f"{mean * scale:.2f} ± {std * scale:.2f}"


def format_side_by_side(summary) -> str:
    lines = [
        f"{'cond':<8} {'method':<9} | {'SR % [95% CI]':<20} {'TE mm':<14} {'RE deg':<13} "
        f"{'LR':<12} | paper: {'SR %':<6} {'TE mm':<12} {'RE deg':<12} {'LR':<11}"
    ]
    for cond, res in summary["results"].items():
        for m, s in res.items():
            sr = (
                "n/a"
                if s["sr"] is None
                else f"{100 * s['sr']:5.1f} [{100 * s['sr_ci'][0]:4.1f}, {100 * s['sr_ci'][1]:4.1f}]"
            )
            p = c.PAPER_TABLE1[cond][m]
            lines.append(
                f"{cond:<8} {LABELS[m]:<9} | {sr:<20} {_fmt(s['te_mean'], s['te_std'], 1e3):<14} "
                f"{_fmt(s['re_mean'], s['re_std'], 180 / math.pi):<13} "
                f"{_fmt(s['lr_mean'], s['lr_std']):<12} | {100 * p['sr']:<12.1f} "
                f"{_fmt(*p['te_mm']):<12} {_fmt(*p['re_deg']):<12} {_fmt(*p['lr']):<11}"
            )
    return "\n".join(lines)


def _figure(summary, path, label="jaxvs (synthetic)"):
    plt = c.plt()
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for j, cond in enumerate(summary["results"]):
        res = summary["results"][cond]
        x = np.arange(len(res))
        ours = [100 * res[m]["sr"] for m in res]
        lo = [100 * (res[m]["sr"] - res[m]["sr_ci"][0]) for m in res]
        hi = [100 * (res[m]["sr_ci"][1] - res[m]["sr"]) for m in res]
        paper = [100 * c.PAPER_TABLE1[cond][m]["sr"] for m in res]
        ax[j].bar(x - 0.2, ours, 0.4, yerr=[lo, hi], capsize=3, label=label)
        ax[j].bar(x + 0.2, paper, 0.4, label="paper (real robot)")
        ax[j].set_xticks(x, [LABELS[m] for m in res])
        ax[j].set_title(f"{cond}: success rate (95 % CI)")
        ax[j].set_ylim(0, 105)
    ax[0].set_ylabel("SR (%)")
    ax[0].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = c.parser(NAME, __doc__.splitlines()[0])
    p.add_argument("--detector", choices=["synthetic", "network"], default="synthetic")
    p.add_argument("--trials", type=int, default=None, help="override trials per condition")
    p.add_argument("--steps", type=int, default=None, help="override the episode length")
    p.add_argument("--render-workers", type=int, default=1, help="--detector network only")
    args = p.parse_args(argv)
    sizes, timer = c.start(args)
    if args.trials is not None:
        sizes.trials = args.trials
    if args.steps is not None:
        sizes.cfg = dataclasses.replace(sizes.cfg, steps=args.steps)
    kw, detector = {}, "synthetic (jaxvs.detector.scene_detector; rates NORMAL / ADVERSE)"
    if args.detector == "network":
        from keypoint_net import closed_loop, weights

        dets, K = closed_loop.detectors(sizes.objects, workers=args.render_workers)
        kw = dict(K=K, detectors=dets)
        detector = "network (keypoint_net.closed_loop: MuJoCo renders, shipped weights: " + (
            ", ".join(f"{o} {weights.load(o).info.get('steps')} steps" for o in sizes.objects) + ")"
        )
    summary, scores, _, batch = evaluation.evaluate(
        jax.random.PRNGKey(args.seed),
        sizes.objects,
        list(METHODS),
        list(c.CONDITIONS),
        sizes.trials,
        cfg=sizes.cfg,
        chunk=sizes.chunk,
        **kw,
    )
    if args.detector == "network":
        closed_loop.close_pools()
    summary.update(
        experiment=NAME,
        detector=detector,
        world="free",
        seed=args.seed,
        sizes=sizes.as_dict(),
        paper=c.PAPER_TABLE1,
        seconds=timer(),
        note="SR with its Wilson 95 % interval; TE (m), RE (rad), LR mean and std over the "
        "successful trials only. The paper's numbers are real-robot runs with PVNet keypoints.",
    )
    print(format_side_by_side(summary))
    print(evaluation.format_table(summary))
    name = "table1.json" if args.detector == "synthetic" else "table1_network.json"
    path = c.write_json(args.out, name, summary)
    _figure(summary, path.replace(".json", "_sr.png"), f"jaxvs ({args.detector})")
    print(f"wrote {path} ({summary['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
