"""The coarse-to-fine paths of :func:`~jaxvs.estimation.edges.refine`: each start refined level
by level (coarsest first) along several paths (the contour alone, every edge, the finest level
alone, the wide path), and the pose with the lowest final score chosen among them."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxvs.estimation.edges.config import RefineConfig, RefineInfo
from jaxvs.estimation.edges.search import _active, _residuals, _take
from jaxvs.estimation.edges.solve import _assess, _normal_equations, _scale, _solve, _weights
from jaxvs.lie import se3, so3
from jaxvs.sensing.edge_image import channel_pyramid, gradient_levels
from jaxvs.sensing.edge_model import EdgeModel

_COARSE_SHARE = 2  # the coarse levels search the model's highest-priority 1 / _COARSE_SHARE


def _coarse_modes(cfg: RefineConfig) -> tuple[str, ...]:
    """The coarse-level modes each start is refined with (``cfg.coarse``)."""
    if cfg.levels == 1:
        return ("all",)
    return ("contour", "all") if cfg.coarse == "both" else (cfg.coarse,)


def _refine_from(pyr, t, C, em, coarse_em, K, cfg: RefineConfig, size, top=None, contour=False):
    """Coarse-to-fine refinement from one start: the final ``(t, C)``. The coarser levels
    search ``coarse_em`` (a uniform subset of the model), the finest the points of ``em``
    visible at its start (:func:`_active`). ``top``: the coarsest level used (default the
    pyramid's coarsest)."""
    top = cfg.levels - 1 if top is None else top
    for level in reversed(range(top + 1)):
        # The coarse levels re-select their points at every iteration: the contour moves as
        # a face turns edge-on (measured: selecting once per level loses a tube's outline).
        active = coarse_em if level else _active(t, C, em, K, size, cfg)

        def body(_, tc, level=level, active=active):
            t, C = tc
            vis, e, found, nrm, H = _residuals(pyr, t, C, active, K, level, cfg, size, contour)
            w = _weights(e, found, _scale(e, found, level, cfg), cfg.kernel)
            A, b = _normal_equations(e, found, nrm, H, w)
            dx = jnp.where(jnp.sum(found) >= 7, _solve(A, b), 0.0)
            return t + dx[:3], so3.exp(dx[3:]) @ C

        t, C = jax.lax.fori_loop(0, cfg.iterations[cfg.levels - 1 - level], body, (t, C))
    return t, C


def _moved_px(T_a, T_b, em: EdgeModel, K):
    """How far the part's rim moves between two poses, px: its centre's image displacement,
    the change of its image radius (a move in depth) and the turn's angle times that radius
    (at ``T_b``)."""
    C_a, t_a = se3.to_rt(T_a)
    C_b, t_b = se3.to_rt(T_b)
    c_a, c_b = C_a @ em.centre + t_a, C_b @ em.centre + t_b
    z = jnp.maximum(c_b[2], 1e-3)
    f = 0.5 * (K[0, 0] + K[1, 1])
    shift = f * jnp.linalg.norm(c_a[:2] / jnp.maximum(c_a[2], 1e-3) - c_b[:2] / z)
    grow = f * em.radius * jnp.abs(1.0 / jnp.maximum(c_a[2], 1e-3) - 1.0 / z)
    turn = jnp.linalg.norm(so3.log(C_b @ C_a.T)) * f * em.radius / z
    return shift + grow + turn


class _Run(NamedTuple):
    """What every path of one refinement shares.

    ``T_co`` (4, 4) the predicted pose (returned where nothing is trusted); ``all_T`` (S, 4, 4)
    the starts, as ``t0`` (S, 3) and ``C0`` (S, 3, 3) with ``usable`` (S,) (the unusable ones
    replaced by a pose in front of the camera); ``em`` the part's edge model, ``coarse_em`` the
    subset the coarser levels search; ``K`` (3, 3); ``cfg`` the settings and ``wide_cfg`` the wide
    path's (None without it); ``size`` the image's ``(W, H)``.
    """

    T_co: jax.Array
    all_T: jax.Array
    t0: jax.Array
    C0: jax.Array
    usable: jax.Array
    em: EdgeModel
    coarse_em: EdgeModel
    K: jax.Array
    cfg: RefineConfig
    wide_cfg: RefineConfig | None
    size: tuple[int, int]


def _pyramid_levels(cfg: RefineConfig) -> int:
    """The pyramid levels a refinement computes: one more for the wide path."""
    return cfg.levels + 1 if cfg.wide_path else cfg.levels


def _prepare(T_co, all_T, em: EdgeModel, K, cfg: RefineConfig, size) -> _Run:
    """The :class:`_Run` of a refinement from the starts ``all_T`` (S, 4, 4)."""
    dtype = T_co.dtype
    # A start that is not a finite pose in front of the camera is not refined.
    C0, t0 = se3.to_rt(all_T)
    usable = jnp.all(jnp.isfinite(all_T), (-1, -2)) & (t0[:, 2] > 0)
    t0 = jnp.where(usable[:, None], t0, jnp.array([0.0, 0.0, 1.0], dtype))
    C0 = jnp.where(usable[:, None, None], C0, jnp.eye(3, dtype=dtype))

    # The coarse levels search among a uniform half of the model (its highest priorities):
    # they use at most n_active points of the contour, and the visibility test of every
    # point at every iteration is most of their cost.
    n_coarse = min(em.size, max(cfg.n_active, em.size // _COARSE_SHARE))
    coarse_em = _take(em, jax.lax.top_k(em.priority, n_coarse)[1]) if cfg.levels > 1 else em

    wide_cfg = (
        dataclasses.replace(cfg, levels=_pyramid_levels(cfg),
                            iterations=cfg.iterations[:1] + cfg.iterations, wide_path=False)
        if cfg.wide_path
        else None
    )  # fmt: skip
    return _Run(T_co, all_T, t0, C0, usable, em, coarse_em, K, cfg, wide_cfg, size)


def _one(run: _Run, pyr, t, C, top=None, contour=False, wide=False):
    """One start refined along one path: ``((t, C), _assess(...))`` of the final pose."""
    c = run.wide_cfg if wide else run.cfg
    t, C = _refine_from(pyr, t, C, run.em, run.coarse_em, run.K, c, run.size, top, contour)
    C = so3.exp(so3.log(C))  # re-orthonormalise
    return (t, C), _assess(pyr, t, C, run.em, run.K, run.cfg, run.size)


def _each(run: _Run, pyr, top=None, contour=False, wide=False):
    """Every start refined along one path (:func:`_one`, with a leading start axis)."""
    if run.t0.shape[0] == 1:  # one start: no batch axis to carry through the loops
        return jax.tree.map(
            lambda x: x[None], _one(run, pyr, run.t0[0], run.C0[0], top, contour, wide)
        )
    return jax.vmap(lambda t, C: _one(run, pyr, t, C, top, contour, wide))(run.t0, run.C0)


def _pick(run: _Run, paths):
    """The lowest final score among ``paths`` (each over every start): ``(T_co, RefineInfo)``."""
    dtype = run.T_co.dtype
    em = run.em
    n_starts = run.t0.shape[0]
    (ts, Cs), res = jax.tree.map(lambda *a: jnp.concatenate(a), *paths)
    use = jnp.concatenate([run.usable] * len(paths))
    oks, covs, rmss, nus, nvs, scores = res
    scores = jnp.where(use & jnp.isfinite(scores), scores, jnp.inf)
    best = jnp.argmin(scores)
    # A part without sharp edges (a ball, a smooth blob) is not trusted whatever its
    # outline says: the outline alone leaves turns of such a part unobserved.
    ok = oks[best] & use[best] & jnp.any(em.crease & em.valid)
    T_new = se3.from_rt(Cs[best], ts[best])
    return jnp.where(ok, T_new, run.T_co), RefineInfo(
        ok=ok,
        cov=jnp.where(ok, covs[best], jnp.eye(6, dtype=dtype)),
        rms_px=jnp.where(nus[best] > 0, rmss[best], jnp.inf),
        n_used=nus[best],
        n_visible=nvs[best],
        score=scores[best],
        start=best % n_starts,
    )


def _coarse_paths(run: _Run, image, fine_pyr):
    """The coarse-to-fine paths of every start (their pyramid's coarser levels computed here,
    where a coarse path runs): one per :func:`_coarse_modes`, then the wide path."""
    cfg = run.cfg
    n_levels = _pyramid_levels(cfg)
    if n_levels == 1:
        pyr = fine_pyr
    else:
        coarse = channel_pyramid(image, n_levels, cfg.colour)[1:]
        pyr = fine_pyr + gradient_levels(coarse, cfg.blur)
    paths = [
        _each(run, pyr[: cfg.levels], contour=mode == "contour") for mode in _coarse_modes(cfg)
    ]
    return paths + ([_each(run, pyr, contour=True, wide=True)] if cfg.wide_path else [])


def _best(run: _Run, image, fine_pyr):
    """The refined pose and its :class:`RefineInfo`: the best of every path from every start,
    or the finest level's alone where it is trusted and has hardly moved its start."""
    cfg = run.cfg
    if not (cfg.fine_path and cfg.levels > 1):
        return _pick(run, _coarse_paths(run, image, fine_pyr))
    # Each start also refined at the finest level alone: a start already in the finest
    # level's basin keeps it, where the coarse levels' merged edges could move it out. It
    # runs first; a trusted result that hardly moved its start skips the coarse paths.
    fine = _each(run, fine_pyr, top=0)
    if cfg.early_accept_px <= 0:
        return _pick(run, _coarse_paths(run, image, fine_pyr) + [fine])
    fast = _pick(run, [fine])
    moved = _moved_px(run.all_T[fast[1].start], fast[0], run.em, run.K)
    accept = fast[1].ok & (moved <= cfg.early_accept_px)
    return jax.lax.cond(
        accept, lambda: fast, lambda: _pick(run, _coarse_paths(run, image, fine_pyr) + [fine])
    )
