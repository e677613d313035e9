"""Figures of an evaluation (matplotlib, Agg): the paper's Fig. 5 d-f, Fig. 6 and Fig. 7.

Every figure has a title naming what it shows (the part, the condition and the trial of an
example episode, or the parts and conditions pooled), axes labelled with their units, and a
legend for every line style and marker drawn. A figure of subplots puts its title in
``fig.suptitle`` with room for the panels' titles below it (constrained layout; for the 3D
panels of :func:`trajectories`, whose titles it does not see, margins set by hand).

Each function takes ``inspect``, a callable ``inspect(fig, path)`` called with the
:class:`matplotlib.figure.Figure` once it is saved to ``path`` and before it is closed: tests
read titles, labels and legends there (the functions return the path).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import numpy as np

from jaxvs.evaluation import metrics

__all__ = [
    "episode_errors",
    "trajectories",
    "uncertainty",
    "all_figures",
    "captions",
    "example_label",
    "FILES",
]

FILES = ("episode.png", "trajectories.png", "uncertainty.png")
"""The files :func:`all_figures` writes, in its order."""

Inspect = Callable[[object, str], None]

_TWIST = ("vx (m/s)", "vy (m/s)", "vz (m/s)", "wx (rad/s)", "wy (rad/s)", "wz (rad/s)")
_CONDITION_MARKERS = {"normal": "o", "adverse": "x"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _take(tree, i):
    import jax

    return jax.tree.map(lambda x: np.asarray(x)[i], tree)


def _finish(fig, path: str, inspect: Inspect | None) -> str:
    plt = _plt()
    try:
        fig.savefig(path, dpi=110)
        if inspect is not None:
            inspect(fig, path)
    finally:
        plt.close(fig)
    return path


def _titled(what: str, title: str | None) -> str:
    return what if not title else f"{what}: {title}"


def _part_name(objects: Sequence[str] | None, i: int) -> str:
    if objects is None:
        return f"object {i}"
    if not 0 <= i < len(objects):
        raise ValueError(f"objects must name object id {i} of the batch, got {list(objects)}")
    return str(objects[i])


def example_label(batch, objects: Sequence[str] | None = None, i: int = 0) -> str:
    """``"gear, normal condition, trial 0"``: the part, condition and trial of row ``i`` of
    ``batch`` (:class:`jaxvs.evaluation.Batch`; ``object_id`` (B,), ``adverse`` (B,),
    ``trial_id`` (B, 3), its last column the trial's index in its part and condition).
    ``objects``: the part names by ``object_id`` (``summary["objects"]``); without them the
    part is ``"object <id>"``."""
    part = _part_name(objects, int(np.asarray(batch.object_id)[i]))
    cond = "adverse" if bool(np.asarray(batch.adverse)[i]) else "normal"
    trial = int(np.asarray(batch.trial_id)[i, 2])
    return f"{part}, {cond} condition, trial {trial}"


def _pooled_label(batch, objects: Sequence[str] | None, rows: int | None = None) -> str:
    """``"gear, pipe; normal and adverse conditions; 30 trials each"``: what a figure over the
    first ``rows`` trials of ``batch`` (default: all) pools."""
    obj_id = np.asarray(batch.object_id)[:rows]
    adverse = np.asarray(batch.adverse, bool)[:rows]
    ids = np.unique(obj_id)
    parts = [_part_name(objects, int(i)) for i in ids]
    conds = [c for c, a in (("normal", False), ("adverse", True)) if np.any(adverse == a)]
    counts = {int(np.sum((obj_id == o) & (adverse == a))) for o in ids for a in (False, True)}
    counts.discard(0)
    n = counts.pop() if len(counts) == 1 else None
    each = f"{n} trial{'s' * (n != 1)} each" if n is not None else f"{len(obj_id)} trials"
    return f"{', '.join(parts)}; {' and '.join(conds)} condition{'s' * (len(conds) != 1)}; {each}"


def episode_errors(
    examples: dict,
    T_cdo,
    dt: float,
    path: str,
    *,
    title: str | None = None,
    inspect: Inspect | None = None,
) -> str:
    """Pose error and commanded twist over time, one column per method (Fig. 5 d-e).

    ``examples``: ``{method: Episode}`` with a leading axis of recorded episodes
    (:func:`jaxvs.evaluation.run_method`'s examples), of which the first is drawn; ``T_cdo``
    (4, 4) its desired pose; ``dt`` the frame period, s. ``title``: what the episode is (e.g.
    :func:`example_label`'s ``"gear, normal condition, trial 0"``), in the figure's title.
    Returns ``path``."""
    plt = _plt()
    methods = list(examples)
    if not methods:
        raise ValueError("examples must hold at least one method's episodes, got {}")
    fig, ax = plt.subplots(
        2, len(methods), figsize=(4.2 * len(methods), 6.4), squeeze=False, layout="constrained"
    )
    for j, m in enumerate(methods):
        ep = _take(examples[m], 0)
        n = max(int(ep.steps_run), 1)
        tt = np.arange(n) * dt
        te = np.asarray(metrics.translation_error(ep.T_co[:n], T_cdo)) * 1000
        re = np.rad2deg(np.asarray(metrics.rotation_error(ep.T_co[:n], T_cdo)))
        ax[0, j].plot(tt, te, label="TE (mm)")
        ax[0, j].plot(tt, re, label="RE (deg)")
        ax[0, j].set_title(f"{m}: pose error")
        ax[0, j].set_xlabel("time (s)")
        ax[0, j].set_ylabel("TE (mm), RE (deg)")
        ax[0, j].legend(fontsize=8)
        for i, name in enumerate(_TWIST):
            ax[1, j].plot(tt, ep.v[:n, i], label=name)
        ax[1, j].set_title(f"{m}: commanded twist")
        ax[1, j].set_xlabel("time (s)")
        ax[1, j].set_ylabel("v (m/s), w (rad/s)")
        ax[1, j].legend(ncol=2, fontsize=7)
    fig.suptitle(_titled("Pose error and twist of one episode", title))
    return _finish(fig, path, inspect)


def trajectories(
    examples: dict,
    T_cdo_batch,
    path: str,
    *,
    title: str | None = None,
    trial_labels: Sequence[str] | None = None,
    inspect: Inspect | None = None,
) -> str:
    """3D camera-centre trajectories (object frame) against the straight line to the desired
    camera centre (Fig. 5 f, Fig. 6), one panel per method.

    ``examples``: ``{method: Episode}`` with a leading axis of B recorded episodes;
    ``T_cdo_batch`` (B, 4, 4) their desired poses. ``title``: what the episodes are (e.g.
    :func:`example_label`'s), in the figure's title. One episode is drawn in its colour and
    its legend names each artist; several are told apart by colour, named by ``trial_labels``
    (B,) (default ``"episode <i>"``), with the line styles and markers explained in black.
    Returns ``path``."""
    plt = _plt()
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

    methods = list(examples)
    if not methods:
        raise ValueError("examples must hold at least one method's episodes, got {}")
    B = np.asarray(examples[methods[0]].T_co).shape[0]
    if trial_labels is not None and len(trial_labels) != B:
        raise ValueError(
            f"trial_labels must name the {B} episodes of examples, got {len(trial_labels)}"
        )
    labels = list(trial_labels) if trial_labels is not None else [f"episode {i}" for i in range(B)]
    names = (
        "camera centre path",
        "straight line to the desired centre",
        "initial camera centre",
        "desired camera centre",
        "object origin",
    )
    styles = (
        dict(ls="--", lw=0.8),
        dict(ls="none", marker="o", ms=4),
        dict(ls="none", marker="*", ms=9),
    )  # of names[1:4]
    # Constrained layout does not see a 3D panel's title: the margins are set by hand.
    fig = plt.figure(figsize=(4.5 * len(methods), 5.0))
    fig.subplots_adjust(left=0.0, right=0.96, bottom=0.12, top=0.84, wspace=0.05)
    handles = None
    for j, m in enumerate(methods):
        ax = fig.add_subplot(1, len(methods), j + 1, projection="3d")
        eps = examples[m]
        for i in range(B):
            ep = _take(eps, i)
            n = max(int(ep.steps_run), 1)
            p = np.asarray(metrics.camera_centre(ep.T_co[:n]))
            goal = np.asarray(metrics.camera_centre(T_cdo_batch[i]))
            one = B == 1
            path_label = names[0] if one else f"{names[0]}, {labels[i]}"
            line = ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=1.2, label=path_label)[0]
            c = line.get_color()
            marks = (np.stack([p[0], goal]), p[:1], goal[None])
            for k, (style, pts) in enumerate(zip(styles, marks, strict=True), 1):
                ax.plot(*pts.T, color=c, label=names[k] if one else "_nolegend_", **style)
        ax.plot([0], [0], [0], ls="none", marker="s", color="k", ms=5, label=names[4])
        ax.set_title(f"{m}: camera path vs straight line")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
        ax.set_box_aspect(None, zoom=0.92)  # room for the z label inside the panel
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            axis.set_major_locator(MaxNLocator(4))
        if handles is None:
            handles, _ = ax.get_legend_handles_labels()
            if B > 1:  # the styles, apart from the episodes' colours
                handles += [
                    Line2D([], [], color="k", label=names[k], **style)
                    for k, style in enumerate(styles, 1)
                ]
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=8)
    fig.suptitle(_titled("Camera centre in the object frame", title), y=0.98)
    return _finish(fig, path, inspect)


def uncertainty(
    scores: dict,
    path: str,
    *,
    adverse=None,
    title: str | None = None,
    inspect: Inspect | None = None,
) -> str:
    """Per-episode mean predicted velocity uncertainty against mean actual velocity error, and the
    distribution of per-episode Pearson r (Fig. 7), for the methods that predict one.

    ``scores``: ``{method: per-trial scores}`` with ``mean_unc``, ``mean_err`` and
    ``pearson_unc`` (B,) (:func:`jaxvs.evaluation.run_method`). Both are norms over the
    6-vector twist, so in m/s and rad/s together. ``adverse`` (B,) bool: each trial's condition,
    shown by the scatter's marker (default: one marker for all). ``title``: what the trials are
    (the parts and conditions pooled), in the figure's title. Returns ``path``."""
    plt = _plt()
    methods = [m for m in scores if np.any(np.asarray(scores[m]["mean_unc"]) > 0)]
    fig, ax = plt.subplots(1, 2, figsize=(10.5, 4.4), layout="constrained")
    for k, m in enumerate(methods):
        s = {key: np.asarray(scores[m][key]) for key in ("mean_unc", "mean_err", "pearson_unc")}
        colour = f"C{k % 10}"
        if adverse is None:
            groups = [(None, np.ones(s["mean_unc"].shape, bool))]
        else:
            a = np.asarray(adverse, bool)
            if a.shape != s["mean_unc"].shape:
                raise ValueError(
                    f"adverse must be (B,) like scores[{m!r}]['mean_unc'] {s['mean_unc'].shape}, "
                    f"got {a.shape}"
                )
            groups = [(c, a == (c == "adverse")) for c in ("normal", "adverse")]
        for cond, sel in groups:
            if not np.any(sel):
                continue
            r = float(metrics.pearson(s["mean_unc"][sel], s["mean_err"][sel]))
            where = f"{m}" if cond is None else f"{m}, {cond}"
            ax[0].plot(
                s["mean_unc"][sel],
                s["mean_err"][sel],
                ls="none",
                marker=_CONDITION_MARKERS.get(cond, "o"),
                ms=3.5,
                alpha=0.6,
                color=colour,
                label=f"{where} (pooled r={r:.2f})",
            )
        r_ep = s["pearson_unc"][np.isfinite(s["pearson_unc"])]
        if r_ep.size:
            ax[1].hist(
                r_ep,
                bins=20,
                range=(-1, 1),
                alpha=0.5,
                color=colour,
                label=f"{m} (median {np.median(r_ep):.2f})",
            )
    _label_uncertainty(ax)
    fig.suptitle(_titled("Predicted velocity uncertainty vs actual velocity error", title))
    return _finish(fig, path, inspect)


def _label_uncertainty(ax) -> None:
    """Titles, axis labels and legends of :func:`uncertainty`'s two panels (a note in place of
    the legend of a panel with nothing drawn)."""
    from matplotlib.ticker import NullFormatter

    ax[0].set_title("per-episode means")
    ax[0].set_xlabel(r"predicted $\sqrt{\mathrm{tr}\,\Sigma_v}$ (m/s, rad/s)")
    ax[0].set_ylabel(r"actual $|v - v_\mathrm{true}|$ (m/s, rad/s)")
    ax[0].set_xscale("log")
    ax[0].set_yscale("log")
    ax[0].xaxis.set_minor_formatter(NullFormatter())  # minor labels of a short decade overlap
    ax[1].set_title("correlation within each episode")
    ax[1].set_xlabel("per-episode Pearson r (unitless)")
    ax[1].set_ylabel("episodes (count)")
    for a in ax:
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=8)
        else:
            a.text(
                0.5,
                0.5,
                "no method predicts a velocity uncertainty",
                ha="center",
                va="center",
                transform=a.transAxes,
            )


def captions(batch, objects: Sequence[str] | None = None) -> dict[str, str]:
    """``{file name: caption}`` of the figures :func:`all_figures` writes for ``batch``, naming
    the example episode (:func:`example_label`) or the trials pooled, for a report."""
    ex = example_label(batch, objects)
    return {
        "episode.png": f"Translation (mm) and rotation (deg) error to the desired pose, and the "
        f"commanded twist, over one episode per method ({ex}; the paper's Fig. 5 d-e).",
        "trajectories.png": f"Camera centre in the object frame against the straight line to "
        f"the desired camera centre, one panel per method ({ex}; the paper's Fig. 5 f, Fig. 6).",
        "uncertainty.png": "Per-episode mean predicted velocity uncertainty against the mean "
        "actual velocity error (left; marker: condition), and each episode's Pearson r between "
        f"them (right) ({_pooled_label(batch, objects)}; the paper's Fig. 7).",
    }


def all_figures(
    examples,
    scores,
    batch,
    dt,
    out_dir,
    *,
    objects: Sequence[str] | None = None,
    inspect: Inspect | None = None,
) -> list[str]:
    """Writes :data:`FILES` under ``out_dir`` and returns their paths.

    ``examples``, ``scores``, ``batch``: :func:`jaxvs.evaluation.evaluate`'s, whose examples
    are the batch's first rows; ``dt`` the frame period, s. ``objects``: the part names by
    ``batch.object_id`` (``summary["objects"]``), for the titles. ``inspect``: see the
    module's docstring."""
    os.makedirs(out_dir, exist_ok=True)
    T_cdo = np.asarray(batch.scenario.T_cdo)
    B = np.asarray(next(iter(examples.values())).T_co).shape[0] if examples else 0
    ex = example_label(batch, objects)
    trial_labels = [example_label(batch, objects, i) for i in range(B)]
    episode, paths, unc = (os.path.join(out_dir, f) for f in FILES)
    return [
        episode_errors(examples, T_cdo[0], dt, episode, title=ex, inspect=inspect),
        trajectories(
            examples,
            T_cdo,
            paths,
            title=ex if B == 1 else _pooled_label(batch, objects, B),
            trial_labels=trial_labels,
            inspect=inspect,
        ),
        uncertainty(
            scores,
            unc,
            adverse=np.asarray(batch.adverse),
            title=_pooled_label(batch, objects),
            inspect=inspect,
        ),
    ]
