"""Figures of an evaluation (matplotlib, Agg): the paper's Fig. 5 d-f, Fig. 6 and Fig. 7."""

from __future__ import annotations

import os

import numpy as np

from jaxvs import metrics

__all__ = ["episode_errors", "trajectories", "uncertainty"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _take(tree, i):
    import jax

    return jax.tree.map(lambda x: np.asarray(x)[i], tree)


def episode_errors(examples: dict, T_cdo, dt: float, path: str) -> str:
    """Pose error and velocity over time, one column per method (Fig. 5 d-e)."""
    plt = _plt()
    methods = list(examples)
    fig, ax = plt.subplots(2, len(methods), figsize=(4.2 * len(methods), 6), squeeze=False)
    for j, m in enumerate(methods):
        ep = _take(examples[m], 0)
        n = max(int(ep.steps_run), 1)
        tt = np.arange(n) * dt
        te = np.asarray(metrics.translation_error(ep.T_co[:n], T_cdo)) * 1000
        re = np.rad2deg(np.asarray(metrics.rotation_error(ep.T_co[:n], T_cdo)))
        ax[0, j].plot(tt, te, label="TE (mm)")
        ax[0, j].plot(tt, re, label="RE (deg)")
        ax[0, j].set_title(f"{m}: pose error")
        ax[0, j].legend()
        for i, name in enumerate(["vx", "vy", "vz", "wx", "wy", "wz"]):
            ax[1, j].plot(tt, ep.v[:n, i], label=name)
        ax[1, j].set_title(f"{m}: velocity (m/s, rad/s)")
        ax[1, j].set_xlabel("time (s)")
        ax[1, j].legend(ncol=2, fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def trajectories(examples: dict, T_cdo_batch, path: str) -> str:
    """3D camera-centre trajectories (object frame) against the straight line to the desired
    camera centre (Fig. 5 f, Fig. 6)."""
    plt = _plt()
    methods = list(examples)
    fig = plt.figure(figsize=(4.5 * len(methods), 4.5))
    for j, m in enumerate(methods):
        ax = fig.add_subplot(1, len(methods), j + 1, projection="3d")
        eps = examples[m]
        B = np.asarray(eps.T_co).shape[0]
        for i in range(B):
            ep = _take(eps, i)
            n = max(int(ep.steps_run), 1)
            p = np.asarray(metrics.camera_centre(ep.T_co[:n]))
            goal = np.asarray(metrics.camera_centre(T_cdo_batch[i]))
            line = ax.plot(p[:, 0], p[:, 1], p[:, 2], lw=1.2)[0]
            ax.plot(*np.stack([p[0], goal]).T, ls="--", color=line.get_color(), lw=0.8)
            ax.scatter(*goal, color=line.get_color(), marker="*", s=30)
        ax.scatter([0], [0], [0], color="k", marker="s", s=20)
        ax.set_title(f"{m}: camera path vs straight line")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def uncertainty(scores: dict, path: str) -> str:
    """Per-episode mean predicted velocity uncertainty against mean actual velocity error, and the
    distribution of per-episode Pearson r (Fig. 7)."""
    plt = _plt()
    methods = [m for m in scores if np.any(scores[m]["mean_unc"] > 0)]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for m in methods:
        s = scores[m]
        r = metrics.pearson(s["mean_unc"], s["mean_err"])
        ax[0].scatter(
            s["mean_unc"], s["mean_err"], s=8, alpha=0.6, label=f"{m} (pooled r={float(r):.2f})"
        )
        ax[1].hist(
            s["pearson_unc"],
            bins=20,
            alpha=0.5,
            label=f"{m} (median {np.median(s['pearson_unc']):.2f})",
        )
    ax[0].set_xlabel("predicted sqrt(tr Sigma_v)")
    ax[0].set_ylabel("actual |v - v_true|")
    ax[0].set_xscale("log")
    ax[0].set_yscale("log")
    ax[0].legend(fontsize=8)
    ax[1].set_xlabel("per-episode Pearson r")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def all_figures(examples, scores, batch, dt, out_dir) -> list[str]:
    os.makedirs(out_dir, exist_ok=True)
    T_cdo = np.asarray(batch.scenario.T_cdo)
    return [
        episode_errors(examples, T_cdo[0], dt, os.path.join(out_dir, "episode.png")),
        trajectories(examples, T_cdo, os.path.join(out_dir, "trajectories.png")),
        uncertainty(scores, os.path.join(out_dir, "uncertainty.png")),
    ]
