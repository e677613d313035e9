"""An evaluation's results from its per-trial scores: the summary entries of each condition and
method (:func:`summarize_scores`), paired McNemar tests against :data:`REFERENCE`, and the
paper's Table I as text (:func:`format_table`)."""

from __future__ import annotations

import math

import numpy as np

from jaxvs.evaluation import statistics

__all__ = ["REFERENCE", "summarize_scores", "format_table"]

REFERENCE = "ekf"
"""The method the others are compared with, pairwise on the same trials, in summaries."""


def summarize_scores(per_trial, object_id, adverse, object_names, conditions, ran=None) -> dict:
    """``summary["results"]`` of :func:`jaxvs.evaluation.evaluate` from per-trial scores.

    Args:
      per_trial: ``{method: scores}``, each a dict of (B,) arrays with at least ``success``,
        ``te``, ``re``, ``lr``, ``converged`` and ``pearson_unc``
        (:func:`jaxvs.evaluation.run_method`).
      object_id: (B,) int, each trial's index into ``object_names``.
      adverse: (B,) bool.
      object_names: (n_objects,) names, for ``per_object``.
      conditions: the conditions to summarise (``"normal"``, ``"adverse"``).
      ran: (B,) bool, the trials that were run (default: all).

    Returns ``{condition: {method: entry}}``, each entry :func:`jaxvs.metrics.summarize`'s dict
    plus ``converged``, ``pearson_unc_mean``, ``teach_failed`` (trials whose teach-by-showing
    found no pose, aborted; absent for scores without ``teach_ok``), ``sr_camera`` and
    ``sr_camera_ci`` (the rate of ``success_camera`` and its Wilson interval, computed as ``sr``
    and ``sr_ci`` are; absent for scores without ``success_camera``) and ``per_object`` (the
    same per object name). Where :data:`REFERENCE` (EKF-PBVS) ran, every other method's entry
    also holds ``mcnemar_vs_ekf``: ``{"success": ..., "success_camera": ...}``, the exact
    McNemar test (:func:`jaxvs.metrics.mcnemar`, ``a`` = EKF-PBVS) on the condition's trials.
    """
    object_id, adverse = np.asarray(object_id), np.asarray(adverse).astype(bool)
    ran = np.ones(object_id.shape, bool) if ran is None else np.asarray(ran, bool)
    results: dict = {}
    for m, sc in per_trial.items():
        for cond in conditions:
            sel = ran & (adverse == (cond == "adverse"))
            entry = _summarize(sc, sel)
            entry["per_object"] = {
                name: _summarize(sc, sel & (object_id == i)) for i, name in enumerate(object_names)
            }
            results.setdefault(cond, {})[m] = entry
    if REFERENCE in per_trial:  # paired tests: every method ran the same trials
        ref = per_trial[REFERENCE]
        for m, sc in per_trial.items():
            if m == REFERENCE:
                continue
            for cond in conditions:
                sel = ran & (adverse == (cond == "adverse"))
                results[cond][m][f"mcnemar_vs_{REFERENCE}"] = {
                    k: statistics.mcnemar(np.asarray(ref[k])[sel], np.asarray(sc[k])[sel])
                    for k in ("success", "success_camera")
                    if k in sc and k in ref
                }
    return results


def _summarize(sc, sel):
    s = statistics.summarize(sc["success"][sel], sc["te"][sel], sc["re"][sel], sc["lr"][sel])
    s["converged"] = float(np.mean(sc["converged"][sel])) if sel.any() else None
    r = sc["pearson_unc"][sel]
    s["pearson_unc_mean"] = float(np.mean(r)) if sel.any() else None
    if "teach_ok" in sc:  # optional: per-trial scores read back from a file may lack it
        s["teach_failed"] = int(np.sum(~sc["teach_ok"][sel].astype(bool)))
    if "success_camera" in sc:  # optional, as teach_ok
        cam = statistics.summarize(
            sc["success_camera"][sel], sc["te"][sel], sc["re"][sel], sc["lr"][sel]
        )
        s["sr_camera"], s["sr_camera_ci"] = cam["sr"], cam["sr_ci"]
    return s


def _rate(p, ci) -> str:
    if p is None:
        return "n/a"
    return f"{100 * p:5.1f} [{100 * ci[0]:4.1f}, {100 * ci[1]:4.1f}]"


def _pm(mean, std, scale=1.0) -> str:
    if mean is None:
        return "n/a"
    return f"{mean * scale:.2f} ± {std * scale:.2f}"


def _row(m: str, s: dict) -> str:
    """One method's line of the table."""
    sr = _rate(s["sr"], s["sr_ci"])
    sr_cam = _rate(s.get("sr_camera"), s.get("sr_camera_ci"))
    te = _pm(s["te_mean"], s["te_std"], 1000.0)
    re = _pm(s["re_mean"], s["re_std"], 180.0 / math.pi)
    lr = _pm(s["lr_mean"], s["lr_std"])
    test = s.get(f"mcnemar_vs_{REFERENCE}", {})
    p = " / ".join(
        f"{test[k]['p']:.3g}" if k in test else "n/a" for k in ("success", "success_camera")
    )
    p = p if test else ""
    return f"  {m:<12} {sr:<22} {sr_cam:<22} {te:<16} {re:<16} {lr:<14} {p}".rstrip()


def _heading(summary, cond: str) -> str:
    """A condition's heading, with the arm's reach and the trials started out of view."""
    r = summary.get("reachable", {}).get(cond, 1.0)
    note = "" if r >= 1.0 else f" (arm reaches {100 * r:.1f} % of the initial poses)"
    n_out = summary.get("start_not_in_view", {}).get(cond, 0)
    if n_out:
        note += f" ({n_out} trial{'s' * (n_out != 1)} start with keypoints out of view)"
    return f"{cond} conditions{note}"


def format_table(summary) -> str:
    """The paper's Table I layout: SR (95 % CI), TE mm, RE deg, LR, per condition and method,
    with the camera-pose rule's SR (95 % CI) beside SR (``n/a`` for summaries without it)."""
    lines = []
    for cond, res in summary["results"].items():
        lines.append(_heading(summary, cond))
        lines.append(
            f"  {'method':<12} {'SR % [95% CI]':<22} {'SR cam % [95% CI]':<22} {'TE (mm)':<16} "
            f"{'RE (deg)':<16} {'LR':<14} {'McNemar p vs ' + REFERENCE + ' (SR / SR cam)'}"
        )
        lines += [_row(m, s) for m, s in res.items()]
        lines.append("  per-object SR %: " + ", ".join(summary["objects"]))
        for m, s in res.items():
            cells = [
                "n/a" if o["sr"] is None else f"{100 * o['sr']:.0f}"
                for o in s["per_object"].values()
            ]
            lines.append(f"    {m:<12} " + " ".join(f"{c:>6}" for c in cells))
        failed = {m: s["teach_failed"] for m, s in res.items() if s.get("teach_failed")}
        if failed:
            lines.append(
                "  teach-by-showing found no pose (episode aborted, counted as failure): "
                + ", ".join(f"{m} {n} trial{'s' * (n != 1)}" for m, n in failed.items())
            )
    return "\n".join(lines)
