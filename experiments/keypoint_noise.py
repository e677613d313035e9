"""How accurate must the keypoints be? Success rate of IBVS, PBVS and EKF-PBVS against the
keypoint noise of the synthetic detector, white and persistent, normal and adverse: what a
network has to deliver for the servo to converge (not in the paper).

The trials, run keys and everything else of Table I are held fixed; only the detector's median
noise ``sigma_px`` (:class:`jaxvs.detector.Conditions`, px of the controllers' 640x480 image;
Table I's are 1.0 normal and 1.5 adverse) is swept, under two noise models
(:class:`jaxvs.evaluation.SceneDetector`): ``white``, new in every frame (Table I's), which the
EKF averages away while the camera stands still, and ``persistent``, the same offset of each
keypoint in every frame of an episode, as a network's error at one view is. A network's error
lies between: it changes as the view does. The reported covariances follow the noise, as a
calibrated network's do. The network works at 320x240 (:mod:`keypoint_net.closed_loop`), so its
errors count twice here: ``network_px_240 = sigma_px / 2``.

A second part (``inflation``) runs EKF-PBVS under persistent noise with its measurement
covariance inflated (``jaxvs.servo.ekf_controller(q_inflation=k)``) and reports, beside SR, the
calibration of ``Sigma_v`` as Fig. 7 measures it (the fraction of active steps whose velocity
error lies in the 95 % region).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from concurrent.futures import ThreadPoolExecutor

import jax.numpy as jnp
import numpy as np

from experiments import _common as c
from jaxvs import evaluation, metrics

NAME = "keypoint_noise"
METHODS = ("ibvs", "pbvs", "ekf")
LABELS = {"ibvs": "IBVS", "pbvs": "PBVS", "ekf": "EKF-PBVS"}
SIGMAS_FULL = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0)
SIGMAS_QUICK = (1.0, 16.0)
MODELS = {"white": 0.0, "persistent": 1.0}
INFLATION_SIGMAS_FULL, INFLATION_SIGMAS_QUICK = (1.0, 4.0), (1.0,)
INFLATIONS_FULL, INFLATIONS_QUICK = (1.0, 10.0, 30.0), (1.0, 30.0)


def with_noise(batch: evaluation.Batch, sigma_px: float) -> evaluation.Batch:
    """``batch`` with every trial's detector noise ``sigma_px`` (px); nothing else changes."""
    cond = batch.scenario.conditions
    sigma = jnp.full_like(cond.sigma_px, sigma_px)
    scenario = dataclasses.replace(
        batch.scenario, conditions=dataclasses.replace(cond, sigma_px=sigma)
    )
    return dataclasses.replace(batch, scenario=scenario)


