"""Teach-by-showing: servoing to what the controller's own perception makes of images taken at the
desired pose (``EpisodeConfig(desired="taught")``) instead of to the given desired pose (the
paper's protocol). Not in the paper.

A detector whose error repeats at the same view (a network's bias) leaves a servo that targets
the given pose off by that bias, however long it averages; a servo that targets the taught pose
converges to where the current image is the desired one, where the same bias gives the same
estimate. The experiment runs Table I's trials and run keys with IBVS, PBVS and EKF-PBVS,
``given`` against ``taught``, under two synthetic detectors
(:class:`jaxvs.evaluation.SceneDetector`):

- ``white``: Table I's (noise new in every frame): teaching can only add the error of its own
  ``teach_frames`` images;
- ``persistent_8px``: noise of ``sigma_px`` 8 (640x480 px; about a shipped network's error, 4 px
  at its 320x240) with the same offset of each keypoint in every frame of an episode, whatever
  the view.

The persistent model holds each keypoint's offset fixed over all views, so teaching cancels it
completely: an upper bound. A network's error changes as the view does, and only the rendered
loop measures how much teaching recovers there (``jaxvs evaluate --detector network --desired
taught``; docs/keypoint-network.md, "Teach-by-showing"). Success is judged against the given desired pose throughout. Each run is
made with the paper's stop (5 mm/s) and a tight one (``--v-tol-lin`` 1 mm/s, twice the steps),
since the paper's stop alone leaves up to about 5 mm, which hides what the target's error is.

Table I's sampler puts the desired camera 15 cm above the part +-5 cm per axis, which leaves
some keypoints outside the image at a few desired poses. Nobody teaches from such a view, and a
taught target there is poor, so each entry also reports the trials whose desired view shows every
keypoint (``whole_view``).
"""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np

from experiments import _common as c
from experiments.keypoint_noise import with_noise
from jaxvs import evaluation, metrics

NAME = "teach_by_showing"
METHODS = ("ibvs", "pbvs", "ekf")
LABELS = {"ibvs": "IBVS", "pbvs": "PBVS", "ekf": "EKF-PBVS"}
DESIRED = ("given", "taught")
DETECTORS = {  # name: (persistent fraction, sigma_px override or None for Table I's)
    "white": (0.0, None),
    "persistent_8px": (1.0, 8.0),
}
STOPS = {"paper": None, "tight": 0.001}  # v_tol_lin, m/s (None: jaxvs.metrics.V_TOL_LIN)
# --quick (the test suite): one detector, one stop, EKF-PBVS: two compiled programs.
QUICK = dict(methods=("ekf",), detectors=("persistent_8px",), stops=("tight",))


def _stop_cfg(cfg, v_tol_lin):
    """The episode configuration of a stop: the tight one also gets twice the steps."""
    if v_tol_lin is None:
        return cfg
    return dataclasses.replace(cfg, v_tol_lin=v_tol_lin, steps=2 * cfg.steps)


