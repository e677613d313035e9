"""Edge refinement alone (``jaxvs.edges.refine``) on held-out renders: accuracy, basin, calibration.

For each part and condition (normal renders, occluded renders), ``--n`` cases of
:mod:`benchmarks.edge_cases` (640 x 480, 0.1-0.3 m, start poses 3-8 px RMS keypoint error from
the truth) are refined from the start alone (``jitter 0``) and from the start plus jittered
starts (``--jitter``); with ``--visp`` ViSP 3.5's ``vpMbEdgeTracker`` runs on the same cases
(:mod:`benchmarks.visp_mbt`). Printed per row: the median final keypoint error (RMS over all model
keypoints, px), the share converged (< 1 px), the share ``info.ok``, the share ``ok`` but not
converged (a wrong pose reported as good), and the median time of one jitted call.

``--from-truth`` adds a row refined from the true pose itself: where the refinement's objective
has its minimum (a case that does not stay within 1 px of the truth fails from any start).
``--tracked`` adds a row started 1-3 px from the truth on the same renders (a tracking filter's
prior, :func:`benchmarks.edge_cases.restarted`). ``--presets`` times ``RefineConfig()`` and the presets ``TRACKING``, ``WIDE`` and ``SINGLE_PATH``
side by side on the normal renders, from the cases' starts and from 1-3 px starts, one call of
each in turn per case, with each one's ratio to the defaults' time. ``--basin N`` adds N cases per part from starts of 6-40 px (the network's PnP range) and prints
the share converged per bin of start error. Calibration: over the ``ok`` cases, the share of model
keypoints whose true projection lies inside the 95 % ellipse of ``edges.keypoints(...,
inflate=1)`` (the marginal of ``info.cov``), and the factor on ``cov`` that would make it 95 %.

Run: ``python -m benchmarks.bench_edges --n 200 --basin 100 --visp --out
experiments/results/edges/refine.json`` (rendering the cases is most of its time).
``l_bracket`` (:func:`benchmarks.visp_mbt.l_bracket`) is a user's STL, not a built-in part;
``--seed`` gives cases other than those the defaults were chosen on.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
from pathlib import Path

import numpy as np

from benchmarks import edge_cases

_BINS = (6, 10, 15, 20, 30, 40)
_OCC_BINS = (0.0, 0.1, 0.2, 0.3, 0.5, 1.01)  # hidden share of the part's silhouette


@functools.cache
def _jitted_refine():
    import jax

    from jaxvs import edges

    return jax.jit(edges.refine, static_argnames="cfg")


def _refiner(obj, K, jitter: int, settings=()):
    """``refine(image, T)`` for ``obj``; one compiled program per ``jitter`` serves every part
    (the edge models have the same shapes and are arguments, not constants)."""
    from jaxvs import edges

    em = edges.model(obj)
    cfg = edges.RefineConfig(**dict(settings), jitter=jitter)
    return lambda img, T: _jitted_refine()(img, T, em, K, cfg=cfg)


def _run(cases, obj, jitter: int, from_truth: bool = False, settings=()):
    """Refined poses (n, 4, 4), ok (n,), cov (n, 6, 6), ms per call (n,); ``from_truth``:
    started at the true pose instead of the case's start."""
    import jax

    K = np.asarray(cases[0].K, np.float64)
    f = _refiner(obj, K, jitter, settings)
    jax.block_until_ready(f(cases[0].rgb, cases[0].T_start))  # compile
    poses, oks, covs, ms = [], [], [], []
    for c in cases:
        t0 = time.perf_counter()
        T, info = jax.block_until_ready(f(c.rgb, c.T_true if from_truth else c.T_start))
        ms.append(1e3 * (time.perf_counter() - t0))
        poses.append(np.asarray(T, np.float64))
        oks.append(bool(info.ok))
        covs.append(np.asarray(info.cov, np.float64))
    return np.stack(poses), np.array(oks), np.stack(covs), np.array(ms)


PRESETS = ("defaults", "TRACKING", "WIDE", "SINGLE_PATH")
"""The settings ``--presets`` times side by side: ``RefineConfig()`` and the presets of
:mod:`jaxvs.edges`."""


