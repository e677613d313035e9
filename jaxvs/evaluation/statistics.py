"""Statistics over many episodes: the Wilson interval of a success rate, the exact McNemar test
of two methods on the same trials and its power, a Pearson correlation under a mask, and a
table row's summary (:func:`summarize`, a JSON-friendly dict of Python floats). How one episode
is scored is :mod:`jaxvs.episodes.scores`.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs._checks import as_float, bool_mask, same_dim

__all__ = [
    "wilson_interval",
    "mcnemar",
    "mcnemar_detectable",
    "mcnemar_power",
    "pearson",
    "summarize",
]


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


@xb.full_precision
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


@xb.full_precision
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


@xb.full_precision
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


@xb.full_precision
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


@xb.full_precision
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


@xb.full_precision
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
