"""What every experiment shares: sizes, the command line, episodes in full, per-step statistics."""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import camera, control, evaluation, metrics, servo

OBJECTS = ("zigzag", "pipe", "gear", "cat", "connector")
QUICK_OBJECTS = ("gear",)
CONDITIONS = ("normal", "adverse")
QUICK_CFG = servo.EpisodeConfig(steps=150)
"""The one episode configuration of every quick run (tests/test_evaluation.py uses the same)."""
QUICK_CHUNK = 4
FULL_CFG = servo.EpisodeConfig()
FULL_CHUNK = 1024
IMAGE = (640, 480)
RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")

PAPER_TABLE1 = {
    "source": "paper .tex, Table I (tab_results), real robot, PVNet keypoints; SR and LR also in "
    "/work/shared/CONVENTIONS.md ('Paper's Table I'); TE/RE only in the paper",
    "normal": {
        "ibvs": dict(sr=0.8781, te_mm=(3.27, 1.72), re_deg=(3.91, 2.69), lr=(1.25, 0.36)),
        "pbvs": dict(sr=0.8415, te_mm=(3.66, 1.76), re_deg=(3.98, 3.81), lr=(1.29, 0.58)),
        "ekf": dict(sr=0.9512, te_mm=(3.17, 1.45), re_deg=(3.81, 2.68), lr=(1.11, 0.15)),
    },
    "adverse": {
        "ibvs": dict(sr=0.5217, te_mm=(4.91, 4.09), re_deg=(6.15, 3.98), lr=(1.68, 0.78)),
        "pbvs": dict(sr=0.4058, te_mm=(5.53, 4.08), re_deg=(6.44, 4.16), lr=(1.92, 1.02)),
        "ekf": dict(sr=0.8261, te_mm=(3.99, 2.72), re_deg=(5.70, 3.98), lr=(1.18, 0.23)),
    },
}
PAPER_PEARSON = 0.81  # paper Fig. 7 caption: one episode


def enable_compilation_cache() -> None:
    """The persistent XLA cache ``jaxvs evaluate`` uses (:func:`jaxvs.cache.enable`)."""
    from jaxvs.cache import enable_compilation_cache as enable

    enable()


def start(args):
    """What every experiment does once its arguments are parsed: the persistent compilation
    cache on, its :class:`Sizes` and a :class:`Timer`. Returns ``(sizes, timer)``."""
    enable_compilation_cache()
    return Sizes(args.quick), Timer()


def keys(seed: int):
    """``(k_batch, k_run)``: the trial key and the run key that ``evaluation.evaluate`` (and so
    ``jaxvs evaluate --seed``) derives from ``seed``. An experiment that makes its trials with
    the first and runs them with the second runs Table I's very trials, scenes and noise (each
    trial's keys depend on the trial alone: ``evaluation.trial_keys``)."""
    k_batch, k_run = jax.random.split(jax.random.PRNGKey(seed))
    return k_batch, k_run


def trial_batch(args, sizes):
    """The experiment's trials: its objects x both conditions x ``sizes.trials``, Table I's at
    the same seed (:func:`keys`)."""
    from jaxvs import evaluation

    return evaluation.make_batch(keys(args.seed)[0], sizes.objects, list(CONDITIONS), sizes.trials)


def parser(name: str, doc: str, condition: bool = False) -> argparse.ArgumentParser:
    """The experiments' command line: ``--quick``, ``--out``, ``--seed`` and, with
    ``condition``, ``--condition`` (one of :data:`CONDITIONS`, default normal)."""
    p = argparse.ArgumentParser(prog=f"python -m experiments.{name}", description=doc)
    p.add_argument("--quick", action="store_true", help="test-suite size (minutes on a CPU)")
    p.add_argument("--out", default=os.path.join(RESULTS, name), help="output folder")
    p.add_argument("--seed", type=int, default=0)
    if condition:
        p.add_argument("--condition", choices=list(CONDITIONS), default="normal")
    return p


class Sizes:
    """Objects, trials, episode configuration and chunk of a run."""

    def __init__(self, quick: bool, trials_full: int = 30, trials_quick: int = 5):
        self.quick = quick
        self.objects = list(QUICK_OBJECTS if quick else OBJECTS)
        self.trials = trials_quick if quick else trials_full
        self.cfg = QUICK_CFG if quick else FULL_CFG
        self.chunk = QUICK_CHUNK if quick else FULL_CHUNK

    def as_dict(self) -> dict:
        return dict(
            quick=self.quick,
            objects=self.objects,
            trials_per_object_and_condition=self.trials,
            steps=self.cfg.steps,
            dt=self.cfg.dt,
            chunk=self.chunk,
        )


