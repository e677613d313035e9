"""Trial sampling as in the paper's Section VI-A, as a pure function of a PRNG key.

Object frame: z up from the table, the object's keypoints around its origin. A camera "above" the
object looks straight down: its optical axis is ``-z_o``, its x axis ``x_o`` (so
``C_oc = diag(1, -1, -1)``).

- Desired camera: ``height_desired`` (0.15 m) above the object, each axis offset uniformly by
  ``+-desired_offset`` (0.05 m).
- Initial camera: ``height_initial`` (0.30 m) above, each axis offset by ``+-initial_offset``
  (0.10 m), then rotated about its own centre by ``exp(r)`` with each component of ``r``
  uniform in ``+-max_rotation_deg`` (75 deg; 105 for grasping).
- The object must be in view at the start: ``candidates`` independent draws are made and the first
  whose keypoints all project inside the image (with ``margin_px``) in front of the camera is
  taken (rejection sampling with a fixed shape). ``in_view`` reports whether one was found.

The rejection changes the distribution of the initial rotations (large tilts lose the object);
the accepted statistics are measured in the tests and written in docs/results.md, "The trials".
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxvs import _backend as xb
from jaxvs._checks import as_float, int_at_least, real_number
from jaxvs.lie import se3, so3
from jaxvs.sensing import camera

__all__ = ["TrialConfig", "Trial", "sample", "sample_batch", "camera_above"]


@dataclasses.dataclass(frozen=True)
class TrialConfig:
    """The sampler's settings (see the module docstring): heights and offsets in m, the largest
    initial rotation per axis in degrees (in [0, 180]), the image size and margin in pixels, and
    the number of candidate draws. Checked when made: a ValueError names a bad field."""

    height_desired: float = 0.15
    desired_offset: float = 0.05
    height_initial: float = 0.30
    initial_offset: float = 0.10
    max_rotation_deg: float = 75.0
    width: int = 640
    height: int = 480
    margin_px: float = 10.0
    candidates: int = 512

    def __post_init__(self):
        def check(name, ok, what):
            v = real_number(getattr(self, name), name)
            if not (math.isfinite(v) and ok(v)):
                raise ValueError(f"{name} must be {what}, got {getattr(self, name)!r}")

        for name in ("height_desired", "height_initial"):
            check(name, lambda v: v > 0, "a finite height > 0 (m above the part)")
        for name in ("desired_offset", "initial_offset"):
            check(name, lambda v: v >= 0, "a finite offset >= 0 (m)")
        check("max_rotation_deg", lambda v: 0 <= v <= 180, "an angle in [0, 180] degrees")
        check("margin_px", lambda v: v >= 0, "a finite margin >= 0 (px)")
        int_at_least(self.width, "width", 1)
        int_at_least(self.height, "height", 1)
        int_at_least(self.candidates, "candidates", 1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trial:
    """One trial: initial ``T_co`` and desired ``T_cdo`` (4, 4), and whether the start is in view."""

    T_co: jax.Array
    T_cdo: jax.Array
    in_view: jax.Array


@xb.full_precision
def camera_above(offset, height, dtype=jnp.float32):
    """``T_oc`` (4, 4) of a camera ``height`` m above the object origin, shifted by ``offset`` (3,)."""
    C_oc = jnp.diag(jnp.array([1.0, -1.0, -1.0], dtype))
    return se3.from_rt(C_oc, jnp.asarray(offset, dtype) + jnp.array([0, 0, height], dtype))


def _visible(T_co, X_o, K, cfg: TrialConfig):
    p_c = se3.transform(T_co[None], X_o)
    uv = camera.project(K, p_c)
    m = cfg.margin_px
    inside = (
        (uv[:, 0] >= m) & (uv[:, 0] < cfg.width - m) & (uv[:, 1] >= m) & (uv[:, 1] < cfg.height - m)
    )
    return jnp.all(inside & (p_c[:, 2] > 0.02))


@xb.full_precision
def sample(key, X_o, K, cfg: TrialConfig = TrialConfig()) -> Trial:
    """One trial for an object with keypoints ``X_o`` (N, 3) seen through intrinsics ``K``."""
    X_o = as_float(X_o, "X_o", ("N", 3))
    dtype = X_o.dtype
    k_d, k_o, k_r = jax.random.split(key, 3)
    d_off = jax.random.uniform(k_d, (3,), dtype, -cfg.desired_offset, cfg.desired_offset)
    T_ocd = camera_above(d_off, cfg.height_desired, dtype)
    T_cdo = se3.inverse(T_ocd)

    m = cfg.candidates
    offs = jax.random.uniform(k_o, (m, 3), dtype, -cfg.initial_offset, cfg.initial_offset)
    lim = float(np.deg2rad(cfg.max_rotation_deg))
    rots = jax.random.uniform(k_r, (m, 3), dtype, -lim, lim)

    def candidate(off, r):
        T_oc = camera_above(off, cfg.height_initial, dtype)
        T_oc = T_oc @ se3.from_rt(so3.exp(r), jnp.zeros(3, dtype))
        T_co = se3.inverse(T_oc)
        return T_co, _visible(T_co, X_o, K, cfg)

    T_all, ok = jax.vmap(candidate)(offs, rots)
    first = jnp.argmax(ok)
    return Trial(T_co=T_all[first], T_cdo=T_cdo, in_view=ok[first])


@xb.full_precision
def sample_batch(key, n: int, X_o, K, cfg: TrialConfig = TrialConfig()) -> Trial:
    """``n`` independent trials (a batched :class:`Trial`), one key each from ``key``."""
    int_at_least(n, "n", 0)
    return jax.vmap(lambda k: sample(k, X_o, K, cfg))(jax.random.split(key, n))
