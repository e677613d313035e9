"""The shipped second stages' manifest (``keypoint_net/weights/zoom/manifest.json``): installing
a training run's weights and checkpoints into the shipped folder (:func:`install`) and the
learning curve the manifest records over the runs (:func:`curve_points`, :func:`plot_curve`)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

__all__ = ["install", "curve_points", "plot_curve"]


def install(src, names=None, directory=None, evaluation=None, evaluated_on=None) -> list[str]:
    """Ship second stages a run wrote: copy ``SRC[/PART]/PART_zoom.npz`` and ``PART.ckpt`` into
    ``directory`` (default ``keypoint_net/weights/zoom``, where the rendered loop and the next
    run's ``--resume`` find them) and record each part's training, held-out figures and
    learning curve in its ``manifest.json`` (the points already shipped kept, one per step
    count); return one line per part.

    ``evaluation``: the held-out figures of a run trained without them (``--no-eval``), as
    ``--evaluate`` writes them (``eval_zoom.json``: part -> ``{"steps_total", "normal",
    "occluded"}``) for the same weights: they become the part's ``metrics``, and its curve's
    last point (the run's) gets their medians and ``evaluated_on`` (where they were measured).

    Raises:
      FileNotFoundError: a named part has no weights, checkpoint or summary entry in ``src``.
      ValueError: ``evaluation`` holds figures of a part at other steps than its weights'.
    """
    from keypoint_net import closed_loop, weights

    src = Path(src)
    directory = closed_loop.ZOOM_DIR if directory is None else Path(directory)
    found = {}
    for f in sorted(src.glob("**/summary_zoom.json")):
        for k, v in json.loads(f.read_text()).items():
            if isinstance(v, dict) and "metrics" in v:
                found[k] = (v, f.parent)
    names = list(found) if names is None else list(names)
    directory.mkdir(parents=True, exist_ok=True)
    man_path = directory / "manifest.json"
    man = json.loads(man_path.read_text()) if man_path.is_file() else {}
    rows = []
    for name in names:
        if name not in found:
            raise FileNotFoundError(f"{src} has no summary entry for {name!r}")
        rec, where = found[name]
        for f in (f"{name}_zoom.npz", f"{name}.ckpt"):
            if not (where / f).is_file():
                raise FileNotFoundError(f"{where} has no {f}")
        weights.load(where / f"{name}_zoom.npz")  # checks the file
        for f in (f"{name}_zoom.npz", f"{name}.ckpt"):
            shutil.copyfile(where / f, directory / f)
        info = rec["info"]
        if evaluation is not None and name in evaluation:
            rec = _with_evaluation(name, rec, evaluation[name], evaluated_on)
        man[name] = {
            "file": f"{name}_zoom.npz", "checkpoint": f"{name}.ckpt",
            **{k: info.get(k) for k in ("steps_total", "train_seconds_total", "n_train",
                                        "batch_size", "lr", "device", "zoom", "data_seed")},
            "cov_scale": rec["cov_scale"], "metrics": rec["metrics"],
            "curve": _merged_curve(man.get(name, {}).get("curve", []), rec["curve"]),
        }  # fmt: skip
        r = rec["metrics"]
        figs = [f"{c} {src_}: median {r[c][src_]['median_px']:.2f} px"
                for c in ("normal", "occluded") if c in r
                for src_ in ("prior", "stage1") if src_ in r[c]]  # fmt: skip
        rows.append(f"{name}: {info.get('steps_total')} steps, " + (", ".join(figs) or
                                                                   "not evaluated"))  # fmt: skip
    man_path.write_text(json.dumps(man, indent=1, sort_keys=True) + "\n")
    return rows


def curve_points(manifest: dict, condition: str = "normal", source: str = "prior") -> dict:
    """The learning curve of each part in a second stages' ``manifest`` (:func:`install`):
    ``{part: (steps (P,), median_px (P,))}`` over the points evaluated for ``condition``
    (``"normal"``, ``"occluded"``) and window ``source`` (``"prior"``, ``"stage1"``,
    ``"first_stage"``: the full-frame network on the same images), by steps."""
    import numpy as np

    key = f"{condition}_{source}_median_px"
    out = {}
    for part, rec in sorted(manifest.items()):
        pts = sorted((p["steps_total"], p[key]) for p in rec.get("curve", []) if key in p)
        if pts:
            steps, med = zip(*pts, strict=True)
            out[part] = (np.asarray(steps, np.int64), np.asarray(med, np.float64))
    return out


def plot_curve(manifest_path, out) -> None:
    """The learning curve of the second stages in ``manifest_path`` as a figure ``out``: per
    part, the held-out median keypoint error from a prior's windows against total training
    steps (normal renders solid, occluded dashed; log-log), and the full-frame network's on the
    same images (dotted)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    man = json.loads(Path(manifest_path).read_text())
    fig, ax = plt.subplots(figsize=(7.0, 4.5))
    occluded = curve_points(man, "occluded")
    full_frame = curve_points(man, "normal", "first_stage")
    for i, (part, (steps, med)) in enumerate(curve_points(man, "normal").items()):
        colour = f"C{i}"
        ax.plot(steps, med, "o-", color=colour, label=f"{part}, normal")
        occ = occluded.get(part)
        if occ is not None:
            ax.plot(*occ, "s--", color=colour, alpha=0.7, label=f"{part}, occluded")
        first = full_frame.get(part)
        if first is not None:
            ax.axhline(float(first[1][-1]), color=colour, ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("total training steps")
    ax.set_ylabel("median keypoint error, px (640 x 480)")
    ax.set_title("Second stage, held-out, from a prior's windows (dotted: full frame, normal)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)


def _merged_curve(shipped: list, run: list) -> list:
    """The learning curve's points, those already shipped and the run's, one per
    ``steps_total`` (a run's point adds to a shipped one of the same steps), by steps."""
    points: dict = {}
    for p in list(shipped) + list(run):
        points.setdefault(p.get("steps_total"), {}).update(p)
    return [points[k] for k in sorted(points, key=lambda k: -1 if k is None else k)]


def _with_evaluation(name, rec, ev, evaluated_on) -> dict:
    """``rec`` (a summary entry) with the held-out figures ``ev`` of its weights."""
    steps = rec["info"].get("steps_total")
    if ev.get("steps_total") != steps:
        raise ValueError(
            f"evaluation of {name} is of weights at {ev.get('steps_total')} steps, the run's "
            f"are at {steps}"
        )
    metrics = {c: ev[c] for c in ("normal", "occluded") if c in ev}
    point = {f"{c}_{s}_median_px": metrics[c][s]["median_px"]
             for c in metrics for s in ("first_stage", "prior", "stage1") if s in metrics[c]}  # fmt: skip
    curve = [dict(p) for p in rec["curve"]]
    if not curve or curve[-1].get("steps_total") != steps:
        curve.append({"steps_total": steps})
    curve[-1].update(point)
    if evaluated_on:
        curve[-1]["evaluated_on"] = str(evaluated_on)
    return {**rec, "metrics": metrics, "curve": curve}