def episodes(method, batch, key, sizes: Sizes, options=None):
    """Scores (dict of (B,) arrays) and EVERY episode recorded in full (NumPy tree, leading B).

    Quick: each trial in turn is rotated to the front of a chunk-sized batch and run with
    ``keep=1``, so the program is the very one ``evaluation.evaluate`` compiled (no new compile;
    the other episodes of that chunk are wasted work, cheap at quick sizes). Full: chunks with
    ``keep`` = the chunk (one extra compile, no wasted work). Each trial runs on its own key
    (``evaluation.trial_keys(key, batch.trial_id)``), so with ``evaluate``'s run key its episode
    is the one ``evaluate`` scored.
    """
    B = batch.X_o.shape[0]
    scores, eps = [], []
    if sizes.quick:
        n = min(sizes.chunk, B)
        for i in range(B):
            idx = (jnp.arange(n) + i) % B
            sub = jax.tree.map(lambda x, idx=idx: x[idx], batch)
            sc, ex = evaluation.run_method(
                method, sub, key, cfg=sizes.cfg, chunk=sizes.chunk, keep=1, options=options
            )
            scores.append({k: v[:1] for k, v in sc.items()})
            eps.append(ex)
    else:
        step = min(sizes.chunk, B)
        for s in range(0, B, step):
            sub = jax.tree.map(lambda x, s=s: x[s : s + step], batch)
            sc, ex = evaluation.run_method(
                method,
                sub,
                key,
                cfg=sizes.cfg,
                chunk=step,
                keep=sub.X_o.shape[0],
                options=options,
            )
            scores.append(sc)
            eps.append(ex)
    cat = lambda *x: np.concatenate(x, 0)  # noqa: E731
    return {k: cat(*[s[k] for s in scores]) for k in scores[0]}, jax.tree.map(cat, *eps)


@jax.jit
def _true_velocity(T_co, T_cdo, gain):
    """(B, T, 6) the PBVS law at the true pose."""
    f = lambda T, Td: control.pbvs_velocity(T, Td, gain)  # noqa: E731
    return jax.vmap(lambda Ts, Td: jax.vmap(lambda T: f(T, Td))(Ts))(T_co, T_cdo)


def velocity_errors(eps, T_cdo, gain: float = 1.0):
    """Per step (B, T): predicted uncertainty ``sqrt(tr Sigma_v)``, actual error
    ``|v - s v_true|`` (as ``evaluation`` computes it), and the squared Mahalanobis distance of
    the unscaled error ``(v - s v_true) / s`` under ``Sigma_v``; NaN where undefined."""
    v_true = np.asarray(_true_velocity(jnp.asarray(eps.T_co), jnp.asarray(T_cdo), gain), float)
    s = np.asarray(eps.scale, float)[..., None]
    e = np.asarray(eps.v, float) - v_true * s
    unc = np.sqrt(np.maximum(np.trace(np.asarray(eps.Sigma_v, float), axis1=-2, axis2=-1), 0.0))
    S = np.asarray(eps.Sigma_v, float)
    S = 0.5 * (S + np.swapaxes(S, -1, -2))
    e_u = e / np.maximum(s, 1e-12)
    d2 = np.full(e.shape[:-1], np.nan)
    good = np.isfinite(S).all((-1, -2)) & (
        np.linalg.eigvalsh(np.where(np.isfinite(S), S, 0))[..., 0] > 0
    )
    sol = np.linalg.solve(np.where(good[..., None, None], S, np.eye(6)), e_u[..., None])[..., 0]
    d2 = np.where(good, np.sum(e_u * sol, -1), np.nan)
    return unc, np.linalg.norm(e, axis=-1), d2