def presets_table(cases, obj, starts: dict) -> list[dict]:
    """Each of :data:`PRESETS` on the same images and starts, one call of each in turn per case
    (so that a change of the machine's load falls on all alike): per preset and start set
    (``starts``: name -> (n, 4, 4) start poses), the median ms of one jitted call, its ratio to
    the defaults', and the share converged (< 1 px)."""
    import jax

    from jaxvs import edges

    K = np.asarray(cases[0].K, np.float64)
    X = np.asarray(obj.keypoints, np.float64)
    em = edges.model(obj)
    run = _jitted_refine()
    cfgs = {k: edges.RefineConfig() if k == "defaults" else getattr(edges, k) for k in PRESETS}
    T_true = np.stack([c.T_true for c in cases])
    rows = []
    for sname, T0 in starts.items():
        for cfg in cfgs.values():  # compile
            jax.block_until_ready(run(cases[0].rgb, T0[0], em, K, cfg=cfg))
        ms = {k: [] for k in cfgs}
        poses = {k: [] for k in cfgs}
        for c, T in zip(cases, T0, strict=True):
            for k, cfg in cfgs.items():
                t0 = time.perf_counter()
                T_r, _ = jax.block_until_ready(run(c.rgb, T, em, K, cfg=cfg))
                ms[k].append(1e3 * (time.perf_counter() - t0))
                poses[k].append(np.asarray(T_r, np.float64))
        base = float(np.median(ms["defaults"]))
        for k in cfgs:
            final = edge_cases.keypoint_rms_px(np.stack(poses[k]), T_true, X, K)
            med = float(np.median(ms[k]))
            rows.append({"starts": sname, "preset": k, "n": len(cases), "median_ms": med,
                         "hz": 1e3 / med, "ratio_to_defaults": med / base,
                         "converged_pct": float(100 * np.mean(final < 1.0))})  # fmt: skip
    return rows


def _coverage(cases, poses, oks, covs, X, K):
    """Share of keypoints inside their marginal 95 % ellipse over the ``ok`` cases, and the
    factor on ``cov`` that makes it 95 % (None without ``ok`` cases)."""
    import jax.numpy as jnp

    from jaxvs import edges

    d2 = []
    for c, T, ok, cov in zip(cases, poses, oks, covs, strict=True):
        if not ok:
            continue
        z, Q = edges.keypoints(jnp.asarray(T), jnp.asarray(cov), jnp.asarray(X), jnp.asarray(K),
                               inflate=1.0, floor_px=1e-3)  # fmt: skip
        e = edge_cases.project(c.T_true, X, K) - np.asarray(z)
        d2.append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(np.asarray(Q)), e))
    if not d2:
        return None, None
    d2 = np.concatenate(d2)
    chi2_95 = 5.991464547107979
    return float(np.mean(d2 <= chi2_95)), float(np.quantile(d2, 0.95) / chi2_95)


