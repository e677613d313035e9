"""Ablations the paper does not have, with the synthetic measurement model.

(a) Propagation: the paper's literal Eqs. 7-11 (``ekf-paper``) against the consistent one
    (``ekf-nogate``; both without gating): SR, TE, RE, LR and the filter's consistency (NEES).
    At the same ``sigma_v``, ``sigma_w`` the two differ in their Jacobians *and* in their process
    noise per step (the paper's ``sigma^2 dt``, the consistent ``G sigma^2 G^T``, about
    ``sigma^2 dt^2``: 1.8 against 0.3 mm per step at 30 Hz), so ``equal_noise`` also runs both at
    equal noise per step, on a sweep of levels (multiples of the paper's default per-step noise:
    the consistent filter's sigmas are the paper's divided by ``sqrt(dt)``), and reports each
    propagation's best level: the difference left is the Jacobians'.
(b) Mahalanobis gating: ``ekf`` (99 % gate) against ``ekf-nogate``.
(c) The entropy-based slow-down on against off (``ekf``), adverse conditions, with safety
    measures: the minimum clearance of the camera centre to the scene's occluder boxes, near
    misses (< 2 cm), and excursions of the part's keypoints out of the image.
(d) The filter's initialisation: ``ekf`` (Cauchy-robust PnP on the first frame) against
    ``ekf-plain-init`` (plain PnP): SR, the estimate's translation error at the first step, and
    how long the trials that never converge go without using a keypoint.
(e) Lockout recovery: ``ekf`` against ``ekf-reinit`` (the filter started again from the frame's
    Cauchy-robust PnP after 15 consecutive frames whose keypoints were all gated out, as
    ``jaxvs serve`` re-initialises a lost filter): SR, trials that never converge, and the same
    lockout statistics as (d).
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import math
import os
import sys
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from experiments import _common as c
from jaxvs import detector, ekf, evaluation, metrics, servo

NAME = "ablations"
# (a) at equal process noise per step: multiples of the paper's default per-step noise
# (sigma sqrt(dt)); the consistent filter runs at sigma / sqrt(dt) x level (its noise per step is
# about sigma dt). Quick: the one level that compares the Jacobians at the paper's own noise.
NOISE_LEVELS = (0.125, 0.25, 0.5, 1.0, 2.0)
QUICK_NOISE_LEVELS = (1.0,)
NEAR_MISS = 0.02  # m
ENTROPY_PERCENTILE = 95.0
SLOW_FACTOR = 0.1  # servo.Slowdown's default


def _summary(sc, sel):
    s = metrics.summarize(sc["success"][sel], sc["te"][sel], sc["re"][sel], sc["lr"][sel])
    s["converged"] = float(np.mean(sc["converged"][sel]))
    s["mean_steps"] = float(np.mean(sc["steps"][sel]))
    return s


def _longest_run(flags) -> np.ndarray:
    """(B,) the longest run of consecutive True in each row of ``flags`` (B, T)."""
    best = np.zeros(flags.shape[0], int)
    cur = np.zeros(flags.shape[0], int)
    for col in flags.T:
        cur = np.where(col, cur + 1, 0)
        best = np.maximum(best, cur)
    return best


def _by_condition(sc, adverse):
    return {cond: _summary(sc, adverse == (cond == "adverse")) for cond in c.CONDITIONS}


# ---------------------------------------------------------------------------------------------
# NEES: each episode's true poses and commanded twists replayed through both filters


def _nees_replay(batch: evaluation.Batch, T_co, v, active, key, dt):
    """(B, T) NEES of the consistent and the paper's filter (no gating) along recorded
    closed-loop trajectories, with fresh measurements of the same scene detector; the motion
    prior is the recorded command after the free camera's limits, as in the loop. One program
    for both filters."""
    K = evaluation.intrinsics().astype(batch.X_o.dtype)
    limit = evaluation.make_world("free", dt).limit

    def one(k, b, T_seq, v_seq):
        det = detector.scene_detector(b.X_o, K)
        ctrls = [
            servo.make_controller(
                "ekf", b.X_o, K, dt, gate=None, propagation=prop, init_robust="cauchy"
            )
            for prop in ("consistent", "paper")
        ]
        k_det, k0, k_run = jax.random.split(k, 3)
        ds, meas0 = det.measure(det.init(k_det, b.scenario), k0, T_seq[0])
        cs = [ctl.init(b.scenario.T_cdo, meas0) for ctl in ctrls]
        v_prev = jnp.concatenate([jnp.zeros((1, 6), v_seq.dtype), v_seq[:-1]], 0)

        def body(carry, x):
            ds, cs = carry
            kk, T_true, vp = x
            ds, meas = det.measure(ds, kk, T_true)
            out, nees = [], []
            for ctl, s in zip(ctrls, cs, strict=True):
                s = ctl.applied(s, limit(vp))
                s, _, _ = ctl.step(s, meas)
                out.append(s)
                nees.append(ekf.nees(T_true, s.filter))
            return (ds, out), jnp.stack(nees)

        keys = jax.random.split(k_run, T_seq.shape[0])
        _, nees = jax.lax.scan(body, (ds, cs), (keys, T_seq, v_prev))
        return nees.T  # (2, T)

    f = jax.jit(jax.vmap(one))
    dtype = batch.X_o.dtype
    out = np.asarray(
        f(
            evaluation.trial_keys(key, batch.trial_id),
            batch,
            jnp.asarray(T_co, dtype),
            jnp.asarray(v, dtype),
        ),
        float,
    )
    return out[:, 0], out[:, 1]


def _nees_stats(nees, use):
    x = nees[use & np.isfinite(nees)]
    q_lo, q_hi = c.chi2_quantile(0.025, 6), c.chi2_quantile(0.975, 6)
    return dict(
        steps=int(x.size),
        mean=c.finite(np.mean(x)) if x.size else None,
        median=c.finite(np.median(x)) if x.size else None,
        fraction_in_95_band=c.finite(np.mean((x > q_lo) & (x < q_hi))) if x.size else None,
        fraction_above_97_5=c.finite(np.mean(x > q_hi)) if x.size else None,
        expected="consistent filter: mean 6, median 5.35, 95 % of steps in the chi-square "
        f"6-dof band [{q_lo:.2f}, {q_hi:.2f}]",
    )


# ---------------------------------------------------------------------------------------------
# Safety of the slow-down


def _safety(eps, batch, sel):
    sc_ = batch.scenario.occluders
    T = np.asarray(eps.T_co, float)
    act = np.asarray(eps.active)
    centres = c.camera_centres(T)  # (B, T, 3), object frame
    final = c.camera_centres(np.asarray(eps.T_co_final, float))[:, None]
    centres = np.concatenate([centres, final], 1)
    mask = np.concatenate([act, np.ones((act.shape[0], 1), bool)], 1)
    clear = c.box_clearance(
        centres,
        np.asarray(sc_.centre, float)[:, None],
        np.asarray(sc_.half, float)[:, None],
        np.asarray(sc_.C, float)[:, None],
        np.asarray(sc_.valid)[:, None],
    )
    min_clear = np.min(np.where(mask, clear, np.inf), 1)
    T_cdo = np.asarray(batch.scenario.T_cdo, float)
    oov = c.keypoints_out_of_view(eps, np.asarray(batch.X_o), c.intrinsics(), T_cdo)
    oov_raw = c.keypoints_out_of_view(eps, np.asarray(batch.X_o), c.intrinsics())
    clipped = c.desired_view_clipped(np.asarray(batch.X_o), c.intrinsics(), T_cdo)
    frac_oov = np.sum(oov & act, 1) / np.maximum(np.sum(act, 1), 1)
    scale = np.asarray(eps.scale, float)
    m, fo = min_clear[sel], frac_oov[sel]
    slowed = np.sum((scale < 1) & act, 1)[sel] / np.maximum(np.sum(act, 1)[sel], 1)
    return dict(
        episodes=int(sel.sum()),
        min_clearance_mm_mean=c.finite(1e3 * np.mean(m)),
        min_clearance_mm_min=c.finite(1e3 * np.min(m)),
        min_clearance_mm_per_episode=[c.finite(1e3 * x) for x in m],
        near_miss_episodes=int(np.sum(m < NEAR_MISS)),
        collision_episodes=int(np.sum(m <= 0.0)),
        out_of_view_step_fraction=c.finite(np.sum((oov & act)[sel]) / max(np.sum(act[sel]), 1)),
        out_of_view_episodes=int(np.sum(fo > 0)),
        out_of_view_fraction_per_episode_max=c.finite(np.max(fo)),
        out_of_view_step_fraction_incl_desired_clipping=c.finite(
            np.sum((oov_raw & act)[sel]) / max(np.sum(act[sel]), 1)
        ),
        desired_view_clips_part_episodes=int(np.sum(clipped[sel])),
        slowed_step_fraction_mean=c.finite(np.mean(slowed)),
    )


def _equal_noise(batch, key, sizes, adverse, paper_default_scores) -> dict:
    """Ablation (a) at equal process noise per step: both propagations (no gating) at each of
    :data:`NOISE_LEVELS` (:data:`QUICK_NOISE_LEVELS` when quick); the paper's filter at level 1
    is ``ekf-paper`` itself (its scores passed in, not run again)."""
    family, preset = evaluation.METHODS["ekf-nogate"]
    sig = inspect.signature(servo.ekf_controller).parameters
    sv, sw = sig["sigma_v"].default, sig["sigma_w"].default
    root_dt = math.sqrt(sizes.cfg.dt)
    levels = QUICK_NOISE_LEVELS if sizes.quick else NOISE_LEVELS
    jobs = {}
    for level in levels:
        for prop, scale in (("paper", level), ("consistent", level / root_dt)):
            if not (prop == "paper" and level == 1.0):
                opts = dict(propagation=prop, sigma_v=sv * scale, sigma_w=sw * scale)
                jobs[(prop, level)] = opts
    out = {"paper": {}, "consistent": {}}
    with ThreadPoolExecutor(2) as pool:
        futs = {k: pool.submit(c.episodes, "ekf-nogate", batch, key, sizes, options=o)
                for k, o in jobs.items()}  # fmt: skip
        for (prop, level), f in futs.items():
            out[prop][level] = _by_condition(f.result()[0], adverse)
    if 1.0 in levels:
        out["paper"][1.0] = _by_condition(paper_default_scores, adverse)
    best = {}
    for prop in ("paper", "consistent"):
        mean_sr = {lv: np.mean([r[cond]["sr"] for cond in c.CONDITIONS])
                   for lv, r in out[prop].items()}  # fmt: skip
        lv = max(sorted(mean_sr), key=lambda x: mean_sr[x])
        best[prop] = dict(level=lv, **{cond: out[prop][lv][cond]["sr"] for cond in c.CONDITIONS})
    return dict(
        levels=list(levels),
        per_step_noise_mm=[1e3 * sv * root_dt * lv for lv in levels],
        per_step_noise_mrad=[1e3 * sw * root_dt * lv for lv in levels],
        scores={prop: {str(lv): r for lv, r in sorted(out[prop].items())} for prop in out},
        sigma_v={
            prop: {str(lv): sv * (lv if prop == "paper" else lv / root_dt) for lv in levels}
            for prop in out
        },  # fmt: skip
        best=best,
        note="both propagations without gating at equal process noise per step: level L is L x "
        "the paper's default per-step noise (sigma_v sqrt(dt) = per_step_noise_mm at L = 1); "
        "the paper's filter runs at sigma x L, the consistent one at sigma x L / sqrt(dt); "
        "best: the level of the highest SR averaged over the two conditions",
        preset=dict(family=family, **{k: v for k, v in preset.items() if k != "propagation"}),
    )


def _sr_bars(ax, part, names, title) -> None:
    """SR (%) per condition, one bar per ``(method, label)`` of ``names``, from ``part[m][cond]``."""
    x = np.arange(len(c.CONDITIONS))
    for j, (m, lab) in enumerate(names):
        sr = [100 * part[m][cond]["sr"] for cond in c.CONDITIONS]
        ax.bar(x + 0.4 * j - 0.2, sr, 0.4, label=lab)
    ax.set_xticks(x, list(c.CONDITIONS))
    ax.set_ylabel("SR (%)")
    ax.set_title(title)
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8, loc="lower left")


def _figure(res, path):
    plt = c.plt()
    fig, ax = plt.subplots(1, 5, figsize=(22, 3.8))
    a = res["a_propagation"]
    for k, lab in (("consistent", "consistent"), ("paper", "paper (Eqs. 7-11)")):
        h = np.asarray(a["nees_hist"][k])
        ax[0].stairs(h, np.asarray(a["nees_hist"]["edges"]), label=lab)
    ax[0].axvline(6, color="k", ls="--", lw=0.8)
    ax[0].set_xscale("log")
    ax[0].set_xlabel("NEES (normal conditions), 6 dof")
    ax[0].set_title("(a) filter consistency")
    ax[0].legend(fontsize=8)
    _sr_bars(ax[1], res["b_gating"], (("ekf-nogate", "no gate"), ("ekf", "99 % gate")),
             "(b) Mahalanobis gating")  # fmt: skip
    s = res["c_slowdown"]
    for k in ("off", "on"):
        v = np.asarray(
            [np.nan if y is None else y for y in s[k]["safety"]["min_clearance_mm_per_episode"]]
        )
        ax[2].hist(v, bins=15, alpha=0.5, label=f"slow-down {k}")
    ax[2].axvline(1e3 * NEAR_MISS, color="r", lw=0.8)
    ax[2].set_xlabel("minimum clearance to occluders (mm)")
    ax[2].set_title("(c) slow-down, adverse")
    ax[2].legend(fontsize=8)
    _sr_bars(ax[3], res["d_init"], (("ekf-plain-init", "plain PnP"), ("ekf", "Cauchy PnP")),
             "(d) the filter's initialisation")  # fmt: skip
    _sr_bars(ax[4], res["e_reinit"], (("ekf", "no recovery"), ("ekf-reinit", "re-initialised")),
             "(e) lockout recovery")  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = c.parser(NAME, __doc__.splitlines()[0])
    args = p.parse_args(argv)
    sizes, timer = c.start(args)
    batch = c.trial_batch(args, sizes)
    adverse = np.asarray(batch.adverse)
    key = c.keys(args.seed)[1]  # Table I's noise streams, the same for every variant
    methods = ("ekf", "ekf-nogate", "ekf-paper", "ekf-plain-init", "ekf-reinit")
    # Independent runs go two at a time: on a cold start their compiles (single-threaded, the
    # bulk of a quick run) overlap; each run's episodes are the same in any order.
    with ThreadPoolExecutor(2) as pool:
        futs = {m: pool.submit(c.episodes, m, batch, key, sizes) for m in methods}
        runs = {m: f.result() for m, f in futs.items()}

    # (c)'s threshold needs only the ekf run: the entropy percentile under normal conditions (no
    # tuning on the adverse outcome); the slow-down is applied to the adverse trials.
    normal = ~adverse
    ekf_sc, ekf_eps = runs["ekf"]
    ent = np.asarray(ekf_eps.entropy, float)
    act = np.asarray(ekf_eps.active) & np.asarray(ekf_eps.ok)
    h_norm = ent[normal][act[normal] & np.isfinite(ent[normal])]
    threshold = round(float(np.percentile(h_norm, ENTROPY_PERCENTILE)), 2)
    sub = jax.tree.map(lambda x: x[np.flatnonzero(adverse)], batch)
    slow = servo.Slowdown(threshold=threshold, slow_factor=SLOW_FACTOR)
    # The slowed episodes take longer: the same run with twice the step cap separates "slower"
    # from "fails" (the slow-down's cost in SR under a fixed time budget).
    longer = copy.copy(sizes)
    longer.cfg = dataclasses.replace(sizes.cfg, steps=2 * sizes.cfg.steps)
    nogate = runs["ekf-nogate"][1]
    with ThreadPoolExecutor(2) as pool:
        nees_f = pool.submit(
            _nees_replay,
            batch,
            nogate.T_co,
            nogate.v,
            nogate.active,
            jax.random.PRNGKey(args.seed + 2),
            sizes.cfg.dt,
        )
        on_f = pool.submit(c.episodes, "ekf", sub, key, sizes, options={"slowdown": slow})
        long_f = pool.submit(c.episodes, "ekf", sub, key, longer, options={"slowdown": slow})
        nees_c, nees_p = nees_f.result()
        on_sc, on_eps = on_f.result()
        long_sc, _ = long_f.result()

    # (a) propagation
    equal = _equal_noise(batch, key, sizes, adverse, runs["ekf-paper"][0])
    use = np.asarray(nogate.active)
    edges = np.logspace(-1, 4, 41)
    a = dict(
        scores={m: _by_condition(runs[m][0], adverse) for m in ("ekf-nogate", "ekf-paper")},
        nees={
            cond: {
                "consistent": _nees_stats(nees_c[sel], use[sel]),
                "paper": _nees_stats(nees_p[sel], use[sel]),
            }
            for cond, sel in (("normal", normal), ("adverse", adverse))
        },
        nees_hist=dict(
            edges=edges,
            consistent=np.histogram(nees_c[normal][use[normal]], edges)[0],
            paper=np.histogram(nees_p[normal][use[normal]], edges)[0],
        ),
        nees_method="each ekf-nogate episode's true poses and commanded twists replayed through "
        "both filters (no gating) with fresh measurements of the same scene detector; NEES after "
        "each update over the episode's active steps",
        equal_noise=equal,
    )
    # (b) gating
    b = {m: _by_condition(runs[m][0], adverse) for m in ("ekf-nogate", "ekf")}

    # (c) slow-down on against off, adverse trials
    off_sc = {k: v[adverse] for k, v in ekf_sc.items()}
    off_eps = jax.tree.map(lambda x: x[adverse], ekf_eps)
    all_sub = np.ones(int(adverse.sum()), bool)

    def entry(sc, eps):
        s = _summary(sc, all_sub)
        s["safety"] = _safety(eps, sub, all_sub)
        return s

    c_res = dict(
        threshold_nats=threshold,
        threshold_rule=f"{ENTROPY_PERCENTILE:g}th percentile of the velocity entropy over the "
        "active steps of the normal-condition ekf episodes (slow-down off), rounded to 0.01",
        slow_factor=SLOW_FACTOR,
        near_miss_m=NEAR_MISS,
        off=entry(off_sc, off_eps),
        on=entry(on_sc, on_eps),
        on_twice_the_steps=dict(steps=longer.cfg.steps, **_summary(long_sc, all_sub)),
        note="clearance: camera centre (metrics.camera_centre) to the scenario's occluder boxes "
        "(object frame), over the camera path; the free camera has no body, so this is a lower "
        "bound on risk; out of view: some keypoint of the part projects outside 640x480 at the "
        "true pose, not counting keypoints that are outside the image at the desired pose (some "
        "desired poses, 15 cm above with +-5 cm offsets, clip the part); the off run is the ekf run of (b) (same trials, same noise streams)",
    )

    # (d) initialisation, (e) lockout recovery
    def lockout_stats(m):
        sc, eps = runs[m]
        e0 = np.asarray(eps.est_te, float)[:, 0]
        none_used = _longest_run(np.asarray(eps.n_used) == 0)
        stuck = ~np.asarray(sc["converged"], bool)
        return {
            cond: dict(
                _summary(sc, sel),
                first_step_est_te_mm=np.percentile(1e3 * e0[sel], [10, 50, 90]).round(1),
                first_step_est_te_over_30mm=float(np.mean(e0[sel] > 0.03)),
                not_converged=int(np.sum(sel & stuck)),
                longest_run_no_keypoint_used_median_not_converged=(
                    float(np.median(none_used[sel & stuck])) if (sel & stuck).any() else None
                ),
            )
            for cond, sel in (("normal", normal), ("adverse", adverse))
        }

    d_res = {m: lockout_stats(m) for m in ("ekf-plain-init", "ekf")}
    e_res = {m: lockout_stats(m) for m in ("ekf", "ekf-reinit")}
    e_res["reinit_after"] = evaluation.METHODS["ekf-reinit"][1]["reinit_after"]
    e_res["note"] = (
        "ekf-reinit: servo.ekf_controller(reinit_after=15): after 15 consecutive frames in which "
        "fewer than 4 keypoints entered the update while at least 4 were gated out, the filter "
        "starts again from that frame's Cauchy-robust PnP (if it fits >= 4 inliers at <= 5 px RMS); "
        "same trials and noise streams as ekf; statistics as in d_init"
    )
    d_res["note"] = (
        "first_step_est_te_mm: 10th/50th/90th percentiles of the filter's translation error at "
        "the first recorded step (the PnP initialisation on the first frame, then one predict and "
        "gated update); the adverse first frame often holds occluded keypoints reported "
        "displaced with their nominal covariance (jaxvs.detector.Conditions); "
        "longest_run_no_keypoint_used: the longest run of consecutive steps whose update used no "
        "keypoint (all missing or gated out), median over the trials that never converged"
    )
    res = dict(a_propagation=a, b_gating=b, c_slowdown=c_res, d_init=d_res, e_reinit=e_res)
    os.makedirs(args.out, exist_ok=True)
    _figure(res, os.path.join(args.out, "ablations.png"))
    data = dict(
        experiment=NAME,
        seed=args.seed,
        sizes=sizes.as_dict(),
        results=res,
        figures=["ablations.png"],
        seconds=timer(),
    )
    path = c.write_json(args.out, "ablations.json", data)
    for cond in c.CONDITIONS:
        line = "  ".join(
            f"{m} SR {100 * a['scores'][m][cond]['sr']:.1f}" for m in ("ekf-nogate", "ekf-paper")
        )
        line += f"  ekf SR {100 * b['ekf'][cond]['sr']:.1f}"
        nc, npp = a["nees"][cond]["consistent"], a["nees"][cond]["paper"]
        print(
            f"{cond:<8} {line}  NEES median consistent {nc['median']:.2f} paper {npp['median']:.2f}"
        )
    for prop, r in equal["best"].items():
        print(
            f"equal noise per step, {prop}: best level {r['level']} x the paper's "
            + "  ".join(f"{cond} SR {100 * r[cond]:.1f}" for cond in c.CONDITIONS)
        )
    for k in ("off", "on"):
        s = c_res[k]
        print(
            f"slow-down {k:<3} (h > {threshold} nats): SR {100 * s['sr']:.1f}, steps "
            f"{s['mean_steps']:.0f}, min clearance {s['safety']['min_clearance_mm_min']:.1f} mm, "
            f"near misses {s['safety']['near_miss_episodes']}, out-of-view steps "
            f"{100 * s['safety']['out_of_view_step_fraction']:.2f} %"
        )
    t = c_res["on_twice_the_steps"]
    print(f"slow-down on, {t['steps']} steps: SR {100 * t['sr']:.1f}, steps {t['mean_steps']:.0f}")
    for m in ("ekf-plain-init", "ekf"):
        print(
            f"init {m:<15} "
            + "  ".join(
                f"{cond} SR {100 * d_res[m][cond]['sr']:.1f} (first-step error > 30 mm: "
                f"{100 * d_res[m][cond]['first_step_est_te_over_30mm']:.1f} %)"
                for cond in c.CONDITIONS
            )
        )
    for m in ("ekf", "ekf-reinit"):
        print(
            f"lockout recovery {m:<10} "
            + "  ".join(
                f"{cond} SR {100 * e_res[m][cond]['sr']:.1f} (never converged "
                f"{e_res[m][cond]['not_converged']})"
                for cond in c.CONDITIONS
            )
        )
    print(f"wrote {path} ({data['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
