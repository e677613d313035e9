"""Test cases for model-based edge refinement: held-out renders of a part and perturbed start poses.

Shared by ``benchmarks/visp_mbt.py`` (ViSP's ``vpMbEdgeTracker`` against ``jaxvs.edges.refine``)
and ``tests/test_edges_visp.py``, so that every method sees the same images and the same starts.

A case is one 640 x 480 render of ``keypoint_net.render.Renderer`` (domain randomised: background
textures, distractors, lights, noise, blur; occluders on or off) with its true pose ``T_true``,
and a start pose ``T_start``: ``T_true`` perturbed by a twist of random direction whose size is
set, by bisection, so that the start's keypoint error (:func:`keypoint_rms_px`) is a target drawn
uniformly in ``start_px``. The perturbation acts about the part's bounding-box centre with the
camera's axes (translation in the camera frame, rotation about the centre), the rotation axis and
the translation direction uniform on the sphere, mixed with a uniform weight ``m``:
``xi = [m (d / 2) u_t, (1 - m) u_r] s``, ``d`` the part's diameter (a rotation of 1 rad then
moves the part's rim about as far as a translation of ``d / 2``), ``s`` the bisected scale.

The error metric everywhere is :func:`keypoint_rms_px`: the RMS over ALL model keypoints
(``obj.keypoints``, the bounding-box centre included; visible, occluded or outside the image
alike) of the image distance between their projections under two poses, pixels.

Seeds: renders use the dataset seed ``SEED`` = 40000 by default, never used by the keypoint
pipeline (training renders use the data seed, 0 by default; calibration ``seed + 10000``;
evaluation ``seed + 20000``; ``keypoint_net/pipeline.py``). Case ``i`` is render ``(seed, i)`` and
its start comes from ``numpy.random.default_rng([seed, i, 0xED6E])``: ``cases`` is a pure function
of its arguments, and the normal and occluded cases of one ``(part, seed)`` share the true poses
(the renderer draws the pose before the occluders).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxvs import objects

__all__ = ["SEED", "Case", "cases", "keypoint_rms_px", "perturb", "project", "restarted"]

SEED = 40_000  # render dataset seed of the edge cases (module docstring)
_START_TAG = 0xED6E  # mixed into the start-pose generator's seed
_RESTART_TAG = 0x7EAC  # the same, for restarted cases


@dataclasses.dataclass(frozen=True, eq=False)
class Case:
    """One held-out render and a start pose.

    Attributes:
      rgb: (H, W, 3) uint8 image.
      K: (3, 3) float64 intrinsics, pixels (principal point ``((W - 1) / 2, (H - 1) / 2)``).
      T_true: (4, 4) float64 true pose ``T_co``, metres.
      T_start: (4, 4) float64 start pose, metres.
      start_px: keypoint error of ``T_start`` against ``T_true`` (:func:`keypoint_rms_px`), px.
      index: render index in the dataset ``seed``.
      occlusion: fraction of the part's silhouette hidden (occluders or distractors).
    """

    rgb: np.ndarray
    K: np.ndarray
    T_true: np.ndarray
    T_start: np.ndarray
    start_px: float
    index: int = 0
    occlusion: float = 0.0


def project(T_co: np.ndarray, X_o: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel projections ``(u, v)`` (..., N, 2) of object points ``X_o`` (N, 3), m, under poses
    ``T_co`` (..., 4, 4); depths are clipped at 1e-9 m (points behind the camera stay finite)."""
    T = np.asarray(T_co, np.float64)
    X = np.asarray(X_o, np.float64)
    p = np.einsum("...ij,nj->...ni", T[..., :3, :3], X) + T[..., None, :3, 3]
    z = np.maximum(p[..., 2], 1e-9)
    K = np.asarray(K, np.float64)
    u = K[0, 0] * p[..., 0] / z + K[0, 2]
    v = K[1, 1] * p[..., 1] / z + K[1, 2]
    return np.stack([u, v], axis=-1)


def keypoint_rms_px(T_a: np.ndarray, T_b: np.ndarray, X_o: np.ndarray, K: np.ndarray) -> np.ndarray:
    """RMS over all keypoints ``X_o`` (N, 3), m, of ``|proj(T_a X) - proj(T_b X)|``, pixels.

    ``T_a`` and ``T_b`` are (..., 4, 4) poses ``T_co`` (broadcast); returns shape ``(...)`` (a
    float64 scalar array for single poses). Every keypoint counts, visible or not.
    """
    d = project(T_a, X_o, K) - project(T_b, X_o, K)
    return np.sqrt(np.mean(np.sum(d * d, axis=-1), axis=-1))


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential of ``xi = [rho, phi]`` (6,) (CONVENTIONS.md), float64."""
    rho, phi = xi[:3], xi[3:]
    t = float(np.linalg.norm(phi))
    W = _hat(phi)
    if t < 1e-8:
        R, J = np.eye(3) + W, np.eye(3) + W / 2
    else:
        R = np.eye(3) + math.sin(t) / t * W + (1 - math.cos(t)) / t**2 * W @ W
        J = np.eye(3) + (1 - math.cos(t)) / t**2 * W + (t - math.sin(t)) / t**3 * W @ W
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, J @ rho
    return T


def perturb(T_co: np.ndarray, xi: np.ndarray, centre_o: np.ndarray) -> np.ndarray:
    """``T_co`` moved by the twist ``xi = [rho, phi]`` (6,) (m, rad) in a frame at the object
    point ``centre_o`` (3,) with the camera's axes: ``T_c^-1 exp(xi) T_c T_co``, ``T_c`` the
    translation by minus the centre's camera coordinates."""
    T_co = np.asarray(T_co, np.float64)
    c = T_co[:3, :3] @ np.asarray(centre_o, np.float64) + T_co[:3, 3]
    T_c, T_ci = np.eye(4), np.eye(4)
    T_c[:3, 3], T_ci[:3, 3] = -c, c
    return T_ci @ _exp(np.asarray(xi, np.float64)) @ T_c @ T_co


