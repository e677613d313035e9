"""Full float32 matrix products on every backend.

XLA's default precision for float32 products on a GPU is TF32 (a 10-bit mantissa, about 3
significant digits), which the filter, the PnP and the Lie-group maps cannot afford: on an H200,
``jaxvs eval-keypoints --object zigzag`` scored 1.3 % of its PnP poses within 5 px at the default
precision against 17.3 % with ``JAX_DEFAULT_MATMUL_PRECISION=highest`` (16.7 % on a CPU), with the
same keypoints. The public functions of the numeric modules therefore trace their products at
``"highest"`` (``jax.default_matmul_precision``, a trace-time setting: nothing global changes).
On a CPU, float32 products are full precision either way.
"""

from __future__ import annotations

import functools
import inspect

import jax

PRECISION = "highest"


def full_precision(fn):
    """``fn`` with every matrix product it traces at full float32 precision."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision(PRECISION):
            return fn(*args, **kwargs)

    return wrapped


def wrap_public(namespace: dict) -> None:
    """Wrap the plain functions a module lists in ``__all__`` with :func:`full_precision`
    (called once at the end of the module, so its own calls go through the wrapped ones)."""
    for name in namespace.get("__all__", ()):
        fn = namespace.get(name)
        if inspect.isfunction(fn) and not hasattr(fn, "__wrapped_precision__"):
            w = full_precision(fn)
            w.__wrapped_precision__ = True
            namespace[name] = w
