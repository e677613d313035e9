"""Evaluation metrics (paper Section VI-C; CONVENTIONS.md, "Evaluation protocol").

Pose metrics take object poses in camera frames, ``T_co`` (..., 4, 4), and broadcast over leading
batch dimensions; lengths are in metres, angles in radians, velocities in m/s and rad/s.

- ``ADD = mean_i |T_est X_i - T_gt X_i|`` and ``ADD-S = mean_i min_j |T_est X_i - T_gt X_j|``
  (Hinterstoisser et al. 2012; BOP) over model points ``X`` (N, 3), ``N >= 1``.
- ``T_cdc = T_cdo T_co^-1`` (current camera to desired camera): ``TE = |t_cdc|``,
  ``RE = |log(C_cdc)|``.
- ``LR`` = camera-centre path length over the straight-line distance from start to desired
  (the camera-centre path of the geodesic PBVS law of CONVENTIONS.md is that straight line).
- ``SR``: a trial succeeds when its final velocity is near zero and
  ``ADD(T_co_final, T_cdo) < add_frac * diameter``; SR comes with a Wilson score interval.
  :func:`camera_success` is a rule on the camera pose alone beside it: ``TE <= te_max`` and
  ``RE <= re_max_deg``.

Everything but :func:`summarize` (which builds a JSON-friendly dict of Python floats) is
jittable and returns no NaN for finite inputs; a non-finite pose or point gives a non-finite
metric (NaN or inf, never a silent 0) and a failed :func:`success` and :func:`camera_success`.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _precision, se3, so3
from jaxvs._checks import as_float, bool_mask, concrete_values, same_dim

__all__ = [
    "add",
    "add_s",
    "translation_error",
    "rotation_error",
    "camera_centre",
    "path_length",
    "length_ratio",
    "success",
    "camera_success",
    "wilson_interval",
    "mcnemar",
    "mcnemar_detectable",
    "mcnemar_power",
    "pearson",
    "summarize",
    "V_TOL_LIN",
    "V_TOL_ANG",
]

V_TOL_LIN = 5e-3
"""Default final translational speed below which a trial counts as stopped, m/s."""
V_TOL_ANG = 2e-2
"""Default final angular speed below which a trial counts as stopped, rad/s (about 1.1 deg/s)."""


def _safe_sqrt(sq):
    """``sqrt`` of a non-negative array with a zero (not NaN) gradient at 0; NaN stays NaN."""
    zero = sq == 0
    return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, sq)))


def _norm(x, axis=-1):
    """Euclidean norm with a zero (not NaN) gradient at the origin."""
    return _safe_sqrt(jnp.sum(x * x, axis=axis))


def _model_points(T_est, T_gt, points):
    T_est = as_float(T_est, "T_est", (4, 4), batch=True)
    T_gt = as_float(T_gt, "T_gt", (4, 4), batch=True)
    points = as_float(points, "points", ("N", 3))
    if points.shape[0] == 0:
        raise ValueError("points must have at least one row (N >= 1), got shape (0, 3)")
    dtype = jnp.result_type(T_est, T_gt, points)
    points = points.astype(dtype)
    p_est = se3.transform(T_est.astype(dtype)[..., None, :, :], points)  # (..., N, 3)
    p_gt = se3.transform(T_gt.astype(dtype)[..., None, :, :], points)
    return p_est, p_gt


def add(T_est, T_gt, points):
    """ADD (...,), m: ``mean_i |T_est X_i - T_gt X_i|`` over model points ``points`` (N, 3),
    ``N >= 1``."""
    p_est, p_gt = _model_points(T_est, T_gt, points)
    return jnp.mean(_norm(p_est - p_gt), axis=-1)


def add_s(T_est, T_gt, points):
    """ADD-S (...,), m: ``mean_i min_j |T_est X_i - T_gt X_j|`` (symmetric objects).

    O(N^2) memory and time (all pairwise distances); subsample dense meshes beforehand.
    """
    p_est, p_gt = _model_points(T_est, T_gt, points)
    d2 = jnp.sum(jnp.square(p_est[..., :, None, :] - p_gt[..., None, :, :]), axis=-1)
    return jnp.mean(_safe_sqrt(jnp.min(d2, axis=-1)), axis=-1)


def _T_cdc(T_co, T_cdo):
    T_co = as_float(T_co, "T_co", (4, 4), batch=True)
    T_cdo = as_float(T_cdo, "T_cdo", (4, 4), batch=True)
    dtype = jnp.result_type(T_co, T_cdo)
    return T_cdo.astype(dtype) @ se3.inverse(T_co.astype(dtype))


def translation_error(T_co, T_cdo):
    """TE (...,), m: ``|t_cdc|`` with ``T_cdc = T_cdo T_co^-1``."""
    return _norm(_T_cdc(T_co, T_cdo)[..., :3, 3])


def rotation_error(T_co, T_cdo):
    """RE (...,), rad in ``[0, pi]``: ``|log(C_cdc)|`` (so3.log) with ``T_cdc = T_cdo T_co^-1``."""
    return _norm(so3.log(_T_cdc(T_co, T_cdo)[..., :3, :3]))


def camera_centre(T_co):
    """Camera centre in the object frame, ``-C_co^T t_co`` (..., 3), m (translation of T_oc)."""
    return se3.inverse(as_float(T_co, "T_co", (4, 4), batch=True))[..., :3, 3]


def path_length(positions, mask=None):
    """Length (scalar), m, of the polyline through ``positions`` (T, 3).

    ``sum_k |p_{k+1} - p_k|``. With ``mask`` (T,) bool, only the samples where it is True are
    joined, in order (a masked sample is skipped, not a break: the polyline goes from the last
    valid sample to the next one), so padded, frozen or non-finite steps after an episode ended
    add nothing. Fewer than two valid samples give 0.
    """
    positions = as_float(positions, "positions", ("T", 3))
    T = positions.shape[0]
    mask = bool_mask(mask, T)
    if T < 2:
        return jnp.zeros((), positions.dtype)
    p = jnp.where(mask[:, None], positions, 0.0)
    idx = jnp.where(mask, jnp.arange(T), -1)
    last = jax.lax.cummax(idx)  # index of the latest valid sample at or before k
    prev = last[:-1]  # latest valid sample strictly before k + 1
    seg = _norm(p[1:] - p[jnp.maximum(prev, 0)])
    use = mask[1:] & (prev >= 0)
    return jnp.sum(jnp.where(use, seg, 0.0))


def length_ratio(positions, p_start, p_desired, mask=None, *, eps=1e-9):
    """LR (scalar): :func:`path_length` over ``max(|p_desired - p_start|, eps)``.

    ``positions`` (T, 3) camera centres in a fixed frame (e.g. :func:`camera_centre`),
    ``p_start``, ``p_desired`` (3,) in the same frame. The denominator is clamped at ``eps``
    (1e-9 m) so that the value is finite: a pure rotation (start and desired centres equal) gives
    a huge ratio for any translation and 0 for none, which callers should treat as undefined.
    A non-finite ``p_start``, ``p_desired`` or path gives NaN.
    """
    p_start = as_float(p_start, "p_start", (3,))
    p_desired = as_float(p_desired, "p_desired", (3,))
    length = path_length(positions, mask)
    straight = jnp.maximum(_norm(p_desired - p_start), eps)
    finite = jnp.isfinite(length) & jnp.isfinite(straight)
    ratio = length / jnp.where(finite, straight, 1.0)
    return jnp.where(finite, ratio, jnp.nan).astype(length.dtype)


def success(
    v_final,
    T_co_final,
    T_cdo,
    points,
    diameter,
    v_tol_lin=V_TOL_LIN,
    v_tol_ang=V_TOL_ANG,
    add_frac=0.1,
):
    """Servo success (...,) bool: stopped and accurate (paper Section VI-C).

    ``|v_final[:3]| < v_tol_lin`` (m/s) and ``|v_final[3:]| < v_tol_ang`` (rad/s) and
    ``ADD(T_co_final, T_cdo) < add_frac * diameter`` (m). The ADD compares where the model
    points appear in the final camera with where they appear in the desired camera, i.e. the
    final camera pose against the desired one. Non-finite inputs give False.

    The defaults (5 mm/s, 0.02 rad/s) correspond, for gains of 0.5-1 1/s, to residual errors of
    5-10 mm and 1-2 degrees, the scale of the 10 % ADD gate for objects of 5-10 cm.
    """
    v_final = as_float(v_final, "v_final", (6,), batch=True)
    add_err = add(T_co_final, T_cdo, points)
    lin = _norm(v_final[..., :3])
    ang = _norm(v_final[..., 3:])
    return (lin < v_tol_lin) & (ang < v_tol_ang) & (add_err < add_frac * diameter)


def _camera_limits(te_max, re_max_deg):
    """Check the thresholds of :func:`camera_success` where they are concrete: ``te_max`` finite
    and > 0 (m), ``re_max_deg`` in ``(0, 180]`` (degrees), or a ValueError naming the argument.
    Traced values pass unchecked."""
    te = concrete_values(te_max, "te_max")
    if te is not None and not np.all(np.isfinite(te) & (te > 0.0)):
        raise ValueError(f"te_max must be a finite number > 0 (m), got {te_max!r}")
    re = concrete_values(re_max_deg, "re_max_deg")
    if re is not None and not np.all((re > 0.0) & (re <= 180.0)):
        raise ValueError(f"re_max_deg must be in (0, 180] (degrees), got {re_max_deg!r}")


def camera_success(T_co_final, T_cdo, te_max=0.010, re_max_deg=5.0):
    """Camera-pose success (...,) bool: the final camera is within ``te_max`` and ``re_max_deg``
    of the desired camera.

    ``TE <= te_max`` (m) and ``RE <= re_max_deg`` (degrees), with TE and RE of
    ``T_cdc = T_cdo T_co_final^-1`` (:func:`translation_error`, :func:`rotation_error`).
    ``T_co_final`` and ``T_cdo`` (..., 4, 4) broadcast against each other. Unlike
    :func:`success` it asks nothing of the velocity and does not depend on the object's size.
    A non-finite entry anywhere in either pose gives False.

    Raises:
      ValueError: a concrete ``te_max`` that is not finite and > 0, or ``re_max_deg`` outside
        ``(0, 180]`` (traced thresholds are not checked).
    """
    _camera_limits(te_max, re_max_deg)
    te = translation_error(T_co_final, T_cdo)
    re = rotation_error(T_co_final, T_cdo)
    finite = jnp.all(jnp.isfinite(jnp.asarray(T_co_final)), axis=(-2, -1)) & jnp.all(
        jnp.isfinite(jnp.asarray(T_cdo)), axis=(-2, -1)
    )
    return finite & (te <= te_max) & (re <= re_max_deg * (math.pi / 180.0))


def _normal_quantile(confidence):
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return NormalDist().inv_cdf(0.5 + 0.5 * confidence)


def _wilson_centre_half(p, n, z, sqrt):
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2.0 * n)) / denom
    half = z / denom * sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n))
    return centre, half


def wilson_interval(successes, trials, confidence=0.95):
    """Wilson score interval ``(low, high)`` for a binomial proportion ``successes / trials``.

    With ``p = k / n`` and ``z`` the ``(1 + confidence) / 2`` normal quantile::

        centre = (p + z^2 / (2n)) / (1 + z^2 / n),
        half   = z / (1 + z^2 / n) sqrt(p (1 - p) / n + z^2 / (4 n^2)).

    ``confidence`` is a Python float (static). ``successes`` and ``trials`` may be Python
    numbers, NumPy or JAX arrays (elementwise, jittable); ``trials == 0`` gives ``(0, 1)``.
    The interval is clipped to ``[0, 1]``. Concrete counts with ``successes < 0`` or
    ``successes > trials`` raise a ValueError; traced ones are clipped to ``[0, trials]``.
    """
    if not isinstance(successes, jax.core.Tracer) and not isinstance(trials, jax.core.Tracer):
        k_np, n_np = np.asarray(successes, float), np.asarray(trials, float)
        bad = (k_np < 0) | ((k_np > n_np) & (n_np > 0))
        if np.any(bad):
            raise ValueError(
                f"successes must lie in [0, trials], got successes={successes!r}, trials={trials!r}"
            )
    z = _normal_quantile(confidence)
    k = jnp.asarray(successes, dtype=jnp.result_type(float))
    n_raw = jnp.asarray(trials, dtype=k.dtype)
    empty = n_raw <= 0
    n = jnp.where(empty, 1.0, n_raw)
    centre, half = _wilson_centre_half(jnp.clip(k / n, 0.0, 1.0), n, z, jnp.sqrt)
    # The bounds are exactly 0 at k = 0 and 1 at k = n (rounding would leave ~1e-18).
    low = jnp.where(empty | (k <= 0), 0.0, jnp.clip(centre - half, 0.0, 1.0))
    high = jnp.where(empty | (k >= n), 1.0, jnp.clip(centre + half, 0.0, 1.0))
    return low, high


def mcnemar(a, b) -> dict:
    """Exact two-sided McNemar test of two methods run on the same trials (host side).

    Args:
      a, b: (B,) bool: each trial's success under method ``a`` and under method ``b`` (the
        same trials, in the same order).

    Returns ``{"a_only": n10, "b_only": n01, "p": p}``: the discordant pairs (``a`` succeeded
    and ``b`` failed, and the reverse) and the exact two-sided p-value of the hypothesis that
    the two methods succeed equally often, ``p = min(1, 2 P[X <= min(n10, n01)])`` with
    ``X ~ Binomial(n10 + n01, 1/2)`` (1 when no pair is discordant). The concordant pairs carry
    no information about the difference and do not enter.

    Raises:
      ValueError: ``a`` and ``b`` not 1-D of the same length.
    """
    a = np.asarray(a, bool)
    b = np.asarray(b, bool)
    if a.ndim != 1 or a.shape != b.shape:
        raise ValueError(f"a and b must be (B,) of one length, got {a.shape} and {b.shape}")
    n10 = int(np.sum(a & ~b))
    n01 = int(np.sum(~a & b))
    # P[X <= k] in log space: exact for any n, no overflow of the binomial coefficients.
    return {"a_only": n10, "b_only": n01, "p": _mcnemar_p(n10, n01)}


def _mcnemar_p(n10: int, n01: int) -> float:
    n, k = n10 + n01, min(n10, n01)
    if n == 0:
        return 1.0
    logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2)
            for i in range(k + 1)]  # fmt: skip
    return min(1.0, 2.0 * math.fsum(math.exp(x) for x in logs))


def _binom_pmf(n: int, p: float) -> np.ndarray:
    """(n + 1,) the Binomial(n, p) probabilities of 0..n (log space; p in [0, 1])."""
    k = np.arange(n + 1)
    if p <= 0.0 or p >= 1.0:
        return (k == (0 if p <= 0.0 else n)).astype(float)
    lg = np.array([math.lgamma(i + 1) for i in range(n + 1)])
    return np.exp(lg[n] - lg - lg[::-1] + k * math.log(p) + (n - k) * math.log1p(-p))


def mcnemar_power(n: int, p_a_only: float, p_b_only: float, alpha: float = 0.05) -> float:
    """The exact power of :func:`mcnemar` at level ``alpha`` on ``n`` paired trials in which a
    trial is a success of ``a`` alone with probability ``p_a_only`` and of ``b`` alone with
    ``p_b_only`` (the discordant rates; the concordant trials carry no information): the
    probability that its p-value is at most ``alpha``, summed exactly over the number of
    discordant pairs ``D ~ Binomial(n, p_a_only + p_b_only)`` and their split.

    Raises:
      ValueError: ``n`` < 1, a rate outside [0, 1] or their sum above 1, ``alpha`` not in (0, 1).
    """
    if int(n) != n or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    if not (0 <= p_a_only <= 1 and 0 <= p_b_only <= 1 and p_a_only + p_b_only <= 1):
        raise ValueError(
            f"p_a_only, p_b_only must be in [0, 1] with a sum <= 1, got {p_a_only}, {p_b_only}"
        )
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    n, psi = int(n), p_a_only + p_b_only
    if psi == 0:
        return 0.0
    share = p_a_only / psi
    p_d = _binom_pmf(n, psi)
    power = 0.0
    for d in range(1, n + 1):
        if p_d[d] < 1e-15:
            continue
        split = _binom_pmf(d, share)
        reject = [_mcnemar_p(k, d - k) <= alpha for k in range(d + 1)]
        power += p_d[d] * float(np.sum(split[np.asarray(reject)]))
    return float(min(power, 1.0))


def mcnemar_detectable(
    n: int, discordant: float, alpha: float = 0.05, power: float = 0.8, tol: float = 1e-4
) -> float | None:
    """The smallest difference in success rate ``delta = p_a_only - p_b_only`` that
    :func:`mcnemar` detects at level ``alpha`` with probability ``power`` on ``n`` paired trials
    whose discordant rate is ``discordant`` (``p_a_only + p_b_only``), found by bisection on
    :func:`mcnemar_power` (which grows with ``delta`` at a fixed discordant rate); None when even
    ``delta = discordant`` (every discordant pair one way) falls short.

    Raises:
      ValueError: ``discordant`` not in (0, 1], ``power`` not in (0, 1), and as
        :func:`mcnemar_power`.
    """
    if not 0 < discordant <= 1:
        raise ValueError(f"discordant must be in (0, 1], got {discordant}")
    if not 0 < power < 1:
        raise ValueError(f"power must be in (0, 1), got {power}")

    def at(delta):
        return mcnemar_power(n, (discordant + delta) / 2, (discordant - delta) / 2, alpha)

    if at(discordant) < power:
        return None
    lo, hi = 0.0, float(discordant)
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if at(mid) >= power else (mid, hi)
    return hi


def _scaled_to_unit(x):
    """``x * 2^-e`` with ``2^(e-1) <= max|x| < 2^e`` (``x`` unchanged when it is all zero)."""
    _, e = jnp.frexp(jnp.max(jnp.abs(x), initial=0.0))
    return jnp.ldexp(x, -e)


def pearson(a, b, mask=None):
    """Pearson correlation (scalar) of samples ``a``, ``b`` (n,), jittable.

    ``r = sum (a - ma)(b - mb) / sqrt(sum (a - ma)^2 sum (b - mb)^2)`` over the entries where
    ``mask`` (n,) is True and both values are finite. Returns 0 (not NaN) when either sample has
    no variance or fewer than two entries are used; clipped to ``[-1, 1]``.
    """
    a = as_float(a, "a", ("n",))
    b = as_float(b, "b", ("n",))
    same_dim("a", a.shape[0], "b", b.shape[0], "n")
    dtype = jnp.result_type(a, b)
    a, b = a.astype(dtype), b.astype(dtype)
    n = a.shape[0]
    mask = bool_mask(mask, n)
    use = mask & jnp.isfinite(a) & jnp.isfinite(b)
    w = use.astype(dtype)
    count = jnp.sum(w)
    c = jnp.maximum(count, 1.0)
    # Each sample scaled by a power of two near 1 / max|x|: exact (r and every rounding in it
    # are unchanged), and the sums of squares neither overflow nor underflow for any finite data.
    a0 = _scaled_to_unit(jnp.where(use, a, 0.0))
    b0 = _scaled_to_unit(jnp.where(use, b, 0.0))
    da = jnp.where(use, a0 - jnp.sum(a0) / c, 0.0)
    db = jnp.where(use, b0 - jnp.sum(b0) / c, 0.0)
    saa, sbb, sab = jnp.sum(da * da), jnp.sum(db * db), jnp.sum(da * db)
    # A constant sample has saa ~ 0 only up to the rounding of its mean: a variance below
    # count * (8 eps max|a|)^2 counts as none.
    eps = jnp.finfo(dtype).eps
    floor_a = count * jnp.square(8 * eps * jnp.max(jnp.abs(a0), initial=0.0))
    floor_b = count * jnp.square(8 * eps * jnp.max(jnp.abs(b0), initial=0.0))
    defined = (count >= 2) & (saa > floor_a) & (sbb > floor_b)
    denom = jnp.sqrt(jnp.where(defined, saa, 1.0)) * jnp.sqrt(jnp.where(defined, sbb, 1.0))
    return jnp.where(defined, jnp.clip(sab / denom, -1.0, 1.0), 0.0)


def _mean_std(x, ddof):
    if x.size == 0:
        return None, None
    std = float(np.std(x, ddof=ddof)) if x.size > ddof else None
    return float(np.mean(x)), std


def summarize(success, te, re, lr, confidence=0.95, ddof=0):
    """Summary of B trials as a JSON-friendly dict of Python numbers (not jittable).

    Args:
      success: (B,) bool per trial.
      te, re, lr: (B,) final translation error (m), rotation error (rad) and length ratio.
      confidence: level of the Wilson interval for SR.
      ddof: delta degrees of freedom of the standard deviations (0: population, NumPy's
        default; 1: sample).

    Returns:
      ``{"n_trials", "n_success", "sr", "sr_ci", "te_mean", "te_std", "re_mean", "re_std",
      "lr_mean", "lr_std"}``: SR as a fraction in [0, 1] with its Wilson interval
      ``sr_ci = [low, high]``; the TE / RE / LR statistics over the successful trials only (as
      the paper reports them), in SI units (m, rad; the paper's tables use mm and degrees).
      A statistic that is undefined (no successful trial, or a std with ``n_success <= ddof``)
      is ``None``; ``sr`` and ``sr_ci`` are ``None`` when ``B == 0``. Non-finite values of
      successful trials are kept (they would show a bug, not hide it).
    """
    success = np.asarray(success).reshape(-1)
    if success.dtype != bool:
        numeric = success.dtype.kind in "iuf"
        if not numeric or not np.all((success == 0) | (success == 1)):
            raise ValueError(
                "success must be booleans (or 0/1) per trial, got values "
                f"{np.unique(success)[:5]} of dtype {success.dtype}"
            )
        success = success.astype(bool)
    B = success.shape[0]
    arrays = {}
    for name, x in (("te", te), ("re", re), ("lr", lr)):
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape[0] != B:
            raise ValueError(f"{name} must have shape ({B},) like success, got {x.shape}")
        arrays[name] = x
    k = int(success.sum())
    z = _normal_quantile(confidence)
    ci = None
    if B:  # in Python floats (float64), whatever JAX's default dtype
        centre, half = _wilson_centre_half(k / B, B, z, math.sqrt)
        ci = [
            0.0 if k == 0 else max(centre - half, 0.0),
            1.0 if k == B else min(centre + half, 1.0),
        ]
    out = {"n_trials": B, "n_success": k, "sr": k / B if B else None, "sr_ci": ci}
    for name, x in arrays.items():
        mean, std = _mean_std(x[success], ddof)
        out[f"{name}_mean"] = mean
        out[f"{name}_std"] = std
    return out


_precision.wrap_public(globals())
