"""Fig. 7: calibration over time of the EKF-PBVS velocity covariance, and Pearson r.

Over many EKF-PBVS episodes, per step: the predicted velocity uncertainty ``sqrt(tr Sigma_v)``,
the actual velocity error ``e = v - v(true pose)`` (a 6-vector in m/s and rad/s; its norm mixes
the two, as in :func:`experiments._common.velocity_errors`) and its squared Mahalanobis distance
``d2 = e^T Sigma_v^-1 e``, the velocity NEES (6 dof).

The figure leads with calibration, because it is the statistic that says whether ``Sigma_v`` is
right. Per step index, over the episodes active at that step: the coverage of the 95 % region
(the fraction with ``d2 < chi2_6(0.95)``; 0.95 if calibrated) and the mean NEES (6 if
calibrated), with the 95 % band of the mean of ``n`` chi-square 6-dof variables,
``[chi2_6n(0.025) / n, chi2_6n(0.975) / n]``; then the distribution of ``d2`` over all active
steps against the chi-square 6-dof CDF.

The Pearson r between predicted and actual error, per episode (the paper: 0.81 on one episode)
and pooled over steps, stays the paper's number, but over a whole episode it is mostly the
shared initial decay of both curves: both fall by orders of magnitude as the camera converges.
It is therefore also given from step :data:`R_FROM_STEP` on, past that decay; the gap between
the two says how much of r the decay makes. Then the example episode (the one whose r is the
median's) and the pooled scatter.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from experiments import _common as c

NAME = "fig7_uncertainty"
METHOD = "ekf"
DOF = 6  # the velocity twist
R_FROM_STEP = 20  # Pearson r is also given over the steps from this index on
LATE = f"_from_step_{R_FROM_STEP}"  # the suffix of those keys
NEES_BAND = (0.025, 0.975)  # the band of the mean NEES over the active episodes
FEW = 10  # the figure fades the steps averaged over fewer episodes than this
COLOURS = {"normal": "tab:blue", "adverse": "tab:red", "all": "k"}
ERR_UNITS = "(SI: m/s, rad/s)"


def nees_band(n: int) -> tuple[float, float]:
    """The 95 % band of the mean of ``n`` independent chi-square 6-dof variables."""
    return tuple(c.chi2_quantile(p, DOF * n) / n for p in NEES_BAND)


def _over_time(d2, use, q95):
    """Per step index with some episode active and a finite d2: coverage of the 95 % region and
    mean NEES over those episodes, the mean's 95 % band, and their number ``n``."""
    ok = use & np.isfinite(d2)
    n = ok.sum(0)
    steps = np.flatnonzero(n > 0)
    d = np.where(ok, d2, 0.0)
    cov = ((d < q95) & ok).sum(0)[steps] / n[steps]
    nees = d.sum(0)[steps] / n[steps]
    band = np.array([nees_band(int(m)) for m in n[steps]]).reshape(-1, 2)
    below, above = nees < band[:, 0], nees > band[:, 1]
    return dict(
        step=steps.tolist(),
        coverage_95=cov.tolist(),
        nees_mean=nees.tolist(),
        nees_band_lo=band[:, 0].tolist(),
        nees_band_hi=band[:, 1].tolist(),
        n=n[steps].tolist(),
        nees_mean_in_band_fraction=c.finite(np.mean(~below & ~above)) if steps.size else None,
        nees_mean_below_band_fraction=c.finite(np.mean(below)) if steps.size else None,
        nees_mean_above_band_fraction=c.finite(np.mean(above)) if steps.size else None,
    )


def _per_episode_r(unc, err, use):
    per_ep = [c.pearson(unc[i][use[i]], err[i][use[i]]) for i in range(unc.shape[0])]
    return np.array([np.nan if x is None else x for x in per_ep])


def _r_summary(r, suffix=""):
    some = np.isfinite(r).any()
    return {
        f"pearson_per_episode_median{suffix}": c.finite(np.nanmedian(r)) if some else None,
        f"pearson_per_episode_mean{suffix}": c.finite(np.nanmean(r)) if some else None,
        f"pearson_per_episode_q10_q90{suffix}": [c.finite(x) for x in np.nanpercentile(r, [10, 90])]
        if some
        else None,
        f"pearson_per_episode_min_max{suffix}": [c.finite(np.nanmin(r)), c.finite(np.nanmax(r))]
        if some
        else None,
    }