def chi2_cdf(x, dof: int):
    """Chi-square CDF for an even ``dof`` of any size, at ``x`` (a float or an array): one minus
    the closed-form upper tail ``sum_{k < dof/2} Poisson(k; x/2)``, summed in log space so that
    a large ``dof`` (the mean of hundreds of NEES values) does not overflow."""
    if dof % 2 or dof <= 0:
        raise ValueError(f"dof must be even and positive, got {dof}")
    h = np.maximum(np.asarray(x, float), 1e-300)[..., None] / 2.0
    k = np.arange(dof // 2)
    lp = -h + k * np.log(h) - np.array([math.lgamma(i + 1.0) for i in k])
    m = lp.max(-1, keepdims=True)
    out = 1.0 - np.exp(m[..., 0]) * np.exp(lp - m).sum(-1)
    return np.where(np.asarray(x, float) > 0, out, 0.0)


@functools.cache
def chi2_quantile(p: float, dof: int) -> float:
    """Chi-square quantile for an even ``dof`` (:func:`chi2_cdf`, bisection)."""
    lo, hi = 0.0, dof + 40.0 * math.sqrt(2.0 * dof) + 100.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if float(chi2_cdf(mid, dof)) < p else (lo, mid)
    return 0.5 * (lo + hi)


def pearson(a, b) -> float | None:
    a, b = np.asarray(a, float), np.asarray(b, float)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.std(a[ok]) == 0 or np.std(b[ok]) == 0:
        return None
    return float(np.corrcoef(a[ok], b[ok])[0, 1])


def _in_image(T, X, K, size):
    """(..., N) bool: model keypoints X (B, N, 3) in the image at poses T (B, ..., 4, 4)."""
    extra = T.ndim - 3
    Xb = X.reshape(X.shape[:1] + (1,) * extra + X.shape[1:])
    p = np.einsum("...ij,...nj->...ni", T[..., :3, :3], Xb) + T[..., None, :3, 3]
    z = p[..., 2]
    zs = np.where(z > 1e-6, z, 1.0)
    u = K[0, 0] * p[..., 0] / zs + K[0, 2]
    v = K[1, 1] * p[..., 1] / zs + K[1, 2]
    return (z > 1e-6) & (u >= 0) & (u < size[0]) & (v >= 0) & (v < size[1])


def keypoints_out_of_view(eps, X_o, K, T_cdo=None, size=IMAGE):
    """(B, T) bool: some keypoint of the part projects outside the image (or behind the camera)
    at the true pose. With ``T_cdo`` (B, 4, 4), keypoints already outside the image at the
    desired pose are not counted (an excursion is leaving the view the task asks for)."""
    X = np.asarray(X_o, float)
    Kn = np.asarray(K, float)
    inside = _in_image(np.asarray(eps.T_co, float), X, Kn, size)  # (B, T, N)
    if T_cdo is not None:
        want = _in_image(np.asarray(T_cdo, float), X, Kn, size)  # (B, N)
        inside = inside | ~want[:, None, :]
    return ~inside.all(-1)


def desired_view_clipped(X_o, K, T_cdo, size=IMAGE):
    """(B,) bool: some keypoint is outside the image at the desired pose."""
    return ~_in_image(
        np.asarray(T_cdo, float), np.asarray(X_o, float), np.asarray(K, float), size
    ).all(-1)


def box_clearance(points, centre, half, C, valid):
    """Distance (..., ) from points (..., 3) to the nearest valid oriented box (M boxes), m;
    0 inside a box, +inf without boxes."""
    d_l = np.einsum("...mji,...mj->...mi", C, points[..., None, :] - centre)
    q = np.maximum(np.abs(d_l) - half, 0.0)
    dist = np.linalg.norm(q, axis=-1)
    return np.min(np.where(valid, dist, np.inf), axis=-1)


def camera_centres(T_co) -> np.ndarray:
    return np.asarray(metrics.camera_centre(jnp.asarray(T_co)), float)


def intrinsics():
    return np.asarray(evaluation.intrinsics(), float)


def finite(x):
    """JSON-safe float (None for NaN/inf)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def finish(out: str, name: str, data: dict, timer) -> int:
    """An experiment's last lines: ``data["seconds"]`` from ``timer``, ``data`` written as
    ``out/name`` (:func:`write_json`) and the path printed; returns the exit code 0."""
    data["seconds"] = timer()
    path = write_json(out, name, data)
    print(f"wrote {path} ({data['seconds']} s)")
    return 0


def weights_sha256(name: str) -> str:
    """SHA-256 of part ``name``'s shipped weights file (which file a result was made with)."""
    from keypoint_net import weights

    return file_sha256(weights.resolve(name))


def file_sha256(path) -> str:
    """SHA-256 of the file ``path`` (a second stage's weights, say)."""
    import hashlib
    from pathlib import Path

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def write_json(out: str, name: str, data: dict) -> str:
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, name)
    with open(path, "w") as f:
        json.dump(data, f, indent=2, default=_default)
    return path


def _default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot


class Timer:
    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self) -> float:
        return round(time.perf_counter() - self.t0, 1)


__all__ = [
    "OBJECTS",
    "CONDITIONS",
    "PAPER_TABLE1",
    "PAPER_PEARSON",
    "Sizes",
    "episodes",
    "velocity_errors",
    "chi2_cdf",
    "chi2_quantile",
    "pearson",
    "keypoints_out_of_view",
    "box_clearance",
    "camera_centres",
    "intrinsics",
    "camera",
]