def _settings(items, ap) -> tuple:
    """``--set FIELD=VALUE`` items as sorted (field, value) pairs, values read as Python
    literals where they parse (``False``, ``8``, ``4,4,5``) and as strings otherwise."""
    import ast
    import dataclasses

    from jaxvs import edges

    fields = {f.name for f in dataclasses.fields(edges.RefineConfig)} - {"jitter"}
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in fields:
            ap.error(f"--set needs FIELD=VALUE with FIELD one of {sorted(fields)}, got {item!r}")
        try:
            out[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            out[key] = text
    try:
        edges.RefineConfig(**out)
    except (TypeError, ValueError) as err:
        ap.error(f"--set: {err}")
    return tuple(sorted(out.items()))


def _row(name, cond, method, final, start, oks, ms):
    conv = final < 1.0
    return {
        "part": name,
        "condition": cond,
        "method": method,
        "n": int(len(final)),
        "median_start_px": float(np.median(start)),
        "median_px": float(np.median(final)),
        "converged_pct": float(100 * conv.mean()),
        "ok_pct": None if oks is None else float(100 * oks.mean()),
        "ok_not_converged_pct": None if oks is None else float(100 * (oks & ~conv).mean()),
        "median_ms": float(np.median(ms)),
    }


def _print(r):
    ok = "" if r["ok_pct"] is None else f"{r['ok_pct']:6.1f} {r['ok_not_converged_pct']:6.1f}"
    print(
        f"{r['part']:<10} {r['condition']:<8} {r['method']:<10} {r['n']:>4} "
        f"{r['median_start_px']:6.2f} {r['median_px']:7.3f} {r['converged_pct']:6.1f} "
        f"{ok:>13} {r['median_ms']:7.2f}",
        flush=True,
    )


def basin_figure(basin: list[dict], path) -> None:
    """The basin as a curve: share converged (< 1 px) against the start's keypoint error, one
    line per part (solid: the start alone; dashed: with the jittered starts)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    parts = list(dict.fromkeys(b["part"] for b in basin))
    for i, part in enumerate(parts):
        for jitter, style in ((0, "-"), (max(b["jitter"] for b in basin), "--")):
            rows = [b for b in basin if b["part"] == part and b["jitter"] == jitter]
            if not rows or (jitter and style == "-"):
                continue
            x = [0.5 * (b["start_lo"] + b["start_hi"]) for b in rows]
            y = [np.nan if b["converged_pct"] is None else b["converged_pct"] for b in rows]
            label = f"{part}" + (f" (+{jitter} jittered starts)" if jitter else "")
            ax.plot(x, y, style, marker="o", color=f"C{i}", label=label)
    ax.set_xlabel("start keypoint error, px RMS at 640 x 480")
    ax.set_ylabel("converged (< 1 px), %")
    ax.set_ylim(-2, 102)
    ax.set_title("jaxvs.edges.refine: basin of convergence on held-out renders")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--parts", default="zigzag,pipe,gear,cat,connector,l_bracket")
    ap.add_argument("--n", type=int, default=200, help="cases per part and condition")
    ap.add_argument("--conditions", default="normal,occluded")
    ap.add_argument("--jitter", type=int, default=8, help="jittered starts of the second row")
    ap.add_argument("--basin", type=int, default=0, help="cases per part from 6-40 px starts")
    ap.add_argument("--visp", action="store_true", help="ViSP's tracker on the same cases")
    ap.add_argument("--out", default=None, help="JSON of every row")
    ap.add_argument(
        "--from-truth",
        action="store_true",
        help="also refine from the true pose (where the objective's minimum lies)",
    )
    ap.add_argument(
        "--tracked",
        action="store_true",
        help="also refine from starts 1-3 px off on the same renders (a tracking filter's prior)",
    )
    ap.add_argument(
        "--presets",
        action="store_true",
        help="time the defaults and jaxvs.edges' presets side by side (normal renders)",
    )
    ap.add_argument("--seed", type=int, default=edge_cases.SEED,
                    help="render seed of the cases (the basin's: seed + 1)")  # fmt: skip
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a jaxvs.edges.RefineConfig field for every refinement, e.g. "
                    "coarse=contour, fine_path=False, iterations=4,4,5 (repeatable)")  # fmt: skip
    args = ap.parse_args(argv)
    settings = _settings(args.set, ap)

    from benchmarks import visp_mbt

    binary = visp_mbt.build(visp_mbt.ROOT / "build" / "visp_mbt") if args.visp else None
    print(f"load average: {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{'part':<10} {'cond':<8} {'method':<10} {'n':>4} {'start':>6} {'px':>7} {'<1px%':>6} "
          f"{'ok%':>6} {'okbad%':>6} {'ms':>7}")  # fmt: skip
    rows, calib, basin, by_occ, presets = [], [], [], [], []
    for name in args.parts.split(","):
        obj = visp_mbt.load_part(name)
        X = np.asarray(obj.keypoints, np.float64)
        dist = (0.15, 0.3) if name == "l_bracket" else (0.1, 0.3)
        for cond in args.conditions.split(","):
            cs = edge_cases.cases(obj, args.n, occluded=cond == "occluded", distance=dist,
                                  seed=args.seed)  # fmt: skip
            K = cs[0].K
            T_true = np.stack([c.T_true for c in cs])
            start = np.array([c.start_px for c in cs])
            for jitter in sorted({0, args.jitter}):
                poses, oks, covs, ms = _run(cs, obj, jitter, settings=settings)
                final = edge_cases.keypoint_rms_px(poses, T_true, X, K)
                r = _row(name, cond, f"edges+j{jitter}", final, start, oks, ms)
                rows.append(r)
                _print(r)
                if cond == "occluded":  # converged against the hidden share of the outline
                    occ = np.array([c.occlusion for c in cs])
                    for lo, hi in zip(_OCC_BINS[:-1], _OCC_BINS[1:], strict=True):
                        sel = (occ >= lo) & (occ < hi)
                        by_occ.append({"part": name, "jitter": jitter, "hidden_lo": lo,
                                       "hidden_hi": min(hi, 1.0), "n": int(sel.sum()),
                                       "converged_pct": float(100 * np.mean(final[sel] < 1.0))
                                       if sel.any() else None})  # fmt: skip
                cover, factor = _coverage(cs, poses, oks, covs, X, K)
                calib.append({"part": name, "condition": cond, "jitter": jitter,
                              "coverage_95": cover, "cov_factor_for_95": factor})  # fmt: skip
            if args.from_truth:
                poses, oks, _, ms = _run(cs, obj, 0, from_truth=True, settings=settings)
                final = edge_cases.keypoint_rms_px(poses, T_true, X, K)
                r = _row(name, cond, "from-truth", final, np.zeros(len(cs)), oks, ms)
                rows.append(r)
                _print(r)
            if args.presets or args.tracked:  # the same 1-3 px starts for both rows
                near = edge_cases.restarted(cs, obj, (1.0, 3.0), seed=args.seed)
            if args.presets and cond == "normal":
                starts = {"3-8 px": np.stack([c.T_start for c in cs]),
                          "1-3 px": np.stack([c.T_start for c in near])}  # fmt: skip
                for r in presets_table(cs, obj, starts):
                    presets.append({"part": name, **r})
                    print(f"  presets {name} {r['starts']:<6} {r['preset']:<12} "
                          f"{r['median_ms']:7.1f} ms {r['hz']:6.1f} Hz x{r['ratio_to_defaults']:.2f}"
                          f" <1px {r['converged_pct']:.0f} %", flush=True)  # fmt: skip
            if args.tracked:
                poses, oks, _, ms = _run(near, obj, 0, settings=settings)
                final = edge_cases.keypoint_rms_px(poses, T_true, X, K)
                r = _row(name, cond, "tracked", final, np.array([c.start_px for c in near]), oks,
                         ms)  # fmt: skip
                rows.append(r)
                _print(r)
            if binary is not None:
                with visp_mbt.tempfile.TemporaryDirectory() as tmp:
                    res = visp_mbt.run_job(cs, obj, visp_mbt.ROOT / "build" / "visp_mbt",
                                           Path(tmp), 1)  # fmt: skip
                vp = np.stack([q["T_co"] for q in res])
                vms = np.array([q["ms"].mean() if q["ms"].size else np.nan for q in res])
                final = edge_cases.keypoint_rms_px(vp, T_true, X, K)
                r = _row(name, cond, "visp", final, start, None, vms)
                rows.append(r)
                _print(r)
        if args.basin:
            cs = edge_cases.cases(obj, args.basin, start_px=(6.0, 40.0), distance=dist,
                                  seed=args.seed + 1)  # fmt: skip
            T_true = np.stack([c.T_true for c in cs])
            start = np.array([c.start_px for c in cs])
            for jitter in sorted({0, args.jitter}):
                poses, oks, _, _ = _run(cs, obj, jitter, settings=settings)
                final = edge_cases.keypoint_rms_px(poses, T_true, X, cs[0].K)
                for lo, hi in zip(_BINS[:-1], _BINS[1:], strict=True):
                    sel = (start >= lo) & (start < hi)
                    basin.append({"part": name, "jitter": jitter, "start_lo": lo, "start_hi": hi,
                                  "n": int(sel.sum()),
                                  "converged_pct": float(100 * np.mean(final[sel] < 1.0))
                                  if sel.any() else None})  # fmt: skip
                under20 = start < 20
                print(f"  basin {name} j{jitter}: converged from <20 px "
                      f"{100 * np.mean(final[under20] < 1):.1f} % of {int(under20.sum())}; per "
                      "bin " + ", ".join(f"{b['start_lo']}-{b['start_hi']}: "
                                         f"{b['converged_pct'] if b['converged_pct'] is None else round(b['converged_pct'])}"
                                         for b in basin[-5:]), flush=True)  # fmt: skip
    print(
        "calibration (ok cases): share of keypoints in their 95 % ellipse; factor on cov for 95 %"
    )
    for c in calib:
        print(f"  {c['part']:<10} {c['condition']:<8} j{c['jitter']}: {c['coverage_95']}, "
              f"{c['cov_factor_for_95']}")  # fmt: skip
    if by_occ:
        print("occluded renders: converged % by hidden share of the silhouette (pooled parts)")
        for jitter in sorted({b["jitter"] for b in by_occ}):
            cells = []
            for lo in _OCC_BINS[:-1]:
                bs = [
                    b for b in by_occ if b["jitter"] == jitter and b["hidden_lo"] == lo and b["n"]
                ]
                n = sum(b["n"] for b in bs)
                pct = sum(b["converged_pct"] * b["n"] for b in bs) / n if n else float("nan")
                cells.append(f"{lo:.0%}-: {pct:.0f} (n={n})")
            print(f"  j{jitter}: " + ", ".join(cells))
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"rows": rows, "calibration": calib, "basin": basin,
                                   "by_occlusion": by_occ, "presets": presets,
                                   "args": vars(args)}, indent=1))  # fmt: skip
        print(f"wrote {out}")
        if basin:
            basin_figure(basin, out.with_suffix(".basin.png"))
            print(f"wrote {out.with_suffix('.basin.png')}")


if __name__ == "__main__":
    main()
