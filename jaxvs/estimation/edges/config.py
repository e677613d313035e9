"""The settings of :func:`~jaxvs.estimation.edges.refine` (:class:`RefineConfig`, validated once
when made), its named presets, and what a refinement reports (:class:`RefineInfo`)."""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from jaxvs._checks import choice, finite_positive, int_at_least

SELECT = ("nearest", "strongest")
"""How the moving-edge search picks among the edges on a search line (:class:`RefineConfig`)."""
COARSE = ("contour", "all", "both")
"""Which edge points the coarser pyramid levels use (:class:`RefineConfig`)."""
KERNELS = ("tukey", "cauchy")
"""The robust kernels of :class:`RefineConfig`."""


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Static settings of :func:`refine` (hashable; validated when made).

    The defaults are what measured best on held-out domain-randomised renders of the five
    built-in parts (``benchmarks/bench_edges.py``, BENCHMARKS.md); a user's part starts from them.

    Attributes:
      levels: image pyramid levels (1: full resolution only).
      search_px: ``R``, the search half-range along each edge normal, in pixels of each level.
      iterations: search + Gauss-Newton iterations per level, coarsest first (one entry per
        level, or one int for all).
      kernel: ``"tukey"`` or ``"cauchy"`` weights.
      min_scale_px, max_scale_px: bounds of the robust scale (from the residuals' median
        absolute deviation), full-resolution px at level 0, ``2^l`` times that at level ``l``.
      min_contrast: smallest gradient along the normal taken for an edge, grey levels per pixel.
      relative_contrast: of the local maxima on a search line, only those at least this share
        of the line's strongest count as edges.
      select: ``"nearest"`` (the nearest such edge, as an ICP match; the default) or
        ``"strongest"`` (the strongest, mildly preferring the near ones).
      blur: standard deviation of the Gaussian applied at every level before the gradient, px.
      colour: search the gradient of each of R, G and B (the strongest per sample) rather than
        of the grey level: a part can differ from its background in hue alone.
      mask_px: the gradient is averaged over ``2 mask_px + 1`` samples along the projected
        edge (ViSP's oriented masks do the same), which damps noise and texture.
      coarse: ``"contour"``: the coarser levels use only the occluding contour (edges where
        one face turns away), which blurs less into its neighbours than inner creases do (the
        wider basin); ``"all"``: every visible edge at every level (the more precise from a
        near start); ``"both"``: each start refined both ways, the lower final score wins.
      fine_path: each start is also refined at the finest level alone (a start already in
        that level's basin keeps it where the coarse levels' merged edges would move it out),
        the lowest final score winning among all paths.
      wide_path: each start is also refined coarse to fine on the contour from one more,
        coarser level (``levels + 1``, its iterations those of the coarsest level): a wider
        basin, the lowest final score winning among all paths.
      early_accept_px: with ``fine_path``, the finest level alone is tried first; where it
        ends ``ok`` having moved its best start by at most this (the part's rim, px), the
        coarse paths are skipped: a start already at that level's minimum (a tracked pose)
        keeps it. Outside ``vmap`` the skipped work is not done (a CPU caller's gain); under
        ``vmap`` both branches run. 0 disables it.
      n_active: edge points searched per iteration (the visible ones of highest priority).
      margin_px: edge points closer than this to the border are not used, px.
      jitter: extra starts about ``T_co`` (0-12; :func:`refine`), each ``jitter_px`` away.
      min_points: fewest edge points with an accepted edge for ``ok``.
      max_rms_px: largest weighted RMS residual for ``ok``, px. Converged fits on sharp
        renders end at 0.2-0.5 px and wrong local minima at 0.4-0.8 px; a blurrier or noisier
        camera needs a larger bound (and ``min_scale_px``, ``max_scale_px`` to match).
      max_score: largest final score (the share of the visible points left unexplained, a
        Tukey-weighted count) for ``ok``: an occluder hides a share of the part's edges, so
        this bound is loose and ``max_rms_px`` tells the right pose from a wrong one.
      independent_points: the edge points' errors are correlated along each edge (blur, the
        mesh's tessellation, shading), so the covariance is computed as if they carried the
        information of this many independent points (calibrated on held-out renders).
      cov_scale: a further factor on the covariance.
    """

    levels: int = 3
    search_px: int = 6
    iterations: tuple[int, ...] | int = (4, 4, 8)
    kernel: str = "tukey"
    min_scale_px: float = 0.5
    max_scale_px: float = 0.6
    min_contrast: float = 4.0
    blur: float = 0.5
    min_points: int = 20
    max_rms_px: float = 0.6
    cov_scale: float = 1.0
    independent_points: float = 15.0
    margin_px: float = 4.0
    select: str = "nearest"
    relative_contrast: float = 0.3
    n_active: int = 512
    colour: bool = True
    mask_px: int = 1
    coarse: str = "both"
    jitter: int = 0
    jitter_px: float = 6.0
    max_score: float = 0.55
    fine_path: bool = True
    wide_path: bool = False
    early_accept_px: float = 0.5

    def __post_init__(self):
        int_at_least(self.levels, "levels", 1)
        int_at_least(self.search_px, "search_px", 1)
        its = self.iterations
        its = (its,) * self.levels if isinstance(its, int | np.integer) else tuple(its)
        if len(its) != self.levels:
            raise ValueError(
                f"iterations must be one int or one per level ({self.levels}), got "
                f"{self.iterations!r}"
            )
        for i in its:
            int_at_least(i, "iterations", 0)
        object.__setattr__(self, "iterations", tuple(int(i) for i in its))
        choice(self.kernel, "kernel", KERNELS)
        choice(self.select, "select", SELECT)
        choice(self.coarse, "coarse", COARSE)
        int_at_least(self.jitter, "jitter", 0)
        if self.jitter > 12:
            raise ValueError(
                f"jitter must be at most 12 (the +-axes of a twist), got {self.jitter}"
            )
        finite_positive(self.jitter_px, "jitter_px")
        finite_positive(self.max_score, "max_score")
        if not (math.isfinite(self.early_accept_px) and self.early_accept_px >= 0):
            raise ValueError(
                f"early_accept_px must be a finite number >= 0, got {self.early_accept_px!r}"
            )
        for name in ("min_scale_px", "min_contrast", "max_rms_px", "cov_scale",
                     "independent_points"):  # fmt: skip
            finite_positive(getattr(self, name), name)
        int_at_least(self.min_points, "min_points", 7)
        int_at_least(self.n_active, "n_active", self.min_points)
        int_at_least(self.mask_px, "mask_px", 0)
        if not (math.isfinite(self.blur) and self.blur >= 0):
            raise ValueError(f"blur must be a finite number >= 0, got {self.blur!r}")
        for name in ("colour", "fine_path", "wide_path"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if not (math.isfinite(self.margin_px) and self.margin_px >= 0):
            raise ValueError(f"margin_px must be a finite number >= 0, got {self.margin_px!r}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RefineInfo:
    """What :func:`refine` found (a pytree).

    Attributes:
      ok: the refined pose is trusted: enough edge points found their edge, the fit is well
        posed and its weighted RMS residual is below ``max_rms_px``, the part is in front.
      cov: (6, 6) pose covariance over ``[dt, dphi]`` (identity when not ``ok``).
      rms_px: weighted RMS of the final point-to-edge distances, px (inf when none).
      n_used: edge points with an accepted edge and a robust weight >= 1/2 at the end.
      n_visible: edge points visible at the refined pose.
      score: the final robust residual (lower is better) that chose among the starts.
      start: index of the start that won (0: the ``T_co`` argument, then the jittered ones,
        then ``starts``).
    """

    ok: jax.Array
    cov: jax.Array
    rms_px: jax.Array
    n_used: jax.Array
    n_visible: jax.Array
    score: jax.Array
    start: jax.Array


SINGLE_PATH = RefineConfig(coarse="contour", fine_path=False, iterations=(4, 4, 5))
"""One path per start (coarse to fine on the contour): from a start a few pixels off, faster
than the defaults and converging less often (BENCHMARKS.md, "Edge refinement"); from a tracked
pose the defaults often need their finest-level path alone."""

TRACKING = RefineConfig(early_accept_px=6.0)
"""The defaults, with the finest-level path accepted where it ends trusted within 6 px (the
part's rim) of its start: from a tracking filter's prior (1-3 px off) mostly the finest level
alone runs, where the defaults accept it only within 0.5 px; the three paths still decide from
starts farther off. Faster than the defaults, and converges slightly less often (BENCHMARKS.md,
"Edge refinement")."""

WIDE = RefineConfig(wide_path=True)
"""The defaults with a fourth path per start, coarse to fine on the contour from one more,
coarser pyramid level (a reach of 48 px at ``search_px=6``), for starts without a filter's
prior (PnP on a network's keypoints): from starts 6-20 px off it converges markedly more often
than the defaults, and about as often from a prior 1-8 px off, for one more path's time
(BENCHMARKS.md, "Edge refinement")."""

PATHS = {"three": RefineConfig(), "one": SINGLE_PATH, "tracking": TRACKING, "wide": WIDE}
"""The settings by the name a command line gives them (``--refine-paths``): the defaults' three
paths per start, :data:`SINGLE_PATH`, :data:`TRACKING` and :data:`WIDE`."""
