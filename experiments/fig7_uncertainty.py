"""Fig. 7: the EKF's predicted velocity uncertainty ``sqrt(tr Sigma_v)`` against the actual
velocity error ``|v - v(true pose)|`` over many EKF-PBVS episodes: Pearson r per episode and
pooled (the paper: 0.81 on one episode), and the calibration of ``Sigma_v``: the coverage of its
95 % region (squared Mahalanobis distance of the velocity error below the chi-square 6-dof
quantile) over all active steps."""

from __future__ import annotations

import os
import sys

import numpy as np

from experiments import _common as c

NAME = "fig7_uncertainty"
METHOD = "ekf"


def _stats(unc, err, d2, use, q95):
    per_ep = [c.pearson(unc[i][use[i]], err[i][use[i]]) for i in range(unc.shape[0])]
    r = np.array([np.nan if x is None else x for x in per_ep])
    d = d2[use & np.isfinite(d2)]
    return dict(
        episodes=int(unc.shape[0]),
        steps=int(use.sum()),
        pearson_per_episode_median=c.finite(np.nanmedian(r)) if np.isfinite(r).any() else None,
        pearson_per_episode_mean=c.finite(np.nanmean(r)) if np.isfinite(r).any() else None,
        pearson_per_episode_q10_q90=[c.finite(x) for x in np.nanpercentile(r, [10, 90])]
        if np.isfinite(r).any()
        else None,
        pearson_per_episode_min_max=[c.finite(np.nanmin(r)), c.finite(np.nanmax(r))]
        if np.isfinite(r).any()
        else None,
        pearson_pooled=c.pearson(unc[use], err[use]),
        pearson_pooled_log=c.pearson(np.log(unc[use] + 1e-12), np.log(err[use] + 1e-12)),
        coverage_95=c.finite(np.mean(d < q95)) if d.size else None,
        mahalanobis2_mean=c.finite(np.mean(d)) if d.size else None,
        mahalanobis2_median=c.finite(np.median(d)) if d.size else None,
        per_episode_r=[c.finite(x) for x in r],
    )


def _figure(unc, err, d2, use, r_ep, q95, path):
    plt = c.plt()
    fig, ax = plt.subplots(1, 4, figsize=(18, 4))
    # The shown episode: the one whose r is closest to the median (a typical one).
    i = int(np.nanargmin(np.abs(r_ep - np.nanmedian(r_ep))))
    t = np.flatnonzero(use[i])
    ax[0].plot(t, unc[i, t], label="predicted sqrt(tr Sigma_v)")
    ax[0].plot(t, err[i, t], label="actual |v - v_true|")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("step")
    ax[0].set_title(f"episode {i}: r = {r_ep[i]:.2f}")
    ax[0].legend(fontsize=8)
    ax[1].scatter(unc[use], err[use], s=2, alpha=0.3)
    ax[1].set_xscale("log")
    ax[1].set_yscale("log")
    ax[1].set_xlabel("predicted sqrt(tr Sigma_v)")
    ax[1].set_ylabel("actual |v - v_true|")
    ax[1].set_title(f"all active steps, pooled r = {c.pearson(unc[use], err[use]):.2f}")
    ax[2].hist(r_ep[np.isfinite(r_ep)], bins=20)
    ax[2].axvline(c.PAPER_PEARSON, color="k", ls="--", label="paper (one episode)")
    ax[2].set_xlabel("per-episode Pearson r")
    ax[2].legend(fontsize=8)
    d = np.sort(d2[use & np.isfinite(d2)])
    if d.size:
        ax[3].plot(d, np.arange(1, d.size + 1) / d.size, label="measured")
        x = np.logspace(-1, np.log10(max(float(d[-1]), 10 * q95)), 400)
        h = x / 2
        ax[3].plot(x, 1 - np.exp(-h) * (1 + h + h * h / 2), "k--", label="chi-square 6 dof")
        ax[3].axvline(q95, color="r", lw=0.8)
        ax[3].set_xscale("log")
        ax[3].set_xlabel("squared Mahalanobis distance of the velocity error")
        ax[3].set_title(f"coverage of the 95 % region: {100 * np.mean(d < q95):.1f} %")
        ax[3].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = c.parser(NAME, __doc__.splitlines()[0])
    args = p.parse_args(argv)
    sizes, timer = c.start(args)
    batch = c.trial_batch(args, sizes)
    scores, eps = c.episodes(METHOD, batch, c.keys(args.seed)[1], sizes)
    T_cdo = np.asarray(batch.scenario.T_cdo)
    unc, err, d2 = c.velocity_errors(eps, T_cdo)
    use = np.asarray(eps.active) & np.asarray(eps.ok) & np.isfinite(unc) & np.isfinite(err)
    q95 = c.chi2_quantile(0.95, 6)
    adverse = np.asarray(batch.adverse)
    res = {"all": _stats(unc, err, d2, use, q95)}
    for cond in c.CONDITIONS:
        sel = adverse == (cond == "adverse")
        res[cond] = _stats(unc[sel], err[sel], d2[sel], use[sel], q95)
    r_ep = np.array([np.nan if x is None else x for x in res["all"]["per_episode_r"]])
    os.makedirs(args.out, exist_ok=True)
    _figure(unc, err, d2, use, r_ep, q95, os.path.join(args.out, "fig7.png"))
    data = dict(
        experiment=NAME,
        method=METHOD,
        seed=args.seed,
        sizes=sizes.as_dict(),
        paper_pearson_one_episode=c.PAPER_PEARSON,
        chi2_6dof_95=q95,
        definitions="per step over active steps with a data-driven velocity: predicted "
        "sqrt(tr Sigma_v); actual |v - s v_true| with v_true the PBVS law at the true pose and s "
        "the slow-down factor (1 here); calibration: d2 = e^T Sigma_v^-1 e of the unscaled error, "
        "coverage = fraction of steps with d2 < chi2_6(0.95); a calibrated Sigma_v gives 0.95, "
        "mean d2 6, median 5.35",
        sr_check=dict(
            success_rate=float(np.mean(scores["success"])),
            pearson_unc_from_evaluation_median=float(np.nanmedian(scores["pearson_unc"])),
        ),
        results=res,
        figures=["fig7.png"],
        seconds=timer(),
    )
    path = c.write_json(args.out, "fig7.json", data)
    for k, s in res.items():
        print(
            f"{k:<8} episodes {s['episodes']:4d} steps {s['steps']:6d}  r per episode median "
            f"{s['pearson_per_episode_median']}  pooled {s['pearson_pooled']}  coverage95 "
            f"{s['coverage_95']}  mean d2 {s['mahalanobis2_mean']}"
        )
    print(f"wrote {path} ({data['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