def _stats(unc, err, d2, use, q95):
    late = use & (np.arange(use.shape[1]) >= R_FROM_STEP)[None, :]
    r = _per_episode_r(unc, err, use)
    r_late = _per_episode_r(unc, err, late)
    d = d2[use & np.isfinite(d2)]
    return dict(
        episodes=int(unc.shape[0]),
        steps=int(use.sum()),
        coverage_95=c.finite(np.mean(d < q95)) if d.size else None,
        mahalanobis2_mean=c.finite(np.mean(d)) if d.size else None,
        mahalanobis2_median=c.finite(np.median(d)) if d.size else None,
        **_r_summary(r),
        pearson_pooled=c.pearson(unc[use], err[use]),
        pearson_pooled_log=c.pearson(np.log(unc[use] + 1e-12), np.log(err[use] + 1e-12)),
        **{f"steps{LATE}": int(late.sum())},
        **_r_summary(r_late, LATE),
        **{
            f"pearson_pooled{LATE}": c.pearson(unc[late], err[late]),
            f"pearson_pooled_log{LATE}": c.pearson(
                np.log(unc[late] + 1e-12), np.log(err[late] + 1e-12)
            ),
        },
        over_time=_over_time(d2, use, q95),
        per_episode_r=[c.finite(x) for x in r],
        **{f"per_episode_r{LATE}": [c.finite(x) for x in r_late]},
    )