def _start_range(start_px) -> tuple[float, float]:
    """``start_px`` (a number, or (min, max)) as (min, max), checked."""
    lo, hi = (float(start_px),) * 2 if np.isscalar(start_px) else map(float, start_px)
    if not 0 < lo <= hi:
        raise ValueError(f"start_px must be 0 < min <= max, got {start_px!r}")
    return lo, hi


def _draw(rng: np.random.Generator, lo: float, hi: float) -> float:
    """A target start error uniform in [lo, hi] (no draw where the range is one value)."""
    return rng.uniform(lo, hi) if hi > lo else lo


def _start_pose(
    rng: np.random.Generator, T_true: np.ndarray, obj: objects.ObjectModel, K: np.ndarray,
    target_px: float,
) -> tuple[np.ndarray, float]:  # fmt: skip
    """A start pose at keypoint error ``target_px`` from ``T_true`` (module docstring)."""
    X = np.asarray(obj.keypoints, np.float64)
    u_t, u_r = rng.normal(size=3), rng.normal(size=3)
    u_t /= np.linalg.norm(u_t)
    u_r /= np.linalg.norm(u_r)
    m = rng.uniform()
    direction = np.concatenate([m * obj.diameter / 2 * u_t, (1 - m) * u_r])
    centre = X[-1]

    def err(s: float) -> float:
        return float(keypoint_rms_px(perturb(T_true, s * direction, centre), T_true, X, K))

    lo, hi = 0.0, 1e-3
    while err(hi) < target_px:
        lo, hi = hi, 2 * hi
        if hi > 1e3:  # pragma: no cover - an unreachable target (a part far off in the image)
            raise RuntimeError(f"cannot reach a start error of {target_px} px")
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if err(mid) < target_px else (lo, mid)
        if hi - lo < 1e-12 * hi:
            break
    T = perturb(T_true, hi * direction, centre)
    return T, float(keypoint_rms_px(T, T_true, X, K))


def cases(
    part: objects.ObjectModel | str,
    n: int,
    *,
    occluded: bool = False,
    seed: int = SEED,
    start_px: float | tuple[float, float] = (3.0, 8.0),
    distance: tuple[float, float] = (0.1, 0.3),
    width: int = 640,
    height: int = 480,
) -> list[Case]:
    """``n`` held-out renders of ``part`` with start poses (module docstring).

    Args:
      part: an :class:`jaxvs.objects.ObjectModel` or a built-in part's name.
      n: number of cases (renders ``0 .. n - 1`` of the dataset ``seed``).
      occluded: occluders on every render (``Renderer.sample(occlude=True)``), else none.
      seed: render dataset seed (default :data:`SEED`, distinct from the training seeds).
      start_px: (min, max) of the start's keypoint error, px, drawn uniformly per case (a basin
        curve uses e.g. (6, 40)); a single number fixes it.
      distance: (min, max) depth of the part's centre, m.
      width, height: image size, px (``fovy`` stays at the renderer's default: f = 615.6 px at
        480 rows).

    Returns:
      ``n`` :class:`Case` s; the same arguments give the same cases.
    """
    from keypoint_net import render

    obj = objects.get(part) if isinstance(part, str) else part
    lo, hi = _start_range(start_px)
    cfg = render.RenderConfig(
        height=height, width=width, distance=tuple(map(float, distance)),
        p_occlude=1.0 if occluded else 0.0,
    )  # fmt: skip
    out = []
    with render.Renderer(obj, cfg) as r:
        K = np.asarray(r.K, np.float64)
        for i in range(int(n)):
            s = r.sample(seed, i, occlude=bool(occluded))
            rng = np.random.default_rng([int(seed), i, _START_TAG])
            T_start, achieved = _start_pose(rng, s.T_co, obj, K, _draw(rng, lo, hi))
            out.append(Case(s.rgb, K.copy(), np.asarray(s.T_co, np.float64), T_start, achieved,
                            i, float(s.occlusion)))  # fmt: skip
    return out


def restarted(
    cs: list[Case], part: objects.ObjectModel | str, start_px: float | tuple[float, float],
    seed: int = SEED,
) -> list[Case]:  # fmt: skip
    """The same renders as ``cs`` with new start poses, drawn as :func:`cases` draws them at
    keypoint errors uniform in ``start_px`` (e.g. (1, 3): a tracking filter's prior), from
    ``numpy.random.default_rng([seed, index, tag])`` with a tag of their own."""
    obj = objects.get(part) if isinstance(part, str) else part
    lo, hi = _start_range(start_px)
    out = []
    for c in cs:
        rng = np.random.default_rng([int(seed), c.index, _RESTART_TAG])
        T_start, achieved = _start_pose(rng, c.T_true, obj, c.K, _draw(rng, lo, hi))
        out.append(dataclasses.replace(c, T_start=T_start, start_px=achieved))
    return out