def _figure(res: dict, path: str) -> None:
    plt = c.plt()
    stops, dets, methods = list(res["stops"]), list(res["detectors"]), res["methods"]
    fig, ax = plt.subplots(len(stops), len(c.CONDITIONS), figsize=(11, 3.6 * len(stops)))
    ax = np.atleast_2d(ax)
    width = 0.8 / (len(methods) * len(DESIRED))
    x = np.arange(len(dets))
    for row, stop in zip(ax, stops, strict=True):
        for a, cond in zip(row, c.CONDITIONS, strict=True):
            k = 0
            for m in methods:
                for d in DESIRED:
                    sr = [100 * res["results"][stop][det][d][cond][m]["sr"] for det in dets]
                    a.bar(x - 0.4 + (k + 0.5) * width, sr, width,
                          label=f"{LABELS[m]} {d}", hatch="//" if d == "taught" else None,
                          color=f"C{METHODS.index(m)}", alpha=0.9 if d == "taught" else 0.5)  # fmt: skip
                    k += 1
            a.set_xticks(x, dets, fontsize=9)
            a.set_ylim(0, 105)
            a.set_title(f"{stop} stop, {cond}: success rate", fontsize=10)
        row[0].set_ylabel("SR (%)")
    ax[0][0].legend(fontsize=7, ncol=3, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = c.parser(NAME, __doc__.splitlines()[0])
    args = p.parse_args(argv)
    sizes, timer = c.start(args)
    k_batch, k_run = c.keys(args.seed)
    batch = evaluation.make_batch(k_batch, sizes.objects, list(c.CONDITIONS), sizes.trials)
    adverse = np.asarray(batch.adverse)
    # Trials whose desired view shows the whole part: the sampler's desired pose (15 cm above,
    # +-5 cm) can leave keypoints outside the image, and nobody teaches from such a view.
    whole = ~c.desired_view_clipped(batch.X_o, c.intrinsics(), batch.scenario.T_cdo)
    methods = QUICK["methods"] if args.quick else METHODS
    dets = QUICK["detectors"] if args.quick else tuple(DETECTORS)
    stops = QUICK["stops"] if args.quick else tuple(STOPS)
    results: dict = {}
    for stop in stops:
        base = _stop_cfg(sizes.cfg, STOPS[stop])
        for det in dets:
            persistent, sigma = DETECTORS[det]
            factory = evaluation.SceneDetector(persistent=persistent)
            b = batch if sigma is None else with_noise(batch, sigma)
            for d in DESIRED:
                cfg = dataclasses.replace(base, desired=d)
                out = results.setdefault(stop, {}).setdefault(det, {}).setdefault(d, {})
                line = []
                for cond in c.CONDITIONS:
                    out[cond] = {}
                for m in methods:
                    sc, _ = evaluation.run_method(m, b, k_run, cfg=cfg, chunk=sizes.chunk,
                                                  detector=factory)  # fmt: skip
                    for cond in c.CONDITIONS:
                        sel = adverse == (cond == "adverse")
                        entry = metrics.summarize(sc["success"][sel], sc["te"][sel],
                                                  sc["re"][sel], sc["lr"][sel])  # fmt: skip
                        entry["converged"] = float(np.mean(sc["converged"][sel]))
                        entry["te_median_all"] = float(np.median(sc["te"][sel]))
                        entry["teach_failed"] = int(np.sum(~sc["teach_ok"][sel].astype(bool)))
                        w = sel & whole
                        entry["whole_view"] = metrics.summarize(
                            sc["success"][w], sc["te"][w], sc["re"][w], sc["lr"][w]
                        )
                        out[cond][m] = entry
                        line.append(f"{cond[:3]} {LABELS[m]} {100 * entry['sr']:5.1f}")
                print(f"{stop:<5} {det:<15} {d:<6}: " + "  ".join(line), flush=True)
    res = dict(
        experiment=NAME,
        seed=args.seed,
        sizes=sizes.as_dict(),
        methods=list(methods),
        detectors={k: dict(persistent=DETECTORS[k][0], sigma_px=DETECTORS[k][1]) for k in dets},
        stops={
            k: dict(v_tol_lin=STOPS[k], steps=_stop_cfg(sizes.cfg, STOPS[k]).steps) for k in stops
        },  # fmt: skip
        teach_frames=sizes.cfg.teach_frames,
        whole_desired_view={
            cond: int(np.sum(whole & (adverse == (cond == "adverse")))) for cond in c.CONDITIONS
        },
        definitions="results[stop][detector][desired][condition][method]: SR with its Wilson 95 "
        "% interval, TE (m), RE (rad), LR over successful trials (jaxvs.metrics.summarize), "
        "converged, te_median_all (m, over all trials), teach_failed (trials whose teach found "
        "no pose: aborted, counted as failures), whole_view: the same over the trials whose "
        "desired view shows every keypoint (whole_desired_view counts them); desired given: the controllers servo to "
        "the trial's T_cdo (the paper's protocol), taught: to their own estimate from "
        "teach_frames images at T_cdo; success judged against T_cdo in both; sigma_px null: "
        "Table I's noise (1.0 normal, 1.5 adverse); the trials and run key of Table I",
        results=results,
        figures=["teach_by_showing.png"],
    )
    os.makedirs(args.out, exist_ok=True)
    _figure(res, os.path.join(args.out, "teach_by_showing.png"))
    return c.finish(args.out, "teach_by_showing.json", res, timer)


if __name__ == "__main__":
    sys.exit(main())