def _figure(unc, err, d2, use, sel, res, q95, dt, path):
    plt = c.plt()
    from matplotlib.ticker import NullFormatter

    fig, ax = plt.subplots(2, 3, figsize=(17, 9.5))
    ax = ax.ravel()
    conds = list(c.CONDITIONS)
    step_label = f"step (dt = {1000 * dt:.0f} ms)"

    def curve(a, ot, key, colour, label):
        """Solid where at least FEW episodes are averaged, faint where fewer."""
        t, y, n = (np.asarray(ot[x], float) for x in ("step", key, "n"))
        a.plot(t, y, color=colour, lw=0.8, alpha=0.3)
        a.plot(t, np.where(n >= FEW, y, np.nan), color=colour, lw=1.2, label=label)

    # (a) coverage of the 95 % region over time, with the number of episodes averaged.
    a, a_n = ax[0], ax[0].twinx()
    for k in conds:
        ot = res[k]["over_time"]
        curve(a, ot, "coverage_95", COLOURS[k], k)
        a_n.plot(ot["step"], ot["n"], color=COLOURS[k], lw=0.8, ls=":", alpha=0.7)
    a.axhline(0.95, color="k", ls="--", lw=1, label="0.95 (calibrated)")
    a.set_ylim(0, 1.02)
    a.set_xlabel(step_label)
    a.set_ylabel("fraction of active episodes with d2 < chi2_6(0.95)")
    a_n.set_ylabel("active episodes n (dotted)", color="0.4")
    a_n.set_ylim(0, 2.2 * max(max(res[k]["over_time"]["n"], default=1) for k in conds))
    a.set_title(f"(a) coverage of the 95 % region of Sigma_v (faint: n < {FEW})")
    a.legend(fontsize=8, loc="lower right")

    # (b) mean NEES over time with the band of the mean of n chi-square 6-dof variables.
    a = ax[1]
    for k in conds:
        ot = res[k]["over_time"]
        a.fill_between(
            ot["step"], ot["nees_band_lo"], ot["nees_band_hi"], color=COLOURS[k], alpha=0.2, lw=0
        )
        f = [100 * (ot[f"nees_mean_{w}_band_fraction"] or 0) for w in ("below", "in", "above")]
        label = f"{k}: steps below / in / above band {f[0]:.0f} / {f[1]:.0f} / {f[2]:.0f} %"
        curve(a, ot, "nees_mean", COLOURS[k], label)
    a.axhline(DOF, color="k", ls="--", lw=1, label=f"{DOF} (6 dof, calibrated)")
    a.set_yscale("log")
    a.set_xlabel(step_label)
    a.set_ylabel("mean NEES d2 = e^T Sigma_v^-1 e (dimensionless)")
    a.set_title("(b) mean velocity NEES, shaded: its 95 % band if calibrated")
    a.legend(fontsize=8, loc="best", framealpha=0.9)

    # (c) distribution of d2 over all active steps.
    a = ax[2]
    top = 10 * q95
    for k in ["all"] + conds:
        ok = use[sel[k]] & np.isfinite(d2[sel[k]])
        d = np.sort(d2[sel[k]][ok])
        if d.size:
            top = max(top, float(d[-1]))
            a.plot(
                d,
                np.arange(1, d.size + 1) / d.size,
                color=COLOURS[k],
                lw=1.5 if k == "all" else 1.0,
                label=f"{k}: coverage {100 * res[k]['coverage_95']:.1f} %",
            )
    x = np.logspace(-1, np.log10(top), 400)
    a.plot(x, c.chi2_cdf(x, DOF), "k--", lw=1, label="chi-square 6 dof")
    a.axvline(q95, color="0.5", lw=0.8, label=f"chi2_6(0.95) = {q95:.2f}")
    a.set_xscale("log")
    a.set_xlabel("d2 = e^T Sigma_v^-1 e (dimensionless)")
    a.set_ylabel("fraction of active steps")
    a.set_title("(c) CDF of the velocity NEES over all active steps")
    a.legend(fontsize=8, loc="lower right")

    # (d) per-episode Pearson r: all steps and from step R_FROM_STEP on.
    a = ax[3]
    s = res["all"]
    r_all = np.array([np.nan if x is None else x for x in s["per_episode_r"]])
    r_late = np.array([np.nan if x is None else x for x in s[f"per_episode_r{LATE}"]])
    bins = np.linspace(-1, 1, 41)
    a.hist(
        r_all[np.isfinite(r_all)],
        bins=bins,
        alpha=0.6,
        label=f"all steps (median {s['pearson_per_episode_median']:.2f})",
    )
    med_late = s[f"pearson_per_episode_median{LATE}"]
    a.hist(
        r_late[np.isfinite(r_late)],
        bins=bins,
        alpha=0.6,
        label=f"from step {R_FROM_STEP} on (median "
        + (f"{med_late:.2f})" if med_late is not None else "n/a)"),
    )
    a.axvline(c.PAPER_PEARSON, color="k", ls="--", label=f"paper, one episode ({c.PAPER_PEARSON})")
    a.set_xlabel("per-episode Pearson r of sqrt(tr Sigma_v) and |v - v_true|")
    a.set_ylabel("episodes")
    a.set_title("(d) per-episode Pearson r")
    a.legend(fontsize=8, loc="upper left")

    # (e) the example episode: the one whose r (all steps) is closest to the median.
    a = ax[4]
    i = int(np.nanargmin(np.abs(r_all - np.nanmedian(r_all))))
    t = np.flatnonzero(use[i])
    a.plot(t, unc[i, t], label="predicted sqrt(tr Sigma_v)")
    a.plot(t, err[i, t], label="actual |v - v_true|")
    a.axvline(R_FROM_STEP, color="0.5", lw=0.8, ls=":", label=f"step {R_FROM_STEP}")
    a.set_yscale("log")
    a.set_xlabel(step_label)
    a.set_ylabel(f"velocity uncertainty / error {ERR_UNITS}")
    rl = r_late[i]
    a.set_title(
        f"(e) episode {i}: r = {r_all[i]:.2f} all steps, "
        + (f"{rl:.2f} from step {R_FROM_STEP} on" if np.isfinite(rl) else "n/a later")
    )
    a.legend(fontsize=8, loc="upper right")

    # (f) pooled scatter over all active steps.
    a = ax[5]
    a.scatter(unc[use], err[use], s=2, alpha=0.3, color="0.3", rasterized=True)
    a.set_xscale("log")
    a.set_yscale("log")
    a.xaxis.set_minor_formatter(NullFormatter())
    a.set_xlabel(f"predicted sqrt(tr Sigma_v) {ERR_UNITS}")
    a.set_ylabel(f"actual |v - v_true| {ERR_UNITS}")
    pooled = s["pearson_pooled"]
    pooled_late = s[f"pearson_pooled{LATE}"]
    a.set_title(
        f"(f) all active steps: pooled r = {pooled:.2f}"
        + (f", from step {R_FROM_STEP} on {pooled_late:.2f}" if pooled_late is not None else "")
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(x, spec=".3f"):
    return "n/a" if x is None else format(x, spec)


def main(argv=None) -> int:
    p = c.parser(NAME, __doc__.splitlines()[0])
    args = p.parse_args(argv)
    sizes, timer = c.start(args)
    batch = c.trial_batch(args, sizes)
    scores, eps = c.episodes(METHOD, batch, c.keys(args.seed)[1], sizes)
    T_cdo = np.asarray(batch.scenario.T_cdo)
    unc, err, d2 = c.velocity_errors(eps, T_cdo)
    use = np.asarray(eps.active) & np.asarray(eps.ok) & np.isfinite(unc) & np.isfinite(err)
    q95 = c.chi2_quantile(0.95, DOF)
    adverse = np.asarray(batch.adverse)
    sel = {"all": np.ones_like(adverse, bool)}
    res = {"all": _stats(unc, err, d2, use, q95)}
    for cond in c.CONDITIONS:
        sel[cond] = adverse == (cond == "adverse")
        res[cond] = _stats(unc[sel[cond]], err[sel[cond]], d2[sel[cond]], use[sel[cond]], q95)
    os.makedirs(args.out, exist_ok=True)
    _figure(unc, err, d2, use, sel, res, q95, sizes.cfg.dt, os.path.join(args.out, "fig7.png"))
    data = dict(
        experiment=NAME,
        method=METHOD,
        seed=args.seed,
        sizes=sizes.as_dict(),
        paper_pearson_one_episode=c.PAPER_PEARSON,
        chi2_6dof_95=q95,
        r_from_step=R_FROM_STEP,
        definitions="per step over active steps with a data-driven velocity: predicted "
        "sqrt(tr Sigma_v); actual |v - s v_true| with v_true the PBVS law at the true pose and s "
        "the slow-down factor (1 here); calibration: d2 = e^T Sigma_v^-1 e of the unscaled error "
        "(the velocity NEES, 6 dof), coverage = fraction of steps with d2 < chi2_6(0.95); a "
        "calibrated Sigma_v gives 0.95, mean d2 6, median 5.35. over_time: per step index (steps "
        "with no active episode with a finite d2 omitted), over the n episodes active there, the "
        "coverage and the mean d2 with its 95 % band [chi2_6n(0.025)/n, chi2_6n(0.975)/n] "
        "(nees_mean_*_band_fraction: the fraction of those steps whose mean lies below, in, "
        "above it); "
        "n-weighted averages of the per-step coverage and mean d2 give the overall ones. "
        f"*{LATE}: Pearson r over the active steps with index >= {R_FROM_STEP} only",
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
        ot = s["over_time"]
        print(
            f"{k:<8} episodes {s['episodes']:4d} steps {s['steps']:6d}  coverage95 "
            f"{_fmt(s['coverage_95'])}  mean NEES {_fmt(s['mahalanobis2_mean'], '.2f')} (median "
            f"{_fmt(s['mahalanobis2_median'], '.2f')}; per-step mean below / in / above its 95 % "
            f"band at {_fmt(ot['nees_mean_below_band_fraction'], '.2f')} / "
            f"{_fmt(ot['nees_mean_in_band_fraction'], '.2f')} / "
            f"{_fmt(ot['nees_mean_above_band_fraction'], '.2f')} of {len(ot['step'])} steps)"
        )
        print(
            f"{'':<8} r per episode median: all steps {_fmt(s['pearson_per_episode_median'])}, "
            f"from step {R_FROM_STEP} {_fmt(s['pearson_per_episode_median' + LATE])};  "
            f"pooled: all steps {_fmt(s['pearson_pooled'])}, from step {R_FROM_STEP} "
            f"{_fmt(s['pearson_pooled' + LATE])}"
        )
    print(f"wrote {path} ({data['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