def _figure(res: dict, path: str) -> None:
    plt = c.plt()
    from matplotlib import ticker

    fig, ax = plt.subplots(len(MODELS), 2, figsize=(11, 3.8 * len(MODELS)), sharey=True)
    sig = res["sigma_px"]
    for row, model in zip(ax, MODELS, strict=True):
        for a, cond in zip(row, c.CONDITIONS, strict=True):
            for m in METHODS:
                rows = res["results"][model][cond][m]
                sr = np.array([100 * r["sr"] for r in rows])
                lo = sr - [100 * r["sr_ci"][0] for r in rows]
                hi = [100 * r["sr_ci"][1] for r in rows] - sr
                a.errorbar(sig, sr, yerr=[lo, hi], marker="o", capsize=3, label=LABELS[m])
            a.set_xscale("log", base=2)
            a.xaxis.set_major_formatter(ticker.FormatStrFormatter("%g"))
            a.set_title(f"{model} noise, {cond}: success rate (95 % CI)", fontsize=10)
            a.set_ylim(-2, 102)
        row[0].set_ylabel("SR (%)")
    for a in ax[-1]:
        a.set_xlabel("keypoint noise sigma_px (640x480 px; the network's 320x240 px x 2)")
    ax[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = c.parser(NAME, __doc__.splitlines()[0])
    p.add_argument("--sigmas", type=float, nargs="+", default=None, help="noise levels, px")
    args = p.parse_args(argv)
    sizes, timer = c.start(args)
    sigmas = [float(s) for s in (args.sigmas or (SIGMAS_QUICK if args.quick else SIGMAS_FULL))]
    if min(sigmas) <= 0:
        p.error(f"--sigmas must be positive, got {sigmas}")
    k_batch, k_run = c.keys(args.seed)
    batch = evaluation.make_batch(k_batch, sizes.objects, list(c.CONDITIONS), sizes.trials)
    adverse = np.asarray(batch.adverse)
    results = {md: {cond: {m: [] for m in METHODS} for cond in c.CONDITIONS} for md in MODELS}
    for model, persistent in MODELS.items():
        factory = evaluation.SceneDetector(persistent=persistent)
        for s in sigmas:
            b = with_noise(batch, s)
            line = []
            # The methods go two at a time: on a cold start their compiles overlap.
            with ThreadPoolExecutor(2) as pool:
                futs = [pool.submit(evaluation.run_method, m, b, k_run, cfg=sizes.cfg,
                                    chunk=sizes.chunk, detector=factory) for m in METHODS]  # fmt: skip
                scores = [f.result()[0] for f in futs]
            for m, sc in zip(METHODS, scores, strict=True):
                for cond in c.CONDITIONS:
                    sel = adverse == (cond == "adverse")
                    entry = metrics.summarize(sc["success"][sel], sc["te"][sel], sc["re"][sel],
                                              sc["lr"][sel])  # fmt: skip
                    entry["converged"] = float(np.mean(sc["converged"][sel]))
                    results[model][cond][m].append(entry)
                    line.append(f"{cond[:3]} {LABELS[m]} {100 * entry['sr']:5.1f}")
            print(f"{model:<10} sigma {s:5.2f} px: " + "  ".join(line), flush=True)
    inflation = []
    q95 = c.chi2_quantile(0.95, 6)
    T_cdo = np.asarray(batch.scenario.T_cdo)
    quick = args.quick
    persistent = evaluation.SceneDetector(persistent=1.0)
    for s in INFLATION_SIGMAS_QUICK if quick else INFLATION_SIGMAS_FULL:
        b = with_noise(batch, s)
        inflations = INFLATIONS_QUICK if quick else INFLATIONS_FULL
        with ThreadPoolExecutor(2) as pool:
            # One chunk of all trials, so that every episode is recorded (keep <= chunk).
            futs = [pool.submit(evaluation.run_method, "ekf", b, k_run, cfg=sizes.cfg,
                                chunk=len(adverse), keep=len(adverse), detector=persistent,
                                options={"q_inflation": k}) for k in inflations]  # fmt: skip
            runs = [f.result() for f in futs]
        for k, (sc, ex) in zip(inflations, runs, strict=True):
            _, _, d2 = c.velocity_errors(ex, T_cdo)
            use = np.asarray(ex.active) & np.asarray(ex.ok) & np.isfinite(d2)
            row = dict(sigma_px=s, q_inflation=k)
            for cond in c.CONDITIONS:
                sel = adverse == (cond == "adverse")
                u = use & sel[:, None]
                row[cond] = dict(
                    sr=float(np.mean(sc["success"][sel])),
                    sigma_v_coverage_95=c.finite(np.mean(d2[u] < q95)) if u.any() else None,
                    mahalanobis2_median=c.finite(np.median(d2[u])) if u.any() else None,
                )
            inflation.append(row)
            print(f"persistent sigma {s:4.1f} px, q_inflation {k:4.0f}: " + "  ".join(
                f"{cond} SR {100 * row[cond]['sr']:5.1f} Sigma_v cov95 "
                f"{100 * (row[cond]['sigma_v_coverage_95'] or 0):5.1f}" for cond in c.CONDITIONS
            ), flush=True)  # fmt: skip
    res = dict(
        experiment=NAME,
        seed=args.seed,
        sizes=sizes.as_dict(),
        sigma_px=sigmas,
        network_px_240=[s / 2 for s in sigmas],
        definitions="SR with its Wilson 95 % interval, TE (m), RE (rad), LR over successful "
        "trials (jaxvs.metrics.summarize), per condition, method and sigma_px (one list entry "
        "per sigma) under results[model][condition][method]; model white: noise new in every "
        "frame, persistent: the same offset per keypoint for the whole episode (both with the "
        "same marginal spread); the trials and run key of Table I for every sigma and method",
        persistent_fraction=MODELS,
        results=results,
        inflation=inflation,
        inflation_definitions="EKF-PBVS under persistent noise with the update's Q multiplied "
        "by q_inflation; sigma_v_coverage_95: fraction of active steps with d2 = e^T Sigma_v^-1 e "
        "< chi2_6(0.95) for the velocity error e (as fig7_uncertainty); 0.95 is calibrated",
        figures=["keypoint_noise.png"],
    )
    os.makedirs(args.out, exist_ok=True)
    _figure(res, os.path.join(args.out, "keypoint_noise.png"))
    return c.finish(args.out, "keypoint_noise.json", res, timer)


if __name__ == "__main__":
    sys.exit(main())
