"""The robust Gauss-Newton step on the point-to-edge distances (Tukey or Cauchy weights at a
scale from the residuals' median absolute deviation), and the assessment of a final pose: its
score, covariance and whether it is trusted."""

from __future__ import annotations

import jax.numpy as jnp

from jaxvs import _backend as xb
from jaxvs.estimation.edges.config import RefineConfig
from jaxvs.estimation.edges.search import _residuals

_TUKEY_C = 4.685  # 95 % efficiency at the Gaussian
_CAUCHY_C = 2.385
_MAD = 1.4826  # median absolute deviation -> standard deviation at the Gaussian


def _masked_median(x, mask):
    n = jnp.sum(mask)
    srt = jnp.sort(jnp.where(mask, x, jnp.inf))
    return jnp.where(n > 0, srt[jnp.maximum(n - 1, 0) // 2], 0.0)


def _weights(e, found, scale, kernel: str):
    u = e / scale
    if kernel == "tukey":
        c = _TUKEY_C
        w = jnp.where(jnp.abs(u) < c, (1.0 - (u / c) ** 2) ** 2, 0.0)
    else:
        c = _CAUCHY_C
        w = 1.0 / (1.0 + (u / c) ** 2)
    return jnp.where(found, w, 0.0)


def _normal_equations(e, found, nrm, H, w):
    a = jnp.einsum("mi,mij->mj", nrm, H)  # (M, 6)
    w = jnp.where(found, w, 0.0)
    A = jnp.einsum("m,mi,mj->ij", w, a, a)
    b = jnp.einsum("m,mi,m->i", w, a, e)
    return A, b


def _solve(A, b, lam=1e-3):
    """The damped Gauss-Newton step ``(A + lam diag(A))^-1 b``, at most 0.2 rad and 2 cm."""
    dtype = A.dtype
    d = jnp.diagonal(A)
    reg = A + jnp.diag(lam * d + 1e-9 * (jnp.max(d) + 1.0))
    low = xb.cholesky(reg)
    good = jnp.all(jnp.isfinite(low)) & jnp.all(jnp.diagonal(low) > 0)
    li = xb.tril_inverse(jnp.where(good, low, jnp.eye(6, dtype=dtype)))
    dx = li.T @ (li @ b)
    dx = jnp.where(good & jnp.all(jnp.isfinite(dx)), dx, 0.0)
    # At most 0.2 rad and 2 cm a step.
    dx = dx.at[3:].multiply(jnp.minimum(1.0, 0.2 / jnp.maximum(jnp.linalg.norm(dx[3:]), 1e-12)))
    return dx.at[:3].multiply(jnp.minimum(1.0, 0.02 / jnp.maximum(jnp.linalg.norm(dx[:3]), 1e-12)))


def _scale(e, found, level, cfg):
    floor = cfg.min_scale_px * 2.0**level
    ceil = cfg.max_scale_px * 2.0**level
    return jnp.clip(_MAD * _masked_median(jnp.abs(e), found), floor, ceil)


def _assess(pyr, t, C, em, K, cfg: RefineConfig, size):
    """Score, covariance and diagnostics of a pose from a full-resolution search."""
    dtype = t.dtype
    vis, e, found, nrm, H = _residuals(pyr, t, C, em, K, 0, cfg, size)
    scale = _scale(e, found, 0, cfg)
    w = _weights(e, found, scale, cfg.kernel)
    A, _ = _normal_equations(e, found, nrm, H, w)
    sw = jnp.sum(w)
    rms = jnp.sqrt(jnp.sum(w * e * e) / jnp.maximum(sw, 1e-12))
    n_used = jnp.sum(found & (w >= 0.5))
    n_vis = jnp.sum(vis)
    # The score: a normalised Tukey cost at a fixed 3 px, 1 for a visible point without an
    # edge, averaged over the visible points.
    u = jnp.clip(e / 3.0, -1.0, 1.0)
    rho = jnp.where(found, 1.0 - (1.0 - u * u) ** 3, 1.0)
    score = jnp.where(
        n_vis >= cfg.min_points, jnp.sum(jnp.where(vis, rho, 0.0)) / jnp.maximum(n_vis, 1), 2.0
    )
    dof = jnp.maximum(sw - 6.0, 1.0)
    s2 = jnp.sum(w * e * e) / dof
    scaled = A / jnp.maximum(jnp.trace(A), 1e-30)  # the pivot test on a unit-trace matrix
    low = xb.cholesky(scaled + 1e-12 * jnp.eye(6, dtype=dtype))
    well = jnp.all(jnp.isfinite(low)) & (jnp.min(jnp.diagonal(low)) > 1e-4)
    li = xb.tril_inverse(jnp.where(well, low, jnp.eye(6, dtype=dtype)))
    # Correlated along the edges, the points carry the information of about
    # cfg.independent_points independent ones, not of n_used.
    n_eff = jnp.maximum(n_used, 1) / cfg.independent_points
    cov = (li.T @ li) / jnp.maximum(jnp.trace(A), 1e-30) * s2 * n_eff * cfg.cov_scale
    ok = (
        well
        & (n_used >= cfg.min_points)
        & (rms <= cfg.max_rms_px)
        & (score <= cfg.max_score)
        & jnp.all(jnp.isfinite(cov))
        & jnp.all(jnp.isfinite(t))
        & jnp.all(jnp.isfinite(C))
        & (t[2] > 0)
    )
    return ok, cov, rms, n_used, n_vis, score
