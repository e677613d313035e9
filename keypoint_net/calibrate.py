"""Covariance calibration: a per-object scale so that 95 % ellipses hold 95 % of true keypoints.

For a keypoint with estimate ``uv``, covariance ``S`` and true position ``x``, the squared
Mahalanobis distance ``d2 = (x - uv)^T S^-1 (x - uv)`` of a well-calibrated Gaussian follows a
chi-square law with 2 degrees of freedom, so ``P(d2 <= 5.991) = 0.95``. PVNet's hypothesis
spread is overconfident; :func:`fit_scale` finds the scalar ``s`` for which the covariances
``s * S_raw + min_var I`` reach the target coverage on held-out renders (bisection in log ``s``;
coverage is monotone in ``s``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["CHI2_95", "mahalanobis2", "coverage", "fit_scale"]

CHI2_95 = -2.0 * np.log(0.05)  # 5.991, chi-square quantile, 2 dof


def mahalanobis2(uv, cov, truth) -> np.ndarray:
    """Squared Mahalanobis distances (...,) of ``truth`` (..., 2) under ``(uv, cov)``."""
    e = np.asarray(truth, np.float64) - np.asarray(uv, np.float64)
    c = np.asarray(cov, np.float64)
    det = c[..., 0, 0] * c[..., 1, 1] - c[..., 0, 1] * c[..., 1, 0]
    q = c[..., 1, 1] * e[..., 0] ** 2 - 2 * c[..., 0, 1] * e[..., 0] * e[..., 1]
    q = q + c[..., 0, 0] * e[..., 1] ** 2
    return q / np.maximum(det, 1e-30)


def coverage(uv, cov, truth, ok=None) -> float:
    """Fraction of the ``ok`` keypoints whose true position lies inside the 95 % ellipse."""
    d2 = mahalanobis2(uv, cov, truth)
    ok = np.ones(d2.shape, bool) if ok is None else np.asarray(ok, bool)
    return float(np.mean(d2[ok] <= CHI2_95)) if ok.any() else float("nan")


def fit_scale(uv, raw_cov, truth, ok, min_var: float, target: float = 0.95) -> float:
    """The scale ``s`` with ``coverage(uv, s * raw_cov + min_var I, truth, ok) ~= target``.

    Raises:
      ValueError: no ``ok`` keypoint, or ``target`` outside (0, 1).
    """
    if not 0.0 < target < 1.0:
        raise ValueError(f"target must be in (0, 1), got {target}")
    ok = np.asarray(ok, bool)
    if not ok.any():
        raise ValueError("ok has no True entry: nothing to calibrate on")
    eye = np.eye(2) * min_var
    raw = np.asarray(raw_cov, np.float64)

    def cov_at(log_s):
        return coverage(uv, np.exp(log_s) * raw + eye, truth, ok)

    lo, hi = np.log(1e-4), np.log(1e6)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if cov_at(mid) < target:
            lo = mid
        else:
            hi = mid
    return float(np.exp(hi))
